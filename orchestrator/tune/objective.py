"""A tuning trial's objective: the value of its best *trained* epoch, never the untrained model's.

The training loop validates before training (epoch 0) and keeps the best checkpoint over every
validation, epoch 0 included, so a run whose training only made things worse reports the untrained
model's number; scored that way, a short search ties its bad trials at the untrained value (issue
21: 4 of 6 trials of a short tune scored exactly 0.2763) and parameter importance is computed on
ties. Here a run's score for an epoch metric (`val/...`) is read from its per-epoch history in
MLflow over epochs 1..E only: the best epoch by the first objective (earliest on ties), every
other epoch metric at that same epoch, so a multi-objective trial describes one model. The
history is the MLflow run's, not what one process saw: a trial resumed after a dead worker has
every epoch there. Metrics that are not per epoch (`run/duration_s`, `test/...`) are the run's
final values. A run with no trained epoch in its history (a stand-in run function that logs none)
keeps the final value, with a warning.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Mapping, Sequence

log = logging.getLogger(__name__)

EPOCH_PREFIX = "val/"  # metrics the loop logs once per validation, at step = epoch


def best_trained_epoch(history: Iterable[tuple[int, float]], *, direction: str) -> int | None:
    """The epoch >= 1 with the best finite value (earliest on ties); None when no epoch trained.

    `history` is [(epoch, value), ...] as MLflow keeps it; an epoch logged twice (a run restarted
    from its last checkpoint repeats it) counts with its best value.
    """
    sign = -1.0 if direction == "maximize" else 1.0
    best: tuple[float, int] | None = None
    for epoch, value in history:
        if epoch < 1 or not math.isfinite(value):
            continue
        key = (sign * value, int(epoch))
        if best is None or key < best:
            best = key
    return None if best is None else best[1]


def trained_values(histories: Mapping[str, Sequence[tuple[int, float]]], *, names: Sequence[str],
                   directions: Sequence[str], final: Mapping[str, float]) -> list[float] | None:
    """Each objective at the best trained epoch of the first (pure; see the module docstring).

    `histories`: {metric: [(epoch, value), ...]} for the epoch metrics among `names`; `final`: the
    run's final metrics, read for the others. None when the first objective has no trained epoch.
    """
    first = names[0]
    epoch = best_trained_epoch(histories.get(first, ()), direction=directions[0]) \
        if first.startswith(EPOCH_PREFIX) else None
    if first.startswith(EPOCH_PREFIX) and epoch is None:
        return None
    out = []
    for name in names:
        if not name.startswith(EPOCH_PREFIX):
            out.append(float(final[name]))
            continue
        at = [v for e, v in histories.get(name, ()) if e == epoch and math.isfinite(v)]
        sign = -1.0 if directions[names.index(name)] == "maximize" else 1.0
        out.append(min(at, key=lambda v: sign * v) if at else float(final[name]))
    return out


def objective_values(run_id: str, *, names: Sequence[str], directions: Sequence[str],
                     metrics: Mapping[str, float]) -> list[float]:
    """A finished trial run's objective values (`names` in order), from its MLflow history."""
    from orchestrator import tracking

    histories = {n: tracking.metric_history(run_id, n) for n in names if n.startswith(EPOCH_PREFIX)}
    values = trained_values(histories, names=names, directions=directions, final=metrics)
    if values is None:
        log.warning("run %s logged no trained epoch of %s: its final value is the trial's score", run_id, names[0])
        return [float(metrics[n]) for n in names]
    return values
