"""Reading a study's finished runs from the tracking store into RunResults, and building reports."""

from __future__ import annotations

import csv
import io
import logging
import os
import tempfile
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from orchestrator import tags
from orchestrator.data.lineage import CurrentDigests
from orchestrator.errors import UserError
from orchestrator.report.compute import (
    QueryOutcomes,
    Report,
    RunResult,
    compute_report,
    recorded_parameters,
    resolve_metrics,
    table_notes,
)
from orchestrator.report.metrics import NO_POSITIVE_PARAM, parse_metric, sequences
from orchestrator.stats import holm, minimal_detectable_effect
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
                                 duration_s=rec.active_seconds, queries=queries,
                                 no_positive=rec.params.get(NO_POSITIVE_PARAM) or run.config.eval.no_positive,
                                 tags=rec.tags, params=rec.params))
    return out


def row_parameters(study: Study, *, results: Sequence[RunResult] = ()) -> dict[str, int | None]:
    """Trainable parameters of each row's model as its runs recorded them at training time (tags.PARAMS_TRAINABLE).

    Never builds a model (a report imports no torch): rows whose runs predate the recording get None ('-')."""
    return {row: recorded_parameters([r for r in results if r.row == row]) for row in study.rows}


def build_report(study: Study, *, metrics: Sequence[str] | None = None, n_boot: int = 1000) -> Report:
    """The study's table from the tracking store (`metrics` None: the default columns)."""
    results = load_results(study)
    return compute_report(study, results=results, metrics=metrics, params=row_parameters(study, results=results),
                          n_boot=n_boot)


def build_reports(study: Study, *, metrics: Sequence[str] | None = None, by: str = "row",
                  n_boot: int = 1000) -> list[Report]:
    """`by="row"`: [the study's table]; `by="sequence"`: one table per test sequence (the store is read once).

    A study without finished runs gives its (empty) pooled table either way, for the caller to say so.
    """
    if by not in ("row", "sequence"):
        raise ValueError(f"by must be 'row' or 'sequence', got {by=}")
    results = load_results(study)
    params = row_parameters(study, results=results)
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
    return holm_over_tables(out, results=results)


def holm_over_tables(tables: Sequence[Report], *, results: Sequence[RunResult]) -> list[Report]:
    """Holm over every comparison of several tables at once (rows x sequences): one family, one correction."""
    keys = [(i, j) for i, t in enumerate(tables) for j, r in enumerate(t.rows) if r.p_value is not None]
    adjusted = dict(zip(keys, holm([tables[i].rows[j].p_value for i, j in keys]), strict=True))
    family = max(1, len(keys))
    out = []
    for i, t in enumerate(tables):
        rows = tuple(replace(r, p_adjusted=adjusted.get((i, j))) for j, r in enumerate(t.rows))
        design = t.design and replace(t.design, comparisons=family, mde=minimal_detectable_effect(
            seed_sd=t.design.seed_sd, seeds=t.design.seeds, comparisons=family))
        t = replace(t, rows=rows, design=design,
                    family=f"{len(keys)} comparisons (rows x {len(tables)} test sequences)")
        out.append(replace(t, notes=tuple(table_notes(t, results=results))))
    return out
