"""orchestrator.tune.space: the tune block as Optuna distributions, trial configs, targets checked up front."""

from __future__ import annotations

from pathlib import Path

import optuna
import pytest
import yaml
from tune_cases import STUDY

from orchestrator import tune as tn
from orchestrator.errors import ConfigError
from orchestrator.study import parse_study


# --------------------------------------------------------------------------- pure parts
def test_distributions_cover_every_kind(tmp_path: Path) -> None:
    spec = yaml.safe_load(STUDY.format(name="d", epochs=2, n_trials=3, pruner="none"))
    spec["tune"]["space"] = {
        "loss.temperature": {"low": 0.01, "high": 0.5, "log": True},
        "loss.hyp_curvature": {"low": 0.05, "high": 0.5, "step": 0.05},
        "model.clusters": {"type": "int", "low": 12, "high": 24, "step": 4},
        "loss.infonce": {"choices": ["one_way", "symmetric"]},
    }
    study = parse_study(spec, path=tmp_path / "d.yaml")
    d = tn.distributions(study.spec.tune.space)
    assert isinstance(d["loss.temperature"], optuna.distributions.FloatDistribution) and d["loss.temperature"].log
    assert d["loss.hyp_curvature"].step == 0.05
    assert isinstance(d["model.clusters"], optuna.distributions.IntDistribution) and d["model.clusters"].step == 4
    assert d["loss.infonce"].choices == ("one_way", "symmetric")
    target = tn.targets(study)[0]
    cfg = tn.trial_config(target.base, params={"loss.temperature": 0.2, "model.clusters": 12}, seed=1000)
    assert (cfg.loss.temperature, cfg.model.clusters, cfg.train.seed) == (0.2, 12, 1000)
    assert cfg.loss.euc_weight == 1  # the row's own values stay
    # the row's values inside the space are enqueued as the default trial; outside: no default
    assert target.base.model.clusters not in range(12, 25)
    assert tn.default_params(target.base, space=d) is None
    inside = {k: v for k, v in d.items() if k != "model.clusters"}
    assert tn.default_params(target.base, space=inside) == {
        "loss.temperature": target.base.loss.temperature, "loss.hyp_curvature": target.base.loss.hyp_curvature,
        "loss.infonce": target.base.loss.infonce}


def test_tuning_seeds_must_differ_and_objective_is_val(tmp_path: Path) -> None:
    spec = yaml.safe_load(STUDY.format(name="s", epochs=2, n_trials=3, pruner="none"))
    spec["tune"]["seeds"] = [1]
    with pytest.raises(ConfigError, match="tune.seeds"):
        tn.targets(parse_study(spec, path=tmp_path / "s.yaml"))
    spec["tune"]["seeds"] = [1000]
    spec["tune"]["objective"] = "test/recall@1"
    with pytest.raises(ConfigError, match="validation metric"):
        tn.targets(parse_study(spec, path=tmp_path / "s.yaml"))


def test_a_tuned_row_must_train_an_epoch(tmp_path: Path) -> None:
    # a trial scores its best trained epoch (orchestrator.tune.objective): 0 epochs score nothing
    spec = yaml.safe_load(STUDY.format(name="z", epochs=0, n_trials=3, pruner="none"))
    with pytest.raises(ConfigError, match=r"row 'full': tuning needs train.epochs >= 1, got 0"):
        tn.targets(parse_study(spec, path=tmp_path / "z.yaml"))




@pytest.mark.parametrize("text, expected", [("Attn+Euc", "Attn_Euc"), ("..", "row"), (".", "row"), ("", "row"),
                                            ("../x", ".._x"), ("a/b", "a_b")])
def test_slug_is_one_safe_path_component(text: str, expected: str) -> None:
    out = tn.slug(text)
    assert out == expected and "/" not in out and out not in (".", "..")
