"""Reports read from a real MLflow SQLite store (runs, tags, metrics and per-query CSV artifacts as the
runner writes them), and `i2ploc report` through the installed entry point."""

from __future__ import annotations

import csv
import io
import os
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml

from orchestrator import report as rp
from orchestrator import tags, tracking
from orchestrator.study import load_study
from tests.cli_helpers import assert_one_error_line, run_cli, run_i2ploc

STUDY = {
    "name": "store",
    "base": {"preset": "tiny"},
    "seeds": [0, 1],
    "baseline": "none",
    "rows": {"none": {"model.saliency": False}, "attn": {"model.saliency": True}},
    "reference": {"source": "paper Tab. 4", "values": {"none": {"recall@1": 64.16}}},
}
P_HIT = {"none": 0.3, "attn": 0.7}
QUERIES = 120
SEQS = ("s_urban", "s_highway")


def _write_run(run, *, index: int) -> str:
    """One finished training run as the runner logs it: tags, best/val + test metrics, per-query CSV."""
    rng = np.random.default_rng(index)
    tracker = tracking.start_run(experiment="store", run_name=f"{run.row}-{run.seed}", tags={
        tags.CONFIG_HASH: run.config_hash, tags.KIND: tags.TRAIN_KIND, tags.ROW: run.row, tags.SEED: str(run.seed),
        tags.MAX_F1_DEFINITION: "paper", tags.PRETRAINED: "none",
        # the attn row's second seed ran with 2 threads: the report marks the row
        tags.TORCH_THREADS: "2" if (run.row, run.seed) == ("attn", 1) else "1"})
    lines = ["query,first_positive_rank,top1_index,top1_similarity,top1_distance,has_positive,sequence"]
    hits = {s: [] for s in SEQS}
    for q in range(QUERIES):
        rank = 1 if rng.random() < P_HIT[run.row] else int(rng.integers(2, 30))
        seq = SEQS[q % 2]
        hits[seq].append(rank == 1)
        lines.append(f"{q},{rank},{q},{rng.random()!r},1.0,1,{seq}")
    tracking.log_file_text(tracker, text="\n".join(lines) + "\n", name="test_queries_2d3d.csv")
    epoch = 0 if run.row == "none" and run.seed == 1 else 3  # one untrained selection
    metrics = {"test/recall@1": float(np.mean(hits[SEQS[0]] + hits[SEQS[1]])), "best/val/recall@1": 0.5,
               "val/recall@1": 0.1, "best_epoch": float(epoch)}
    metrics.update({f"test/{s}/recall@1": float(np.mean(h)) for s, h in hits.items()})
    tracker.log_metrics(metrics, step=epoch)
    tracker.terminate(status="FINISHED")
    return tracker.run_id


@pytest.fixture(scope="module")
def ws(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, dict[tuple[str, int], str]]]:
    root = tmp_path_factory.mktemp("report-store")
    (root / "studies").mkdir()
    (root / "studies" / "store.yaml").write_text(yaml.safe_dump(STUDY))
    old_cwd, old_uri = Path.cwd(), os.environ.get("MLFLOW_TRACKING_URI")
    os.chdir(root)
    os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{root / 'mlruns' / 'mlflow.db'}"
    try:
        study = load_study("store")
        ids = {(run.row, run.seed): _write_run(run, index=i) for i, run in enumerate(study.runs)}
        # an evaluation run of a checkpoint has the same config hash: it is not a table row
        ev = tracking.start_run(experiment="store", run_name="eval", tags={
            tags.CONFIG_HASH: study.runs[0].config_hash, tags.KIND: tags.EVAL_KIND})
        ev.log_metrics({"test/recall@1": 0.99}, step=0)
        ev.terminate(status="FINISHED")
        yield root, ids
    finally:
        os.chdir(old_cwd)
        if old_uri is None:
            os.environ.pop("MLFLOW_TRACKING_URI", None)
        else:
            os.environ["MLFLOW_TRACKING_URI"] = old_uri


def test_results_from_the_store_carry_ids_epochs_tags_and_sequences(ws) -> None:
    _, ids = ws
    results = rp.load_results(load_study("store"))
    assert {(r.row, r.seed): r.run_id for r in results} == ids  # training runs only, not the eval run
    none1 = next(r for r in results if (r.row, r.seed) == ("none", 1))
    assert none1.selected_epoch == 0 and none1.f1_definition == "paper"
    assert none1.queries is not None and set(none1.queries.sequence.tolist()) == set(SEQS)


def test_report_from_the_store(ws) -> None:
    _, ids = ws
    study = load_study("store")
    table = rp.compute_report(study, results=rp.load_results(study), metrics=("recall_at_1", "best/val/recall@1"),
                              n_boot=100)
    none, attn = (next(r for r in table.rows if r.name == n) for n in ("none", "attn"))
    assert none.run_ids == (ids[("none", 0)], ids[("none", 1)]) and none.epochs == (3, 0)
    assert "U" in none.marks and "P" in none.marks  # untrained selection; paper values without pretrained weights
    assert "N" in attn.marks and "P" not in attn.marks  # mixed threads; no paper values for attn
    assert none.cells["val/recall@1"].mean == pytest.approx(0.5)  # the selected checkpoint's, not the history's
    # runs without recorded parameter shapes: unpaired; 2 seeds a row, a 40-point gap
    assert attn.test == "welch-t" and attn.p_value < 0.05 and attn.delta_ci[0] > 0
    assert table.f1_definition == "paper"


