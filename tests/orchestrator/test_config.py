"""RunConfig resolution: presets, dotted overrides, errors with key paths, stable hashes."""

from __future__ import annotations

import pytest

from orchestrator.config import (
    PRESETS,
    config_hash,
    flatten_config,
    parse_set_options,
    resolve_config,
)
from orchestrator.errors import ConfigError


@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_resolves(preset: str) -> None:
    cfg = resolve_config(preset=preset)
    assert cfg.preset == preset
    h, w = cfg.model.image_size
    assert h % cfg.model.patch_size == 0 and w % cfg.model.patch_size == 0


def test_paper_preset_has_the_papers_sizes() -> None:
    m = resolve_config(preset="paper").model
    assert (m.image_size, m.image_dim, m.image_depth, m.image_trainable_blocks) == ((512, 1024), 384, 12, 4)
    assert (m.point_tokens, m.group_size, m.point_depth, m.point_dim, m.clusters, m.descriptor_dim) == (
        3072, 32, 12, 384, 64, 256)


def test_override_applies_and_changes_hash() -> None:
    base = resolve_config(preset="tiny")
    changed = resolve_config(preset="tiny", overrides={"loss.euc_weight": 0.5, "model.saliency": False})
    assert changed.loss.euc_weight == 0.5 and changed.model.saliency is False
    assert config_hash(base) != config_hash(changed)
    assert config_hash(base) == config_hash(resolve_config(preset="tiny"))


def test_override_equal_to_default_keeps_hash() -> None:
    base = resolve_config(preset="tiny")
    same = resolve_config(preset="tiny", overrides={"loss.euc_weight": base.loss.euc_weight})
    assert config_hash(base) == config_hash(same)


def test_unknown_key_suggests_close_match() -> None:
    with pytest.raises(ConfigError, match=r"loss\.euc_wieght.*did you mean 'euc_weight'"):
        resolve_config(preset="tiny", overrides={"loss.euc_wieght": 1})


def test_unknown_section_is_named() -> None:
    with pytest.raises(ConfigError, match=r"'modle' is not a field of the config; did you mean 'model'"):
        resolve_config(preset="tiny", overrides={"modle.saliency": False})


def test_bad_value_names_key_and_value() -> None:
    with pytest.raises(ConfigError, match=r"model\.saliency_heads: .*'max'"):
        resolve_config(preset="tiny", overrides={"model.saliency_heads": "max"})


def test_value_is_not_a_section() -> None:
    with pytest.raises(ConfigError, match="is a value, not a section"):
        resolve_config(preset="tiny", overrides={"loss.temperature.x": 1})


def test_unknown_preset() -> None:
    with pytest.raises(ConfigError, match="unknown preset 'tinyy'; did you mean 'tiny'"):
        resolve_config(preset="tinyy")


def test_cross_field_check_reports_message() -> None:
    with pytest.raises(ConfigError, match="multiple of patch_size"):
        resolve_config(preset="tiny", overrides={"model.image_size": [60, 128]})


def test_parse_set_options_yaml_values() -> None:
    parsed = parse_set_options(["loss.temperature=0.05", "model.saliency=off", "model.image_size=[32, 64]",
                                "model.pretrained=weights/vit.pth"])
    assert parsed == {"loss.temperature": 0.05, "model.saliency": False, "model.image_size": [32, 64],
                      "model.pretrained": "weights/vit.pth"}


@pytest.mark.parametrize("bad", ["novalue", "=3", "a.b=[1, 2"])
def test_parse_set_options_rejects(bad: str) -> None:
    with pytest.raises(ConfigError, match="--set"):
        parse_set_options([bad])


def test_flatten_config_keys_are_dotted() -> None:
    flat = flatten_config(resolve_config(preset="tiny"))
    assert flat["loss.euc_weight"] == "1.0"
    assert flat["model.image_size"] == "[64, 128]"
    assert all(isinstance(v, str) for v in flat.values())


def test_speed_switches_enter_the_hash_only_when_set(monkeypatch: pytest.MonkeyPatch) -> None:
    # A key that is absent from the hashed JSON at its default keeps the hashes of configs from
    # before the key; a spy on json.dumps sees exactly what config_hash hashes.
    import orchestrator.config as config_module

    seen: list[dict] = []
    real_dumps = config_module.json.dumps

    def spy(obj, **kw):
        seen.append(obj)
        return real_dumps(obj, **kw)

    monkeypatch.setattr(config_module.json, "dumps", spy)
    base = resolve_config(preset="tiny")
    assert base.train.compile is False and base.model.attention == "auto"
    h = config_hash(base)
    assert "compile" not in seen[-1]["train"] and "attention" not in seen[-1]["model"]
    for key, value in (("train.compile", True), ("model.attention", "math"), ("model.attention", "sdpa")):
        assert config_hash(resolve_config(preset="tiny", overrides={key: value})) != h, key
        section, name = key.split(".")
        assert seen[-1][section][name] == value


