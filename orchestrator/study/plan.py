"""The plan of a study: every unique run with its state and a duration, from what the tracking
store says (as RunRecords handed in: this module reads no store itself)."""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

from orchestrator.study.expand import PlannedRun, Study
from orchestrator.tags import PREEMPTED as PREEMPTED_TAG

RunState = Literal["done", "running", "failed", "pending"]


@dataclass(frozen=True)
class RunRecord:
    """What the tracking store says about one run of a config hash (see tracking.find_runs)."""

    run_id: str
    config_hash: str
    status: str  # MLflow status: RUNNING, FINISHED, FAILED, KILLED, SCHEDULED
    duration_s: float | None  # finished runs: wall time of the run
    metrics: Mapping[str, float] = field(default_factory=dict)
    tags: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class PlanEntry:
    run: PlannedRun
    state: RunState
    also_rows: tuple[str, ...]  # other rows sharing this config (same hash)
    duration_s: float | None  # measured (done) or estimated (others); None when nothing is known
    estimated: bool
    run_id: str | None


def run_state(records: Iterable[RunRecord]) -> tuple[RunState, RunRecord | None]:
    """A FINISHED record wins; else the latest record's status decides."""
    recs = list(records)
    for r in recs:
        if r.status == "FINISHED":
            return "done", r
    if not recs:
        return "pending", None
    last = recs[-1]
    if last.status in ("RUNNING", "SCHEDULED"):
        return "running", last
    if last.status == "KILLED" and PREEMPTED_TAG in (last.tags or {}):
        return "pending", last  # stopped by a signal after a checkpoint: it resumes, nothing failed
    return "failed", last


def make_plan(study: Study, *, records: Iterable[RunRecord]) -> list[PlanEntry]:
    """Every unique run with its state and a duration (measured, or estimated from finished runs).

    The estimate for a run is the mean duration of finished runs of its row, else of the whole
    study; None when nothing has finished yet.
    """
    by_hash: dict[str, list[RunRecord]] = {}
    for rec in records:
        by_hash.setdefault(rec.config_hash, []).append(rec)
    owners: dict[str, list[str]] = {}
    for run in study.runs:
        owners.setdefault(run.config_hash, []).append(run.row)

    finished: dict[str, list[float]] = {}
    states = {}
    for run in study.unique_runs():
        state, rec = run_state(by_hash.get(run.config_hash, []))
        states[run.config_hash] = (state, rec)
        if state == "done" and rec is not None and rec.duration_s is not None:
            finished.setdefault(run.row, []).append(rec.duration_s)
    all_finished = [d for ds in finished.values() for d in ds]

    out = []
    for run in study.unique_runs():
        state, rec = states[run.config_hash]
        if state == "done" and rec is not None and rec.duration_s is not None:
            duration, estimated = rec.duration_s, False
        else:
            pool = finished.get(run.row) or all_finished
            duration, estimated = (statistics.fmean(pool) if pool else None), True
        others = tuple(r for r in dict.fromkeys(owners[run.config_hash]) if r != run.row)
        out.append(PlanEntry(run=run, state=state, also_rows=others, duration_s=duration, estimated=estimated,
                             run_id=rec.run_id if rec else None))
    return out


def remaining_seconds(plan: Sequence[PlanEntry], *, workers: int = 1) -> float | None:
    """Estimated wall time of what is left with `workers` parallel workers (None: unknown)."""
    todo = [e for e in plan if e.state != "done"]
    if not todo:
        return 0.0
    if any(e.duration_s is None for e in todo):
        return None
    return math.fsum(e.duration_s for e in todo if e.duration_s is not None) / max(1, workers)


