"""Seeds until the answer is clear: a study whose `seeds` is a rule (`{start: 3, max: 16, until: {halfwidth:
3.0}}`) trains the start seeds of every row, then adds seeds in rounds to the rows whose Delta interval
against the baseline is wider than the target, up to `max`.

The rule reads interval WIDTHS only, never whether a difference is significant (stopping on significance
would make every p-value of the table optimistic). Width is not free of the data either: a t interval is
narrow when the seeds happen to agree, and stopping then keeps the small variance estimates in the table.
With 3 seeds (2 df) that raised the type-I error to 0.08-0.10 in simulation, so a row never stops below
MIN_STOP = 5 seeds (rounds add seeds up to 5 whatever the width); from 5 on the level holds
(tests/orchestrator/test_rounds.py: type-I and coverage under the rule).

`next_counts` is the pure decision; `replay` reconstructs, from the runs a store holds, how many rounds
are done and what the next one adds (the same decisions a launch makes, so a resumed launch takes the same
path); `run_rounds` is the loop, one `orchestrator.launch.run_study` per round.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

from orchestrator.study import SeedRule, Study, with_seeds

if TYPE_CHECKING:
    from orchestrator.launch import LaunchResult
    from orchestrator.report import Report, RunResult


def _rule(study: Study) -> SeedRule:
    rule = study.spec.seed_rule
    if rule is None:
        raise ValueError(f"study {study.name!r} has a list of seeds, not a seed rule")
    return rule


def halfwidths(report: Report) -> dict[str, float]:
    """Half-width of each compared row's Delta interval in the metric's printed unit (points for recall@N);
    NaN where the row has no interval (fewer than 2 seeds, no per-query outcomes)."""
    from orchestrator.report.metrics import parse_metric

    metric = report.compared_metric
    factor = 100.0 if metric and parse_metric(metric).base.startswith("recall@") else 1.0
    return {r.name: (r.delta_ci[1] - r.delta_ci[0]) / 2 * factor if all(map(math.isfinite, r.delta_ci)) else math.nan
            for r in report.rows if r.name != report.baseline}


MIN_STOP = 5  # the fewest seeds a row may stop at (module docstring)


def next_counts(*, widths: Mapping[str, float], counts: Mapping[str, int], baseline: str | None,
                rule: SeedRule) -> dict[str, int]:
    """Seeds per row for the next round: `step` more for every row whose interval is wider than the target
    (or has none yet, or has fewer than MIN_STOP seeds) and below `max`; the baseline, part of every
    comparison, grows with the widest-grown row so that a row and the baseline keep the same seed numbers
    (a paired test stays possible)."""
    out = dict(counts)
    for row, width in widths.items():
        if row == baseline:
            continue
        wide = not math.isfinite(width) or width > rule.until.halfwidth or out[row] < MIN_STOP
        if wide and out[row] < rule.max:
            out[row] = min(rule.max, out[row] + rule.step)
    if baseline is not None and baseline in out:
        out[baseline] = max(out[baseline], *(out[r] for r in out if r != baseline))
    return out


@dataclass(frozen=True)
class RoundsState:
    rounds_done: int  # complete rounds (every run of the round finished)
    counts: dict[str, int]  # seeds per row after the last complete round (the start seeds before any)
    widths: dict[str, float]  # Delta half-widths after the last complete round ({} before any)
    next_counts: dict[str, int] | None  # the round to train now (in progress or next); None when stopped

    @property
    def stopped(self) -> bool:
        return self.next_counts is None

    def adds(self) -> dict[str, int]:
        """Seeds the next round adds per row (rows it does not touch left out)."""
        if self.next_counts is None:
            return {}
        if self.rounds_done == 0:
            return dict(self.next_counts)
        return {row: n - self.counts[row] for row, n in self.next_counts.items() if n > self.counts[row]}


def replay(study: Study, *, results: Sequence[RunResult], finished: set[str], n_boot: int = 200) -> RoundsState:
    """Where the rounds stand given the finished config hashes and the runs' results (pure)."""
    from orchestrator.report import compute_report

    rule = _rule(study)
    counts = {row: rule.start for row in study.rows}
    done, widths, previous = 0, {}, dict(counts)
    while True:
        current = with_seeds(study, counts)
        if any(r.config_hash not in finished for r in current.unique_runs()):
            return RoundsState(rounds_done=done, counts=previous, widths=widths, next_counts=counts)
        done += 1
        table = compute_report(current, results=results, metrics=(rule.until.metric,), n_boot=n_boot)
        widths = halfwidths(table)
        new = next_counts(widths=widths, counts=counts, baseline=study.baseline, rule=rule)
        if new == counts:
            return RoundsState(rounds_done=done, counts=counts, widths=widths, next_counts=None)
        previous, counts = counts, new


