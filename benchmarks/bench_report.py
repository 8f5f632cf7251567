"""`i2ploc report demo` on a 6-run demo store: wall time and peak RSS of the whole command.

Builds, in a fresh folder, a real MLflow SQLite store holding the demo study's 6 training runs (3 rows x 2
seeds, its config hashes) as the runner logs them: tags (parameter counts and shape digest included), the
metrics the report reads and the per-query test outcomes (`test_queries_2d3d.csv`, 318 queries in two
sequences, outcomes drawn at random: the numbers are not the demo's, the work of the report is). Then runs
the installed `i2ploc report demo` `--repeats` times under /usr/bin/time -v and prints each wall time and
maximum resident set size, and whether torch was imported (it must not be).

    .venv/bin/python benchmarks/bench_report.py [--repeats 3] [--format rich]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
QUERIES = 318
SEQUENCES = ("urban", "highway")


def build_store(folder: Path) -> None:
    from orchestrator import tags, tracking
    from orchestrator.study import load_study

    study = load_study(ROOT / "studies" / "demo.yaml")
    p_hit = {"none": 0.38, "Attn": 0.45, "Attn+Euc+Hyp": 0.48}
    for i, run in enumerate(study.runs):
        rng = np.random.default_rng(i)
        tracker = tracking.start_run(experiment="demo", run_name=f"{run.row}-{run.seed}", tags={
            tags.CONFIG_HASH: run.config_hash, tags.KIND: tags.TRAIN_KIND, tags.ROW: run.row,
            tags.SEED: str(run.seed), tags.MAX_F1_DEFINITION: run.config.eval.f1,
            tags.PARAMS_TRAINABLE: "374112", tags.PARAMS_TOTAL: "374112", tags.PARAM_SHAPES: f"shape-{run.row}"})
        lines = ["query,first_positive_rank,top1_index,top1_similarity,top1_distance,has_positive,sequence"]
        shift = rng.normal(0, 0.03)
        for q in range(QUERIES):
            rank = 1 if rng.random() < p_hit[run.row] + shift else int(rng.integers(2, 40))
            lines.append(f"{q},{rank},{q},{rng.random()!r},1.0,1,{SEQUENCES[q % 2]}")
        tracking.log_file_text(tracker, text="\n".join(lines) + "\n", name="test_queries_2d3d.csv")
        tracker.log_metrics({"best/val/recall@1": 0.4, "best_epoch": 5.0, "test/recall@1": p_hit[run.row]}, step=5)
        tracker.terminate(status="FINISHED")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--format", default="rich")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-report-"))
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{work / 'mlruns' / 'mlflow.db'}", "COLUMNS": "120"}
    try:
        os.environ.update(env)
        os.chdir(work)
        build_store(work)
        entry = Path(sys.executable).parent / "i2ploc"
        for r in range(args.repeats):
            proc = subprocess.run(["/usr/bin/time", "-v", str(entry), "report", "demo", "-f", args.format],
                                  cwd=work, env=env, capture_output=True, text=True)
            wall = re.search(r"Elapsed \(wall clock\) time.*: (\S+)", proc.stderr)
            rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr)
            print(f"repeat {r}: exit {proc.returncode}, wall {wall.group(1) if wall else '?'}, "
                  f"peak RSS {int(rss.group(1)) / 1024:.0f} MiB" if rss else "peak RSS ?", flush=True)
        probe = ("import sys\nfrom orchestrator.cli.main import main\nsys.argv = ['i2ploc', 'report', 'demo', '-f', "
                 "'csv']\ntry:\n    main()\nexcept SystemExit:\n    pass\nprint('torch imported:', 'torch' in "
                 "sys.modules, file=sys.stderr)\n")
        proc = subprocess.run([sys.executable, "-c", probe], cwd=work, env=env, capture_output=True, text=True)
        print(next((x for x in proc.stderr.splitlines() if x.startswith("torch imported")), proc.stderr[-500:]))
    finally:
        os.chdir(ROOT)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