@pytest.mark.parametrize(("key", "value", "needle"), [
    ("train.lr_image", float("inf"), "train.lr_image: Input should be a finite number"),
    ("train.weight_decay", float("nan"), "train.weight_decay: Input should be a finite number"),
    ("train.lr_point", 0, "train.lr_point: Input should be greater than 0"),
    ("train.epochs", True, "train.epochs: expected a number, not true/false"),
    ("train.seed", False, "train.seed: expected a number, not true/false"),
    ("data.num_points", True, "data.num_points: expected a number, not true/false"),
    ("eval.recall_at", [1, True], "eval.recall_at: expected a number, not true/false"),
    ("eval.recall_at", [0], "eval.recall_at.0: Input should be greater than or equal to 1"),
    ("eval.recall_at", [], "eval.recall_at: needs at least one N"),
    ("eval.positive_radius", float("-inf"), "eval.positive_radius: Input should be a finite number"),
    ("train.max_minutes", float("inf"), "train.max_minutes: Input should be a finite number"),
])
def test_numbers_are_finite_in_range_and_never_booleans(key: str, value: object, needle: str) -> None:
    with pytest.raises(ConfigError) as err:
        resolve_config(preset="tiny", overrides={key: value})
    assert needle in str(err.value)


def test_switches_still_take_booleans_and_numbers_keep_their_hash() -> None:
    cfg = resolve_config(preset="tiny", overrides={"data.augment_yaw": True, "eval.diagnostics": False,
                                                   "train.compile": True, "train.lr_image": 1})
    assert cfg.data.augment_yaw is True and cfg.train.lr_image == 1.0
    same = resolve_config(preset="tiny", overrides={"train.lr_image": 1.0, "data.augment_yaw": True,
                                                    "eval.diagnostics": False, "train.compile": True})
    assert config_hash(cfg) == config_hash(same)


# Issue 21 moved two defaults: eval.no_positive exclude -> fail (the paper's denominator), every preset;
# the tiny preset's train.precision auto -> fp32 (the same table on every CPU). The defaults' hashes
# moved (pinned here, computed at the change); a config that names the old values keeps its old hash.
NEW_DEFAULT_HASHES = {"tiny": "a304a7947bca", "small": "21bdd4953057", "paper": "e28ac9110012"}
OLD_HASHES = {"tiny": ("f618dd54b682", {"eval.no_positive": "exclude", "train.precision": "auto"}),
              "small": ("44e0066700da", {"eval.no_positive": "exclude"}),
              "paper": ("f463c84fbc23", {"eval.no_positive": "exclude"})}


@pytest.mark.parametrize("preset", PRESETS)
def test_protocol_defaults_and_their_hashes(preset: str) -> None:
    cfg = resolve_config(preset=preset)
    assert cfg.eval.no_positive == "fail"
    assert cfg.train.precision == ("fp32" if preset == "tiny" else "auto")
    assert config_hash(cfg) == NEW_DEFAULT_HASHES[preset]
    old_hash, old_values = OLD_HASHES[preset]
    assert config_hash(resolve_config(preset=preset, overrides=old_values)) == old_hash


def test_select_metric_must_be_a_validation_metric_that_picks_a_checkpoint() -> None:
    # caught at validation, not at the first validation of a run that already has an MLflow record
    with pytest.raises(ConfigError, match=r"eval: select_metric 'recall@3' is not a validation metric"):
        resolve_config(preset="tiny", overrides={"eval.select_metric": "recall@3"})
    with pytest.raises(ConfigError, match=r"select_metric 'queries'"):
        resolve_config(preset="tiny", overrides={"eval.select_metric": "queries"})
    for ok in ("max_f1", "ap", "3d2d/recall@5", "s_val/recall@1"):
        assert resolve_config(preset="tiny", overrides={"eval.select_metric": ok}).eval.select_metric == ok
    assert resolve_config(preset="tiny", overrides={"eval.select_metric": "recall@3", "eval.recall_at": [1, 3]})
