"""MLflow launch parents are named by study, --set variant and time (issue 22 item 15)."""

from __future__ import annotations

import re
from pathlib import Path

from orchestrator import study as st
from orchestrator.launch import launch_run_name

DEMO = Path(__file__).resolve().parents[2] / "studies" / "demo.yaml"
STAMP = r"\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2}"


def test_a_launch_parent_is_named_by_study_variant_and_time() -> None:
    plain = st.load_study(DEMO)
    assert re.fullmatch(rf"demo run {STAMP}", launch_run_name(plain, launch="run"))
    varied = st.with_overrides(plain, {"train.epochs": 2, "loss.temperature": 0.05})
    name = launch_run_name(varied, launch="work")
    assert re.fullmatch(rf"demo \[train\.epochs=2 loss\.temperature=0\.05\] work {STAMP}", name), name
