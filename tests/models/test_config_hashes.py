"""Config hashes of existing families, pinned before the model config became one class per family.

A run's identity is the hash of its resolved config; splitting ModelConfig by `family` must not
move the hash of any config that could be written before (finished runs would train again).
The values were computed on the code before the split (commit 31f4994).
"""

from __future__ import annotations

import pytest

from orchestrator.config import config_hash, resolve_config

PINNED = [
    ("tiny", {}, "f618dd54b682"),
    ("paper", {}, "f463c84fbc23"),
    ("tiny", {"model.family": "ae_spherical", "model.group_size": 1, "loss.kind": "triplet",
              "train.recipe": "ae_spherical"}, "8803545f8a52"),
    ("small", {"model.family": "lip_loc", "model.group_size": 1, "loss.kind": "clip_soft",
               "loss.temperature": 1.0}, "dc7eb2a4355c"),
    ("tiny", {"model.family": "lip_loc", "model.lip_encoder": "vit", "model.group_size": 1}, "fbc512405a25"),
    ("paper", {"model.family": "ae_spherical", "model.point_tokens": 4096, "model.group_size": 1}, "9f569d941ee5"),
]


# Defaults changed since by issue 21 (eval.no_positive exclude -> fail; the tiny preset's train.precision
# auto -> fp32): the configs of those runs say their old values, and keep their hashes.
BEFORE_ISSUE_21 = {"eval.no_positive": "exclude"}
TINY_BEFORE_ISSUE_21 = {**BEFORE_ISSUE_21, "train.precision": "auto"}


@pytest.mark.parametrize(("preset", "overrides", "expected"), PINNED)
def test_existing_config_hashes_do_not_move(preset: str, overrides: dict, expected: str) -> None:
    old = TINY_BEFORE_ISSUE_21 if preset == "tiny" else BEFORE_ISSUE_21
    assert config_hash(resolve_config(preset=preset, overrides={**old, **overrides})) == expected
