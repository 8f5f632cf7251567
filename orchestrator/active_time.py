"""A run's working time over all its attempts (kill -9 and preemption included), kept in its folder.

Reports and ETAs read the metric this records instead of end - start, which would count the downtime
between a kill and the resume.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from orchestrator import tags as T
from orchestrator.util import atomic_write

log = logging.getLogger(__name__)

ACTIVE_FILE = "active_s"  # in the run's folder: working seconds of its earlier attempts


class ActiveClock:
    """A run's working time over all its attempts: what earlier attempts saved in `path`, plus this
    attempt's time so far. Saved at every heartbeat, so a kill -9 loses at most one beat."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.t0 = time.monotonic()
        try:
            self.before = float(path.read_text())
        except (OSError, ValueError):
            self.before = 0.0

    @property
    def seconds(self) -> float:
        return self.before + time.monotonic() - self.t0

    def save(self) -> None:
        try:
            atomic_write(self.path, f"{self.seconds:.3f}")
        except OSError:  # best effort: the run matters more than its clock
            log.debug("could not save the active time to %s", self.path, exc_info=True)


def record_active_time(run_id: str, *, clock: ActiveClock) -> None:
    """The run's working time as a metric (reports and ETAs read it instead of end - start)."""
    from orchestrator import tracking

    clock.save()
    try:
        tracker = tracking.Tracker(run_id=run_id)
        tracker.log_metrics({T.RUN_ACTIVE: clock.seconds}, step=0)
        tracker.flush()
    except Exception:  # the tracking store hiccups: the run's result stands without it
        log.warning("could not log %s for run %s", T.RUN_ACTIVE, run_id, exc_info=True)
