"""The model facts a run records at training time (orchestrator/model_record.py), read back by the report."""

from __future__ import annotations

from orchestrator import tags
from orchestrator.config import resolve_config
from orchestrator.model_record import model_tags


def test_counts_match_a_real_model_and_the_shape_digest_tells_architectures_apart() -> None:
    from models.i2ploc import build_model

    cfg = resolve_config(preset="tiny", overrides={"model.saliency": True})
    got = model_tags(cfg)
    model = build_model(cfg.model)
    assert int(got[tags.PARAMS_TRAINABLE]) == sum(p.numel() for p in model.parameters() if p.requires_grad)
    assert int(got[tags.PARAMS_TOTAL]) == sum(p.numel() for p in model.parameters())
    same = model_tags(resolve_config(preset="tiny", overrides={"model.saliency": True, "train.seed": 7}))
    assert same[tags.PARAM_SHAPES] == got[tags.PARAM_SHAPES]  # the seed does not change shapes
    wider = model_tags(resolve_config(preset="tiny", overrides={"model.saliency": True, "model.image_trainable_blocks": 0}))
    assert wider[tags.PARAM_SHAPES] != got[tags.PARAM_SHAPES]
