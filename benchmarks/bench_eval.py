"""Evaluation time of the protocol for 10,000 queries against a 1,000,000-item database (256-d).

Random L2-normalised descriptors and positions along a 1M-frame trajectory (~1.5 m apart, as
KITTI-360's frames), so every query has a handful of positives. Reports the wall and CPU time of
`evaluate_direction` (retrieval + recall@N + max F1 + AP + per-query records) over --repeats
runs (min / median / max), the peak RSS and the machine's load average.

--reference REV also runs `orchestrator/evaluate.py` as it was at git revision REV (read with
`git show`, imported as a separate module) on the first --reference-queries queries and checks
that the top-k indices, similarities and first-positive ranks are identical. --faiss also times
faiss-cpu's exact inner-product index (IndexFlatIP) on the same data when faiss is importable
(it is not a dependency: it does not break ties by the lower index).

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_eval.py [--queries 10000] [--database 1000000]
        [--repeats 3] [--reference 2510477 --reference-queries 1000] [--faiss]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from orchestrator.evaluate import DEFAULT_BLOCK_ELEMENTS, evaluate_direction, positive_sets, retrieve

REPO = Path(__file__).resolve().parents[1]


def make_data(*, queries: int, database: int, dim: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    db = rng.standard_normal((database, dim), dtype=np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    pick = rng.choice(database, size=queries, replace=False)
    # Queries: noisy copies of database items, so some retrievals succeed (ranks vary).
    q = db[pick] + 0.08 * rng.standard_normal((queries, dim), dtype=np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    s = np.arange(database) * 1.5  # metres along a long trajectory folded onto a grid of roads
    db_pos = np.stack([s % 10_000.0, (s // 10_000.0) * 100.0], axis=1)
    q_pos = db_pos[pick] + rng.normal(scale=2.0, size=(queries, 2))
    return q, q_pos, db, db_pos


def load_reference(rev: str):
    """orchestrator/evaluate.py at git revision `rev`, as a module of its own."""
    src = subprocess.run(["git", "show", f"{rev}:orchestrator/evaluate.py"], cwd=REPO, check=True,
                         capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp(prefix="i2ploc-ref-")) / "evaluate_ref.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("evaluate_ref", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["evaluate_ref"] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    return module


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{cpu}, {os.cpu_count()} logical CPUs, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '-')}, "
            f"numpy {np.__version__}, python {platform.python_version()}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=10_000)
    ap.add_argument("--database", type=int, default=1_000_000)
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--block-elements", type=int, default=DEFAULT_BLOCK_ELEMENTS)
    ap.add_argument("--reference", metavar="REV", help="git revision whose evaluate.py must give identical results")
    ap.add_argument("--reference-queries", type=int, default=1000)
    ap.add_argument("--faiss", action="store_true", help="also time faiss-cpu IndexFlatIP (when importable)")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    q, q_pos, db, db_pos = make_data(queries=args.queries, database=args.database, dim=args.dim)

    walls, cpus = [], []
    for i in range(args.repeats):
        load_before = os.getloadavg()[0]
        t0, c0 = time.perf_counter(), time.process_time()
        res = evaluate_direction(query_descriptors=q, query_positions=q_pos, database_descriptors=db,
                                 database_positions=db_pos, block_elements=args.block_elements)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        print(f"run {i + 1}: wall {walls[-1]:.1f} s, CPU {cpus[-1]:.1f} s, load average before/after "
              f"{load_before:.2f}/{os.getloadavg()[0]:.2f}", flush=True)
    peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    m = res.metrics
    print(f"{args.queries} queries x {args.database} database x {args.dim}-d: wall min/median/max "
          f"{min(walls):.1f} / {statistics.median(walls):.1f} / {max(walls):.1f} s, CPU "
          f"{min(cpus):.1f} / {statistics.median(cpus):.1f} / {max(cpus):.1f} s; peak RSS {peak_gib:.2f} GiB "
          f"(database alone {db.nbytes / 2**30:.2f} GiB)")
    print(f"recall@1 {m['recall@1']:.3f} recall@20 {m['recall@20']:.3f} max_f1 {m['max_f1']:.3f} "
          f"no-positive queries {int(m['no_positive_queries'])}")

    if args.reference:
        ref = load_reference(args.reference)
        n = min(args.reference_queries, args.queries)
        positives = positive_sets(query_positions=q_pos[:n], database_positions=db_pos, radius=20.0)
        t0 = time.perf_counter()
        old = ref.retrieve(queries=q[:n], database=db, positives=positives, k=20)
        t_old = time.perf_counter() - t0
        t0 = time.perf_counter()
        new = retrieve(queries=q[:n], database=db, positives=positives, k=20)
        t_new = time.perf_counter() - t0
        same = (np.array_equal(old.top_indices, new.top_indices)
                and np.array_equal(old.top_similarities, new.top_similarities)
                and np.array_equal(old.first_positive_rank, new.first_positive_rank))
        print(f"reference {args.reference} on {n} queries: {t_old:.1f} s, now {t_new:.1f} s; "
              f"identical top-20 indices, similarities and ranks: {same}")
        if not same:
            sys.exit(1)

    if args.faiss:
        try:
            import faiss  # noqa: PLC0415 - optional, not a dependency
        except ImportError:
            print("faiss: not importable (pip install faiss-cpu into a separate path to compare)")
            return
        faiss.omp_set_num_threads(int(os.environ.get("OMP_NUM_THREADS", os.cpu_count() or 1)))
        index = faiss.IndexFlatIP(args.dim)
        index.add(db)
        t0, c0 = time.perf_counter(), time.process_time()
        sims, idx = index.search(q, 20)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        ours = res.records.top1_index
        print(f"faiss {faiss.__version__} IndexFlatIP top-20: wall {wall:.1f} s, CPU {cpu:.1f} s (search only, "
              f"no ranks / metrics); top-1 equal to ours for {np.mean(idx[:, 0] == ours):.4%} of the queries")


if __name__ == "__main__":
    main()
