"""Store repair: what processes that died (kill -9, a lost node) left behind, put right in one place.

- Ghost launches: a launch parent run left RUNNING by a launcher that is gone ends KILLED.
- Dead attempts: training runs left RUNNING beside a FINISHED run of the same config (a worker killed
  right after its run ended) are closed and soft-deleted; a FINISHED run without its active-time
  metric gets the time its folder saved.
- Orphans of one config or trial: the attempts a retry could not reopen (their worker died before
  the first checkpoint), closed so that exactly one run per config hash (or trial and seed) stays.

`repair_study` is the one entry point: `study plan`, `study run` / `work` and `tune run` call it
before they read the store. The per-run closers are also called by the workers right after a run.
"""

from __future__ import annotations

import logging
import platform
import time
from dataclasses import dataclass
from pathlib import Path

from orchestrator import tags as T
from orchestrator import tracking
from orchestrator import workers as w
from orchestrator.active_time import ACTIVE_FILE, ActiveClock, record_active_time
from orchestrator.config import HASH_PATTERN
from orchestrator.data.lineage import CurrentDigests
from orchestrator.study import Study

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Repaired:
    ghost_launches: list[str]  # launch run ids closed KILLED
    dead_attempts: list[str]  # config hashes tidied


def repair_study(study: Study, *, grace_s: float = w.GRACE_S, checkpoints: Path = w.CHECKPOINTS) -> Repaired:
    """Everything dead processes of this study left in the tracking store, put right (see the module docstring)."""
    return Repaired(ghost_launches=close_ghost_launches(study, grace_s=grace_s),
                    dead_attempts=close_dead_attempts(study, checkpoints=checkpoints))


def close_ghost_launches(study: Study, *, grace_s: float = w.GRACE_S) -> list[str]:
    """Launch parents left RUNNING by a launcher that is gone (kill -9, a lost machine) end KILLED.

    A launch records its host and pid and refreshes a heartbeat tag while it runs: on this host a
    dead pid decides at once, elsewhere a heartbeat older than the grace period. Returns the run ids closed.
    """
    host, now, closed = platform.node(), time.time(), []
    for r in tracking.find_runs(experiment=study.name, tags={T.KIND: T.LAUNCH_KIND}):
        if r.status != "RUNNING" or T.LAUNCH_PID not in r.tags:
            continue
        if r.tags.get(T.HOST) == host:
            gone = not w.pid_alive(int(r.tags[T.LAUNCH_PID]))
        else:
            gone = now - float(r.tags.get(T.HEARTBEAT, r.start_s or 0.0)) > grace_s
        if gone:
            tracking.close_ghost(r.run_id, reason=f"launch process {r.tags.get(T.HOST, '?')}:{r.tags[T.LAUNCH_PID]} "
                                                  "is gone; closed when the study was opened again")
            log.warning("launch %s of %s was left RUNNING by a process that is gone: marked KILLED",
                        r.run_id, study.name)
            closed.append(r.run_id)
    return closed


def close_dead_attempts(study: Study, *, checkpoints: Path = w.CHECKPOINTS) -> list[str]:
    """The clean-up a worker killed right after its run ended FINISHED did not do: training runs left
    RUNNING beside a FINISHED run of the same config hash (dead attempts of it) are closed and
    soft-deleted, and a FINISHED run without the active-time metric gets the time its run folder
    saved. Nothing is left to run for these configs, so no worker would do it. Returns the hashes tidied."""
    runs = [r for r in tracking.find_runs(experiment=study.name)
            if T.ROW in r.tags and r.tags.get(T.KIND, T.TRAIN_KIND) == T.TRAIN_KIND]
    # A run finished on data since regenerated is no reason to close a new attempt.
    data = CurrentDigests.for_runs(study.unique_runs())
    finished = {r.tags[T.CONFIG_HASH]: r for r in runs
                if r.status == "FINISHED" and HASH_PATTERN.fullmatch(r.tags.get(T.CONFIG_HASH, ""))  # a path below
                and data.current_run(r)}
    tidied = []
    for h, keep in finished.items():
        dead = any(r.status == "RUNNING" and r.tags.get(T.CONFIG_HASH) == h for r in runs)
        clock = checkpoints / study.name / h / ACTIVE_FILE
        untimed = T.RUN_ACTIVE not in keep.metrics and clock.is_file()
        if dead:
            close_orphans(experiment=study.name, config_hash=h, keep=keep.run_id)
        if untimed:
            record_active_time(keep.run_id, clock=ActiveClock(clock))
        if dead or untimed:
            log.warning("run %s of %s finished but its worker was killed before tidying up: done now", h, study.name)
            tidied.append(h)
    return tidied


def close_orphans(*, experiment: str, config_hash: str, keep: str) -> None:
    """Runs of this config hash left RUNNING by a worker killed before its first checkpoint (the
    retry could not reopen them, so it made a new run): deleted (MLflow's soft delete, restorable),
    so that exactly one run per config hash stays visible. The queue runs a hash on one worker at
    a time, so any other RUNNING run of it is a dead attempt."""
    try:
        for r in tracking.find_runs(experiment=experiment, tags={T.CONFIG_HASH: config_hash}):
            if r.run_id != keep and r.status == "RUNNING" and T.ROW in r.tags:
                tracking.close_orphan(r.run_id, reason=f"worker died before its first checkpoint; rerun as {keep}")
    except Exception:
        log.warning("could not close the dead attempts of run %s", config_hash, exc_info=True)


def close_trial_orphans(*, experiment: str, key: str, seed: int, keep: str, number: int) -> None:
    """MLflow runs of this trial key and seed left RUNNING by a worker that died before its first
    checkpoint (the retry could not reopen them): they end FAILED, matching the released trial."""
    for r in tracking.find_runs(experiment=experiment, tags={T.TRIAL_KEY: key, T.SEED: str(seed)}):
        if r.run_id != keep and r.status == "RUNNING":
            tracking.Tracker(run_id=r.run_id).terminate(
                status="FAILED", error=f"worker died before its first checkpoint; retried as trial {number}")