def test_cli_unknown_metric_is_one_line_with_the_known_ones(ws) -> None:
    root, _ = ws
    res = run_i2ploc("report", "store", "-m", "test/s_urban/recal@1", cwd=root)
    line = assert_one_error_line(res, code=2, needle="test/s_urban/recal@1")
    assert "did you mean" in line


def test_cli_report_by_sequence_and_run_ids_in_csv(ws, monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """The real entry point in-process (the error path above runs the installed program)."""
    _, ids = ws
    assert run_cli(monkeypatch, "report", "store", "--by", "sequence", "-f", "csv", "-m", "recall@1") == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert {r["scope"] for r in rows} == {f"test sequence {s}" for s in SEQS}
    urban = next(r for r in rows if r["scope"] == "test sequence s_urban" and r["row"] == "attn")
    assert urban["run_ids"].split() == [ids[("attn", 0)], ids[("attn", 1)]]
    assert float(urban["recall@1_mean"]) > 0.5 and urban["p_holm"] != ""
    assert run_cli(monkeypatch, "report", "store", "-f", "md") == 0
    md = capsys.readouterr().out
    assert f"- none: {ids[('none', 0)]} (seed 0, epoch 3), {ids[('none', 1)]} (seed 1, epoch 0)" in md
    assert "max F1: the paper's definition" in md and "| epoch |" in md


# --------------------------------------------------------------------------- issue 22 item 14, issue 21 item 1
@pytest.mark.parametrize("columns", [80, 120])
def test_cli_rich_table_fits_the_terminal_and_names_what_it_left_out(ws, columns: int) -> None:
    """Through the installed program with COLUMNS set (piped: no terminal): no line wider than the terminal,
    Delta, its interval and p always shown, and a note naming every column left out."""
    root, _ = ws
    res = run_i2ploc("report", "store", cwd=root, env={"COLUMNS": str(columns)})
    assert res.code == 0, res.stderr
    lines = res.stdout.splitlines()
    assert max(len(line) for line in lines) <= columns
    head = "\n".join(lines[:6])  # header cells wrap at spaces ("p" over "(Holm)")
    assert "ΔR@1" in head and "(Holm)" in head and "Δ 95%" in head
    # the rows' Delta interval is whole (wrapped at spaces only, never cut)
    assert "…" not in res.stdout
    note = next(line for line in lines if line.startswith("left out to fit"))
    assert f"left out to fit {columns} columns: " in note and "params" in note


def test_cli_json_has_delta_intervals_tests_and_the_design(ws) -> None:
    root, ids = ws
    res = run_i2ploc("report", "store", "-f", "json", cwd=root)
    assert res.code == 0, res.stderr
    import json

    (table,) = json.loads(res.stdout)
    rows = {r["row"]: r for r in table["rows"]}
    attn = rows["attn"]
    assert attn["test"] == "welch-t" and attn["delta_ci"][0] < attn["cells"]["test/recall@1"]["delta"] < \
        attn["delta_ci"][1]
    assert attn["run_ids"] == [ids[("attn", 0)], ids[("attn", 1)]] and rows["none"]["baseline"] is True
    assert table["design"]["seeds"] == 2 and table["design"]["mde"] > 0
    assert table["no_positive"] == load_study("store").runs[0].config.eval.no_positive
    assert rows["none"]["params"] is None  # runs without recorded counts: none, and no model built for them
    assert any(n.startswith("Δ: test/recall@1 of the row minus 'none', as an expected value") for n in table["notes"])


def test_cli_report_imports_no_torch(ws) -> None:
    """`i2ploc report` builds no model and imports neither torch nor timm (checked in the process itself)."""
    import subprocess
    import sys

    root, _ = ws
    probe = ("import sys\nfrom orchestrator.cli.main import main\nsys.argv = ['i2ploc', 'report', 'store', '-f', 'md']\n"
             "try:\n    main()\nexcept SystemExit as e:\n    code = e.code\nelse:\n    code = 0\n"
             "loaded = [m for m in ('torch', 'timm', 'models.i2ploc') if m in sys.modules]\n"
             "print('LOADED', code, ','.join(loaded) or '-', file=sys.stderr)\n")
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{root / 'mlruns' / 'mlflow.db'}"}
    proc = subprocess.run([sys.executable, "-c", probe], cwd=root, env=env, capture_output=True, text=True, timeout=120)
    line = next(x for x in proc.stderr.splitlines() if x.startswith("LOADED"))
    assert line == "LOADED 0 -", proc.stderr[-2000:]
    assert "| attn |" in proc.stdout  # the table was made


def test_recorded_parameter_counts_fill_the_params_column(ws) -> None:
    study = load_study("store")
    results = [rp.RunResult(**{**r.__dict__, "tags": {**r.tags, tags.PARAMS_TRAINABLE: "1234567"}})
               for r in rp.load_results(study)]
    table = rp.compute_report(study, results=results, n_boot=50)
    assert {r.params for r in table.rows} == {1234567}
    assert "| 1.23 M |" in rp.render(table, fmt="md")


def test_cli_plan_power_takes_the_seed_sd_from_the_finished_runs(ws) -> None:
    root, _ = ws
    res = run_i2ploc("study", "plan", "store", "--power", "--effect", "10", cwd=root)
    assert res.code == 0, res.stderr
    out = " ".join(res.stdout.split())
    assert "from the study's 4 finished runs (pooled within-row SD of test/recall@1, 2 df)" in out
    assert re.search(r"attn: 2 seeds per row as planned -> minimal detectable effect [0-9.]+ points", out)
