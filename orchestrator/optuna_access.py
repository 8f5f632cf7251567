"""The two private members of Optuna that the worker machinery needs, in one place.

Workers lease trials outside `Study.optimize` (a queue trial is popped by switching its state, a
tuning trial carries lease attrs written before it runs), which needs the study's storage and a
trial's storage id. Optuna exposes neither publicly; every use goes through these functions, so an
Optuna release that renames them breaks one module (its tests import this one).
"""

from __future__ import annotations

from typing import Any

from optuna.storages import BaseStorage


def storage_of(study: Any) -> BaseStorage:
    """The storage an `optuna.Study` reads and writes."""
    return study._storage


def trial_id(trial: Any) -> int:
    """The storage's id of a `Trial` or `FrozenTrial` (not its number within the study)."""
    return int(trial._trial_id)
