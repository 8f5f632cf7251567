"""Reading a study's finished runs from the tracking store into RunResults, and building reports."""

from __future__ import annotations

import csv
import io
import logging
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from orchestrator import tags
from orchestrator.data.lineage import CurrentDigests
from orchestrator.errors import UserError
from orchestrator.report.compute import QueryOutcomes, Report, RunResult, compute_report, resolve_metrics
from orchestrator.report.metrics import parse_metric, sequences
from orchestrator.study import DEFAULT_METRICS, Study

log = logging.getLogger(__name__)

QUERIES_ARTIFACT = "{split}_queries_2d3d.csv"


def outcomes_from_csv(text: str) -> QueryOutcomes:
    """The runner's per-query CSV (evaluate.QueryRecords.to_csv); a `sequence` column is read when present."""
    rows = list(csv.DictReader(io.StringIO(text)))
    seq = np.array([r["sequence"] for r in rows]) if rows and "sequence" in rows[0] else None
    return QueryOutcomes(query=np.array([int(r["query"]) for r in rows], dtype=np.int64),
                         rank=np.array([int(r["first_positive_rank"]) for r in rows], dtype=np.int64),
                         top1_similarity=np.array([float(r["top1_similarity"]) for r in rows], dtype=np.float64),
                         sequence=seq)


def load_results(study: Study, *, cache: Path | None = None) -> list[RunResult]:
    """The latest FINISHED training run per config hash of the study, with its per-query test outcomes.

    Runs that trained on other data than the study's folders hold now (`CurrentDigests`) are left out:
    a table never mixes results of regenerated data with the old ones."""
    from orchestrator import tracking

    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # no bars in a report
    planned = {r.config_hash: r for r in study.unique_runs()}
    data = CurrentDigests.for_runs(planned.values())
    latest: dict[str, tracking.RunSummary] = {}
    for rec in tracking.find_runs(experiment=study.name):
        h = rec.tags.get(tags.CONFIG_HASH)
        # evaluation runs of a checkpoint carry the same config hash: only training runs make the table
        if (h in planned and rec.status == "FINISHED" and rec.tags.get(tags.KIND, tags.TRAIN_KIND) == tags.TRAIN_KIND
                and data.current_run(rec)):
            latest[h] = rec
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        dst = cache or Path(tmp)
        for h, rec in latest.items():
            run = planned[h]
            queries = None
            name = QUERIES_ARTIFACT.format(split="test")
            try:
                path = tracking.download_artifact(rec.run_id, name, dst=dst / rec.run_id)
                queries = outcomes_from_csv(path.read_text())
            except Exception as err:  # an older run without per-query outcomes: point values only
                log.debug("no %s for run %s: %s", name, rec.run_id, err)
            out.append(RunResult(row=run.row, seed=run.seed, config_hash=h, run_id=rec.run_id, metrics=rec.metrics,
                                 duration_s=rec.active_seconds, queries=queries, no_positive=run.config.eval.no_positive,
                                 tags=rec.tags, params=rec.params))
    return out


def row_parameters(study: Study) -> dict[str, int | None]:
    """Trainable parameters of each row's model (built on CPU from its config, weights not loaded)."""
    try:
        from models.i2ploc import build_model
    except ImportError:
        return {}
    counts: dict[str, int | None] = {}
    cache: dict[str, int | None] = {}
    for row in study.rows:
        model_cfg = study.runs_of(row)[0].config.model.model_copy(update={"pretrained": None})
        key = model_cfg.model_dump_json()
        if key not in cache:
            try:
                model = build_model(model_cfg)
                cache[key] = sum(p.numel() for p in model.parameters() if p.requires_grad)
            except Exception as err:  # a model that cannot be built here is reported, not fatal for the table
                log.warning("could not count parameters of row %s: %s", row, err)
                cache[key] = None
        counts[row] = cache[key]
    return counts


def build_report(study: Study, *, metrics: Sequence[str] | None = None, n_boot: int = 1000) -> Report:
    """The study's table from the tracking store (`metrics` None: the default columns)."""
    return compute_report(study, results=load_results(study), metrics=metrics, params=row_parameters(study),
                          n_boot=n_boot)


def build_reports(study: Study, *, metrics: Sequence[str] | None = None, by: str = "row",
                  n_boot: int = 1000) -> list[Report]:
    """`by="row"`: [the study's table]; `by="sequence"`: one table per test sequence (the store is read once).

    A study without finished runs gives its (empty) pooled table either way, for the caller to say so.
    """
    if by not in ("row", "sequence"):
        raise ValueError(f"by must be 'row' or 'sequence', got {by=}")
    results = load_results(study)
    params = row_parameters(study) if results else {}
    table = compute_report(study, results=results, metrics=metrics, params=params, n_boot=n_boot)
    if by == "row" or not any(r.seeds for r in table.rows):
        return [table]
    return sequence_reports(study, results=results, metrics=metrics or DEFAULT_METRICS, params=params,
                            n_boot=n_boot)


def sequence_reports(study: Study, *, results: Sequence[RunResult], metrics: Sequence[str] = DEFAULT_METRICS,
                     params: dict[str, int | None] | None = None, n_boot: int = 1000) -> list[Report]:
    """One table per test sequence (urban and highway apart, as the paper's Tab. 2), from `test/SEQ/...`.

    The test metrics of `metrics` are shown per sequence; validation columns do not apply and are left out.
    UserError when no run logged per-sequence metrics.
    """
    found = sequences(results)
    if not found:
        raise UserError(f"study {study.name!r}: no run logged per-sequence test metrics (test/SEQ/recall@1, ...); "
                        "runs from before per-sequence logging have the pooled test split only")
    resolve_metrics(metrics, results=())  # spelling only: the per-sequence names are checked below
    out = []
    for seq in found:
        names = []
        for text in metrics:
            m = parse_metric(text)
            if m.split != "test":
                continue
            parts = ["test", seq, *(["3d2d"] if m.direction == "3d2d" else []), m.base]
            names.append("/".join(parts))
        out.append(compute_report(study, results=results, metrics=names, params=params, n_boot=n_boot,
                                  scope=f"test sequence {seq}"))
    return out
