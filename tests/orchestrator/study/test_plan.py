"""orchestrator.study.plan: states and duration estimates from tracking records."""

from __future__ import annotations

import pytest
from study_cases import parse

from orchestrator.study import RunRecord, make_plan, remaining_seconds


# ----------------------------------------------------------------------------- plan
def test_plan_states_and_estimates() -> None:
    s = parse(seeds=[0, 1, 2])
    a0, a1, a2, b0, b1, b2 = (r.config_hash for r in s.runs)
    records = [RunRecord(run_id="1", config_hash=a0, status="FINISHED", duration_s=100.0),
               RunRecord(run_id="2", config_hash=a1, status="FAILED", duration_s=None),
               RunRecord(run_id="3", config_hash=b0, status="FINISHED", duration_s=300.0),
               RunRecord(run_id="4", config_hash=b1, status="RUNNING", duration_s=None),
               RunRecord(run_id="5", config_hash=a1, status="FINISHED", duration_s=120.0)]  # a retry finished
    plan = {(e.run.row, e.run.seed): e for e in make_plan(s, records=records)}
    assert plan["a", 0].state == "done" and plan["a", 0].duration_s == 100.0 and not plan["a", 0].estimated
    assert plan["a", 1].state == "done"
    assert plan["b", 1].state == "running" and plan["b", 2].state == "pending"
    assert plan["a", 2].duration_s == pytest.approx(110.0) and plan["a", 2].estimated  # mean of row a
    assert plan["b", 2].duration_s == pytest.approx(300.0)
    left = remaining_seconds(list(plan.values()), workers=2)
    assert left == pytest.approx((110.0 + 300.0 + 300.0) / 2)


def test_plan_with_nothing_finished_has_no_estimate() -> None:
    plan = make_plan(parse(), records=[])
    assert all(e.state == "pending" and e.duration_s is None for e in plan)
    assert remaining_seconds(plan) is None


