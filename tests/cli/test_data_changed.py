"""A study's finished runs count as done only on the data they trained on: regenerating or
re-preparing the data folder in place (its dataset digest changes) makes their configs pending
again (`study plan` warns), keeps them out of `report`, and `study run` trains them again. Through
the installed `i2ploc`, with real training runs on a minimal prepared dataset."""

from __future__ import annotations

import shutil
from pathlib import Path

from cli_helpers import run_i2ploc

STUDY = """\
name: dc
description: data changes under finished runs
base: {{preset: tiny, data: {{path: {data}}}, train: {{epochs: 1, batch_size: 2}}, eval: {{diagnostics: false}}}}
seeds: [0]
baseline: a
rows:
  a: {{loss.euc_weight: 0}}
"""


def test_runs_on_data_regenerated_in_place_run_again(project: Path, prepared: Path) -> None:
    data = project / "data"
    shutil.copytree(prepared, data)
    (project / "studies").mkdir()
    (project / "studies" / "dc.yaml").write_text(STUDY.format(data=data))
    first = run_i2ploc("study", "run", "dc", "--workers", "1", cwd=project, timeout=300)
    assert first.code == 0, first.stderr
    plan = run_i2ploc("study", "plan", "dc", cwd=project)
    assert plan.code == 0 and "1 done" in " ".join(plan.stdout.split()), plan.stdout
    assert run_i2ploc("report", "dc", cwd=project).code == 0

    # The same folder, regenerated: one training frame moved (the index is what the digest reads).
    index = data / "s_train" / "index.csv"
    index.write_text(index.read_text().replace(",3.0,0.0,", ",3.5,0.0,", 1))
    plan = run_i2ploc("study", "plan", "dc", cwd=project)
    shown = " ".join(plan.stdout.split())
    assert plan.code == 0 and "0 done" in shown and "1 pending" in shown, plan.stdout
    assert "trained on data that has changed since" in plan.stderr
    report = run_i2ploc("report", "dc", cwd=project)
    assert report.code == 2 and "has no finished runs" in report.stderr
    again = run_i2ploc("study", "run", "dc", "--workers", "1", cwd=project, timeout=300)
    assert again.code == 0, again.stderr
    assert "trained on data that has changed since" in again.stderr
    assert "1 executed" in " ".join(again.stdout.split()) or "1 executed" in again.stderr, again.stdout
    plan = run_i2ploc("study", "plan", "dc", cwd=project)
    assert "1 done" in " ".join(plan.stdout.split()), plan.stdout
    assert run_i2ploc("report", "dc", cwd=project).code == 0
