"""The shipped paper studies: trained as the paper's ablations were, with the paper's tables as references."""

from __future__ import annotations

from pathlib import Path

import pytest

from orchestrator.study import load_study

STUDIES = Path(__file__).resolve().parents[2] / "studies"


@pytest.mark.parametrize("name", ["paper-modules", "paper-tokens"])
def test_ablations_train_on_the_query_frames_and_every_row_has_the_papers_values(name: str) -> None:
    study = load_study(STUDIES / f"{name}.yaml")
    assert {run.config.data.train_frames for run in study.runs} == {"queries"}
    assert study.spec.reference is not None
    assert set(study.spec.reference.values) == set(study.rows)
    for values in study.spec.reference.values.values():
        assert set(values) == {"recall@1", "recall@5", "recall@20", "max_f1"}


def test_token_study_carries_table_5() -> None:
    study = load_study(STUDIES / "paper-tokens.yaml")
    ref = study.spec.reference.values
    assert len(ref) == 10
    assert ref["point_tokens=512,saliency=off"] == {"recall@1": 54.52, "recall@5": 74.10, "recall@20": 93.37,
                                                    "max_f1": 0.71}
    assert ref["point_tokens=4096,saliency=on"]["recall@1"] == 56.93
    # the 3072-token rows are Tab. 4's "none" and "Attn" rows
    modules = load_study(STUDIES / "paper-modules.yaml").spec.reference.values
    assert ref["point_tokens=3072,saliency=off"] == modules["none"]
    assert ref["point_tokens=3072,saliency=on"] == modules["Attn"]
