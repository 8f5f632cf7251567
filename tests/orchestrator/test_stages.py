"""The staged recipes of the KITTI baselines (orchestrator/train/stages.py): epochs, rates, freezing,
each stage's loss falling in a tiny run, and a run resumed inside a stage continuing exactly."""

from __future__ import annotations

import copy

import pytest
import torch

from models.config import preset_model
from models.i2ploc import build_model
from orchestrator.train.stages import STAGED_RECIPES, StagePlan, check_resumed, split_epochs


def test_split_epochs_keeps_the_published_proportions() -> None:
    assert split_epochs([100, 50], 150) == [100, 50]
    assert split_epochs([100, 50], 3) == [2, 1]
    assert split_epochs([100, 30, 50], 180) == [100, 30, 50]
    assert split_epochs([100, 30, 50], 6) == [3, 1, 2]  # one each, then 3 by largest remainder
    with pytest.raises(ValueError, match="need train.epochs >= 3"):
        split_epochs([100, 30, 50], 2)


def test_stage_of_each_epoch_and_its_rate() -> None:
    plan = StagePlan(recipe="cattaneo", epochs=150)
    assert [plan.index_at(e) for e in (1, 100, 101, 150, 151)] == [0, 0, 1, 1, 1]
    assert plan.lr(1) == pytest.approx(1e-5) and plan.lr(2) == pytest.approx(1e-5)
    assert plan.lr(3) == pytest.approx(0.95e-5)  # every 2 epochs in the teacher stage
    assert plan.lr(101) == pytest.approx(1e-5) and plan.lr(102) == pytest.approx(0.95e-5)  # restarts, per epoch
    assert plan.lr(100) == pytest.approx(max(1e-5 * 0.95 ** 49, 1e-6))
    vxp = StagePlan(recipe="vxp", epochs=180)
    assert [vxp.stage_at(e).name for e in (100, 101, 130, 131)] == ["teacher", "local", "local", "global"]
    assert vxp.lr(180) == pytest.approx(max(1e-4 * 0.95 ** 49, 5e-6))
    assert vxp.state(131) == {"stage": 2, "stage_name": "global", "stage_epochs": [100, 30, 50]}
    with pytest.raises(ValueError, match="no staged recipe"):
        StagePlan(recipe="ae_spherical", epochs=3)


def test_enter_freezes_the_tower_the_stage_does_not_train() -> None:
    model = build_model(preset_model("tiny", "cattaneo", group_size=1)).train()
    plan = StagePlan(recipe="cattaneo", epochs=3)
    assert plan.enter(model, 1).trains == "image"
    assert all(p.requires_grad for p in model.image_tower.parameters())
    assert not any(p.requires_grad for p in model.point_tower.parameters()) and not model.point_tower.training
    model.train()
    assert plan.enter(model, 3).name == "student"
    assert not any(p.requires_grad for p in model.image_tower.parameters()) and not model.image_tower.training
    assert all(p.requires_grad for p in model.point_tower.parameters()) and model.point_tower.training


def test_a_checkpoint_from_another_split_is_refused() -> None:
    plan = StagePlan(recipe="vxp", epochs=6)
    check_resumed(plan, plan.state(4), epoch=4)  # the same config: fine
    with pytest.raises(ValueError, match="in stage 'local' of epochs \\[3, 1, 2\\]"):
        check_resumed(StagePlan(recipe="vxp", epochs=9), plan.state(4), epoch=4)


def _batch(cfg, *, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    image = torch.randn(4, 3, *cfg.image_size, generator=g)
    pts = torch.rand(4, cfg.point_tokens, 3, generator=g) * torch.tensor([30.0, 30.0, 6.0]) - torch.tensor(
        [0.0, 15.0, 1.0])
    positions = torch.tensor([[0.0, 0.0], [5.0, 0.0], [100.0, 0.0], [105.0, 0.0]])  # two pairs, far apart
    return image, pts.unsqueeze(2), pts, positions


def _train_stage(model, plan, epoch, batch, *, steps: int, lr: float = 3e-3, opt=None):
    image, neigh, centers, positions = batch
    model.train()
    plan.enter(model, epoch)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = opt or torch.optim.Adam(params, lr=lr)
    losses = []
    for _ in range(steps):
        img, pc = model(image, neigh, centers)
        total = plan.loss(img=img, pc=pc, positions=positions, epoch=epoch)["total"]
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        losses.append(float(total.detach()))
    return losses, opt


@pytest.mark.slow
@pytest.mark.parametrize("recipe", list(STAGED_RECIPES))
def test_every_stage_loss_falls_in_a_tiny_run(recipe: str) -> None:
    # the rates are the test's (8 steps at the published 1e-5 / 1e-4 barely move); the losses are the
    # stages'. A student's regression target is the trained teacher's unnormalised descriptor: its BN
    # output has to grow towards it, so the students learn at a higher rate than the teachers.
    cfg = preset_model("tiny", recipe, group_size=1)
    torch.manual_seed(0)
    model = build_model(cfg)
    plan = StagePlan(recipe=recipe, epochs=len(STAGED_RECIPES[recipe]))
    batch = _batch(cfg)
    for epoch, stage in enumerate(plan.stages, start=1):
        losses, _ = _train_stage(model, plan, epoch, batch, steps=8, lr=1e-3 if stage.trains == "image" else 3e-2)
        assert losses[0] > 0, stage.name
        assert min(losses[-3:]) < 0.95 * losses[0], (stage.name, losses)


@pytest.mark.slow
def test_a_run_resumed_inside_a_stage_continues_exactly() -> None:
    cfg = preset_model("tiny", "vxp", group_size=1)
    plan = StagePlan(recipe="vxp", epochs=3)
    batch = _batch(cfg, seed=1)
    torch.manual_seed(0)
    model = build_model(cfg)
    _train_stage(model, plan, 1, batch, steps=2)  # the teacher stage, then into the local stage
    _, opt = _train_stage(model, plan, 2, batch, steps=2)
    saved = {"model": copy.deepcopy(model.state_dict()), "optimizer": copy.deepcopy(opt.state_dict()),
             "stages": plan.state(2)}
    straight, _ = _train_stage(model, plan, 2, batch, steps=2, opt=opt)

    torch.manual_seed(123)  # a fresh process: other initial weights, overwritten by the checkpoint
    resumed = build_model(cfg)
    resumed.load_state_dict(saved["model"])
    plan2 = StagePlan(recipe="vxp", epochs=3)
    check_resumed(plan2, saved["stages"], epoch=2)
    plan2.enter(resumed, 2)
    opt2 = torch.optim.Adam([p for p in resumed.parameters() if p.requires_grad], lr=3e-3)
    opt2.load_state_dict(saved["optimizer"])
    again, _ = _train_stage(resumed, plan2, 2, batch, steps=2, opt=opt2)
    assert again == straight
