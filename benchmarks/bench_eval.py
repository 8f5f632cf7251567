"""Evaluation time of the protocol for 10,000 queries against a 1,000,000-item database (256-d).

Random L2-normalised descriptors and positions along a 1M-frame trajectory (~1.5 m apart, as
KITTI-360's frames), so every query has a handful of positives. Reports the wall time of
`evaluate_direction` (retrieval + recall@N + max F1 + AP + per-query records) and the peak RSS.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_eval.py [--queries 10000] [--database 1000000]
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from orchestrator.evaluate import DEFAULT_BLOCK_ELEMENTS, evaluate_direction


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=10_000)
    ap.add_argument("--database", type=int, default=1_000_000)
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--block-elements", type=int, default=DEFAULT_BLOCK_ELEMENTS)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    db = rng.standard_normal((args.database, args.dim), dtype=np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    pick = rng.choice(args.database, size=args.queries, replace=False)
    # Queries: noisy copies of database items, so some retrievals succeed (ranks vary).
    q = db[pick] + 0.08 * rng.standard_normal((args.queries, args.dim), dtype=np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    s = np.arange(args.database) * 1.5  # metres along a long trajectory folded onto a grid of roads
    db_pos = np.stack([s % 10_000.0, (s // 10_000.0) * 100.0], axis=1)
    q_pos = db_pos[pick] + rng.normal(scale=2.0, size=(args.queries, 2))
    t0 = time.perf_counter()
    res = evaluate_direction(query_descriptors=q, query_positions=q_pos, database_descriptors=db,
                             database_positions=db_pos, block_elements=args.block_elements)
    dt = time.perf_counter() - t0
    peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    m = res.metrics
    print(f"{args.queries} queries x {args.database} database x {args.dim}-d: {dt:.1f} s "
          f"({dt / args.queries * 1e3:.2f} ms/query), peak RSS {peak_gib:.2f} GiB "
          f"(database alone {db.nbytes / 2**30:.2f} GiB)")
    print(f"recall@1 {m['recall@1']:.3f} recall@20 {m['recall@20']:.3f} max_f1 {m['max_f1']:.3f} "
          f"no-positive queries {int(m['no_positive_queries'])}")


if __name__ == "__main__":
    main()