def stored_state(study: Study) -> RoundsState:
    """`replay` on what the tracking store holds (every seed the rule may use is looked up)."""
    from orchestrator.launch import finished_hashes
    from orchestrator.report import load_results

    widest = with_seeds(study, {row: _rule(study).max for row in study.rows})
    return replay(study, results=load_results(widest), finished=finished_hashes(widest))


def current_study(study: Study) -> Study:
    """A seed-rule study with the seeds of its round in progress (or its last round when stopped): what
    `report` tables and `plan` lists; a study with a list of seeds is returned as it is."""
    if study.spec.seed_rule is None:
        return study
    state = stored_state(study)
    return with_seeds(study, state.next_counts or state.counts)


def rounds_lines(study: Study) -> list[str]:
    """What `study plan` prints for a study with a seed rule: rounds done, the widths, what comes next."""
    rule = _rule(study)
    state = stored_state(study)
    lines = [f"seed rule: start {rule.start}, +{rule.step} per round up to {rule.max} seeds a row, until the Δ "
             f"interval of {rule.until.metric} is at most ±{rule.until.halfwidth:g}; rounds done: {state.rounds_done}"]
    if state.widths:
        lines.append("Δ half-widths after the last round: " + ", ".join(
            f"{row} ±{w:.1f}" if math.isfinite(w) else f"{row} none" for row, w in state.widths.items()))
    if state.stopped:
        wide = [r for r, w in state.widths.items() if not w <= rule.until.halfwidth]
        lines.append("stopped: every Δ interval is narrow enough" if not wide else
                     f"stopped: {', '.join(wide)} reached {rule.max} seeds with a wider interval")
    else:
        adds = state.adds()
        lines.append(f"round {state.rounds_done + 1} adds: " + ", ".join(
            f"{row} +{n} (to {state.next_counts[row]})" for row, n in adds.items()))  # type: ignore[index]
    return lines


def run_rounds(study: Study, **launch: Any) -> LaunchResult:
    """Run the study's seed rule to its end: `orchestrator.launch.run_study(<study with this round's seeds>,
    **launch)` per round (the keyword arguments are run_study's, passed through unchanged), then the next
    round from the Delta interval widths, until no row needs more seeds. Stops early, returning that
    round's result, when a round does not finish. The result counts every round's runs."""
    from orchestrator.launch import finished_hashes, run_study
    from orchestrator.report import compute_report, load_results

    rule = _rule(study)
    counts = {row: rule.start for row in study.rows}
    total: LaunchResult | None = None
    while True:
        current = with_seeds(study, counts)
        result = run_study(current, **launch)
        total = result if total is None else replace(
            result, executed=total.executed + result.executed, wall_s=total.wall_s + result.wall_s,
            runs_s=total.runs_s + result.runs_s)  # runs: the last round's lines cover every seed so far
        if not result.complete or not finished_hashes(current) >= {r.config_hash for r in current.unique_runs()}:
            return total
        table = compute_report(current, results=load_results(current), metrics=(rule.until.metric,), n_boot=200)
        new = next_counts(widths=halfwidths(table), counts=counts, baseline=study.baseline, rule=rule)
        if new == counts:
            return total
        counts = new
