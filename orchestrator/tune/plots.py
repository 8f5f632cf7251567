"""Optuna's own plots of a tuned row (optimisation history, parameter importances) as PNGs on the
tune parent run, drawn by optuna.visualization's matplotlib backend on Agg (no display)."""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable
from typing import Any

import matplotlib

matplotlib.use("Agg", force=False)  # files only; a user's own interactive backend is left alone
import matplotlib.pyplot as plt  # noqa: E402
import optuna  # noqa: E402
from optuna.trial import FrozenTrial, TrialState  # noqa: E402

log = logging.getLogger(__name__)

PLOTS_DIR = "plots"
HISTORY_PNG = "tune_history.png"
IMPORTANCE_PNG = "tune_param_importances.png"
PLOTS_ERROR_TAG = "i2ploc.tune_plots_error"  # why a plot is missing (e.g. too few complete trials)
IMPORTANCE_SEED = 0  # fANOVA's forest: the same study gives the same picture


def _first_value(t: FrozenTrial) -> float:
    return float(t.values[0])


def search_figures(study: optuna.Study, *, objective: str) -> tuple[dict[str, Any], dict[str, str]]:
    """({artifact name: Figure}, {artifact name: why it was not drawn}) for the study's COMPLETE trials.

    The first objective is plotted in both (a two-objective study too: the front is in the summary).
    """
    from optuna.importance import FanovaImportanceEvaluator
    from optuna.visualization import matplotlib as ovm

    figures: dict[str, Any] = {}
    skipped: dict[str, str] = {}
    complete = [t for t in study.get_trials(deepcopy=False) if t.state == TrialState.COMPLETE]
    draws: dict[str, tuple[int, Callable[[], Any]]] = {
        HISTORY_PNG: (1, lambda: ovm.plot_optimization_history(study, target=_first_value, target_name=objective)),
        IMPORTANCE_PNG: (2, lambda: ovm.plot_param_importances(
            study, target=_first_value, target_name=objective,
            evaluator=FanovaImportanceEvaluator(seed=IMPORTANCE_SEED))),
    }
    for name, (needed, draw) in draws.items():
        if len(complete) < needed:
            skipped[name] = f"needs {needed} complete trial(s), has {len(complete)}"
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                ax = draw()
        except Exception as err:  # e.g. every trial has the same parameters: no importance to compute
            skipped[name] = f"{type(err).__name__}: {err}"
            continue
        fig = ax.figure
        fig.set_size_inches(8, 5)
        fig.tight_layout()
        figures[name] = fig
    return figures, skipped


def log_search_plots(study: optuna.Study, *, objective: str, parent_run_id: str) -> list[str]:
    """Draw and upload the plots to the tune parent run; returns the artifact paths written."""
    from orchestrator import tracking

    tracker = tracking.Tracker(run_id=parent_run_id)
    figures, skipped = search_figures(study, objective=objective)
    written = []
    try:
        for name, fig in figures.items():
            path = f"{PLOTS_DIR}/{name}"
            tracker.log_figure(fig, artifact_file=path)
            written.append(path)
    finally:
        for fig in figures.values():
            plt.close(fig)
    if skipped:
        tracker.set_tags({PLOTS_ERROR_TAG: "; ".join(f"{k}: {v}" for k, v in skipped.items())})
        log.info("tune plots not drawn: %s", "; ".join(f"{k} ({v})" for k, v in skipped.items()))
    return written
