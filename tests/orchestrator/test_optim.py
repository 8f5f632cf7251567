"""Optimisers and schedules: the published recipes (train.recipe), per-side optimisers, StepLR, exact resume."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml
from train_world import tiny_world

from models.i2ploc import build_model
from models.losses import build_loss
from orchestrator.config import TRAIN_RECIPES, config_hash, resolve_config
from orchestrator.data.datasets import build_datasets
from orchestrator.errors import ConfigError
from orchestrator.study.expand import parse_study
from orchestrator.train.loop import train
from orchestrator.train.optim import Optimizers, build_optimizer, scheduled_lr, step_lr_at

AE = {"model.family": "ae_spherical", "model.group_size": 1, "model.point_tokens": 64}


def _built(overrides: dict, preset: str = "tiny"):
    cfg = resolve_config(preset=preset, overrides=overrides)
    model, loss = build_model(cfg.model), build_loss(cfg.loss)
    opt, specs = build_optimizer(model=model, loss=loss, train=cfg.train)
    return cfg, model, opt, specs


def _ids(params) -> set[int]:
    return {id(p) for p in params}


def test_ae_recipe_is_sgd_with_dampening_for_the_image_side_and_its_own_adam_for_the_point_side() -> None:
    cfg, model, opt, specs = _built({**AE, "train.recipe": "ae_spherical"})
    assert list(opt.parts) == ["main", "point"]
    sgd, adam = opt.parts["main"], opt.parts["point"]
    assert type(sgd) is torch.optim.SGD and type(adam) is torch.optim.Adam
    assert [g["name"] for g in sgd.param_groups] == ["image", "aggregator"]
    for g in sgd.param_groups:
        assert (g["lr"], g["momentum"], g["dampening"], g["weight_decay"]) == (0.005, 0.999, 0.8, 1e-3)
    [point] = adam.param_groups
    assert (point["name"], point["lr"], point["weight_decay"]) == ("point", 1e-4, 0.0)
    # the image side is the image tower with its NetVLAD, the point side the point tower with its Loupe
    image_side = _ids(p for g in sgd.param_groups for p in g["params"])
    assert image_side == _ids(p for p in model.image_tower.parameters() if p.requires_grad)
    assert _ids(point["params"]) == _ids(p for p in model.point_tower.parameters() if p.requires_grad)
    assert [g["name"] for g in opt.param_groups] == [s.name for s in specs] == ["image", "aggregator", "point"]
    assert cfg.train.warmup_epochs == 0 and cfg.train.schedule == "step"


def test_step_schedule_after_n_epochs_matches_hand_computed_rates_and_torch_steplr() -> None:
    cfg, _, _, specs = _built({**AE, "train.recipe": "ae_spherical"})
    image, point = specs[0], specs[-1]
    spe = 3  # optimiser steps per epoch

    def lr(spec, epoch: int, within: int = 0) -> float:
        return scheduled_lr(spec, train=cfg.train, step=epoch * spe + within, steps_per_epoch=spe, warmup_steps=0,
                            total_steps=100 * spe)

    # image: StepLR 5 / 0.5 from 0.005; point: StepLR 2 / 0.8 from 1e-4 (by hand)
    assert [lr(image, e) for e in (0, 4, 5, 9, 10, 14, 15)] == pytest.approx(
        [0.005, 0.005, 0.0025, 0.0025, 0.00125, 0.00125, 0.000625])
    assert [lr(point, e, within=2) for e in (0, 1, 2, 3, 4, 6)] == pytest.approx(
        [1e-4, 1e-4, 8e-5, 8e-5, 6.4e-5, 5.12e-5])
    # the same as PyTorch's StepLR stepped once per epoch
    for spec in (image, point):
        dummy = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=spec.lr)
        sched = torch.optim.lr_scheduler.StepLR(dummy, step_size=spec.step_size, gamma=spec.gamma)
        for epoch in range(12):
            assert lr(spec, epoch, within=1) == pytest.approx(dummy.param_groups[0]["lr"]), (spec.name, epoch)
            dummy.step()
            sched.step()
    # a warm-up, when set, ramps first
    assert step_lr_at(step=1, base_lr=1.0, steps_per_epoch=2, step_size=1, gamma=0.5, warmup_steps=4,
                      warmup_start_lr=0.0) == pytest.approx(0.25)


def test_default_configs_keep_one_optimiser_and_their_hashes() -> None:
    _, _, opt, specs = _built({})
    assert list(opt.parts) == ["main"] and type(opt.parts["main"]) is torch.optim.AdamW  # tiny preset
    assert [s.name for s in specs] == ["image", "point", "aggregator"]
    _, _, opt, _ = _built({}, preset="paper")
    sgd = opt.parts["main"]
    assert type(sgd) is torch.optim.SGD and sgd.defaults["dampening"] == 0.0 and sgd.defaults["momentum"] == 0.9
    # The hashes of the configs written before the per-side / StepLR / recipe keys (computed by the code
    # at a884f6c, before they existed): finished runs keep their identity. Those configs say the
    # defaults that issue 21 changed since (eval.no_positive, the tiny preset's train.precision).
    old = {"eval.no_positive": "exclude", "train.precision": "auto"}
    assert config_hash(resolve_config(preset="tiny", overrides=old)) == "f618dd54b682"
    assert config_hash(resolve_config(preset="paper", overrides={"eval.no_positive": "exclude"})) == "f463c84fbc23"
    assert config_hash(resolve_config(preset="tiny", overrides={**old, "train.optimizer": "adamw", "train.seed": 3})) \
        == "f7823db9426c"
    # a new key set to its default leaves the hash; set otherwise (or a recipe) it changes it
    same = resolve_config(preset="tiny", overrides={**old, "train.schedule": "cosine", "train.point_optimizer": "shared"})
    assert config_hash(same) == "f618dd54b682"
    assert config_hash(resolve_config(preset="tiny", overrides={**old, "train.dampening": 0.5})) != "f618dd54b682"


def test_recipe_sits_between_the_preset_and_explicit_keys() -> None:
    cfg = resolve_config(preset="tiny", overrides={"train.recipe": "ae_spherical", "train.lr_point": 3e-4,
                                                   "train.batch_size": 4})
    assert cfg.train.lr_point == 3e-4  # the row's own value wins
    assert cfg.train.lr_image == 0.005 and cfg.train.point_optimizer == "adam"  # the recipe's over the preset's
    assert cfg.train.batch_size == 4 and cfg.train.epochs == 10  # scale: the row's and the preset's
    # the same from a study row (a section) over a base
    study = parse_study({"name": "r", "base": {"preset": "tiny", "train": {"epochs": 10}}, "rows": {
        "as-published": {"train": {"recipe": "ae_spherical", "lr_point": 3e-4, "batch_size": 4}}}},
        path=Path("r.yaml"))
    assert study.runs[0].config_hash == config_hash(cfg)
    # every key of every recipe exists (validated) and the paper recipe restores the paper preset's optimisation
    paper = resolve_config(preset="paper").train
    tiny_paper = resolve_config(preset="tiny", overrides={"train.recipe": "saliencyi2ploc"}).train
    for dotted in TRAIN_RECIPES["saliencyi2ploc"]:
        key = dotted.split(".", 1)[1]
        assert getattr(tiny_paper, key) == getattr(paper, key), key
    assert tiny_paper.optimizer == "sgd" and tiny_paper.batch_size == 16


@pytest.mark.parametrize(("overrides", "needle"), [
    ({"train.schedule": "step"}, "schedule=step needs step_size"),
    ({"train.recipe": "ae_spherica"}, "train.recipe"),
    ({"train.point_optimizer": "lbfgs"}, "train.point_optimizer"),
    ({"train.dampening": 1.5}, "train.dampening"),
])
def test_bad_optimiser_settings_are_one_line_config_errors(overrides: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as err:
        resolve_config(preset="tiny", overrides=overrides)
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_optimizers_state_round_trip_and_the_one_optimiser_checkpoint_format() -> None:
    w = torch.nn.Parameter(torch.ones(2))
    single = torch.optim.SGD([w], lr=0.1, momentum=0.9)
    w.grad = torch.ones(2)
    single.step()
    opts = Optimizers({"main": torch.optim.SGD([w], lr=0.1, momentum=0.9)})
    opts.load_state_dict(single.state_dict())  # a checkpoint written before there could be two
    assert torch.equal(opts.parts["main"].state_dict()["state"][0]["momentum_buffer"], torch.ones(2))
    two = Optimizers({"main": torch.optim.SGD([w], lr=0.1), "point": torch.optim.Adam([w], lr=0.1)})
    with pytest.raises(ValueError, match="point_optimizer differs"):
        two.load_state_dict(opts.state_dict())


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_world(tmp_path_factory)


def test_resume_restores_both_optimisers_and_schedules_exactly(world: Path, tmp_path: Path) -> None:
    # The AE recipe with StepLR 1 / 0.5 (image) and 1 / 0.8 (point): the rates change at every epoch.
    cfg = resolve_config(preset="tiny", overrides={
        **AE, "data.path": str(world), "data.num_points": 256, "model.image_size": [32, 64],
        "train.recipe": "ae_spherical", "train.step_size": 1, "train.step_size_point": 1, "train.epochs": 2,
        "train.batch_size": 8, "eval.diagnostics": False, "train.lr_image": 0.01})
    datasets = build_datasets(data=cfg.data, model=cfg.model, seed=cfg.train.seed)
    full = train(cfg, datasets=datasets, run_dir=tmp_path / "full")

    def interrupt(epoch, metrics):
        if epoch == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(cfg, datasets=datasets, run_dir=tmp_path / "cut", epoch_callback=interrupt)
    resumed = train(cfg, datasets=datasets, run_dir=tmp_path / "cut")
    assert resumed.history == full.history

    a = torch.load(tmp_path / "full" / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "cut" / "last.pt", weights_only=True)
    assert set(a["optimizer"]) == {"main", "point"}
    for name in ("main", "point"):
        sa, sb = a["optimizer"][name], b["optimizer"][name]
        assert [g["lr"] for g in sa["param_groups"]] == [g["lr"] for g in sb["param_groups"]]
        assert sa["state"].keys() == sb["state"].keys() and sa["state"]
        for k, state in sa["state"].items():
            for field, value in state.items():
                assert torch.equal(torch.as_tensor(value), torch.as_tensor(sb["state"][k][field])), (name, k, field)
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key
    # epoch 2 trained at the rates after one decay: 0.01 * 0.5 (image), 1e-4 * 0.8 (point)
    rates = {g["name"]: g["lr"] for name in ("main", "point") for g in a["optimizer"][name]["param_groups"]}
    assert rates == pytest.approx({"image": 0.005, "aggregator": 0.0025, "point": 8e-5})


def test_paper_baselines_documents_an_as_published_row_that_resolves_and_keeps_its_cpu_rows() -> None:
    path = Path(__file__).resolve().parents[2] / "studies" / "paper-baselines.yaml"
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if "adds one key, e.g." in line) + 1
    snippet = []
    for line in lines[start:]:
        if not line.startswith("#     ") and not line.startswith("#   AE-"):
            break
        snippet.append(line[4:])
    row = yaml.safe_load("\n".join(snippet))  # the row the comment shows, as a user would paste it
    raw = yaml.safe_load(text)
    raw["rows"].update(row)
    study = parse_study(raw, path=path)
    published = study.runs_of("AE-Spherical-published")[0].config
    assert published.train.recipe == "ae_spherical" and published.train.point_optimizer == "adam"
    # the study's CPU scale: every row's epochs (base), the AE row's tuples per epoch and batch; no wall-clock budget
    assert (published.train.epochs, published.train.batch_size, published.train.max_minutes) == (4, 4, None)
    assert published.loss.triplet_anchors == 384
    # the CPU-scale rows train as before: the tiny preset's AdamW + cosine, one optimiser
    for name in ("AE-Spherical", "SCNN-Contrast", "LIP-Loc", "SaliencyI2PLoc-quarter", "SaliencyI2PLoc"):
        tc = study.runs_of(name)[0].config.train
        assert (tc.optimizer, tc.schedule, tc.point_optimizer, tc.recipe) == ("adamw", "cosine", "shared", None), name
