"""orchestrator.study.expand: rows x grid points x seeds -> runs, hashes, switch columns."""

from __future__ import annotations

from study_cases import SRC, parse

from orchestrator.config import config_hash, resolve_config
from orchestrator.study import parse_study


# ----------------------------------------------------------------------------- expansion
def test_rows_times_seeds_with_seed_in_the_config() -> None:
    s = parse()
    assert [(r.row, r.seed) for r in s.runs] == [("a", 0), ("a", 1), ("b", 0), ("b", 1)]
    assert all(r.config.train.seed == r.seed for r in s.runs)
    assert len({r.config_hash for r in s.runs}) == 4


def test_hash_is_the_resolved_config_hash() -> None:
    run = parse().runs[0]
    assert run.config_hash == config_hash(resolve_config(preset="tiny",
                                                         overrides={"loss.euc_weight": 0, "train.seed": 0}))


def test_nested_and_dotted_overrides_are_the_same_run() -> None:
    dotted = parse(base={"preset": "tiny", "train.epochs": 2})
    nested = parse(base={"preset": "tiny", "train": {"epochs": 2}})
    assert [r.config_hash for r in dotted.runs] == [r.config_hash for r in nested.runs]


def test_rows_resolving_to_the_same_config_share_one_run() -> None:
    # euc_weight 1.0 is the default: row "c" is row "b" spelled differently
    s = parse(rows={"a": {"loss.euc_weight": 0}, "b": {"loss.euc_weight": 1}, "c": {}})
    assert len(s.runs) == 6 and len(s.unique_runs()) == 4
    assert [r.config_hash for r in s.runs_of("b")] == [r.config_hash for r in s.runs_of("c")]


def test_grid_expands_the_cross_product_with_labels() -> None:
    raw = {"name": "g", "base": {"preset": "tiny"}, "seeds": [0],
           "grid": {"model.point_tokens": [16, 32], "model.saliency": [False, True]}}
    s = parse_study(raw, path=SRC)
    assert list(s.rows) == ["point_tokens=16,saliency=off", "point_tokens=16,saliency=on",
                            "point_tokens=32,saliency=off", "point_tokens=32,saliency=on"]
    assert s.runs_of("point_tokens=32,saliency=on")[0].config.model.point_tokens == 32


def test_switch_columns_check_truthy_or_equal_values() -> None:
    s = parse(switches={"Euc": "loss.euc_weight", "Patch": "model.image_tokenizer=patch"})
    assert s.switch_values() == {"a": {"Euc": False, "Patch": True}, "b": {"Euc": True, "Patch": True}}


def test_without_switches_differing_keys_become_columns() -> None:
    assert parse().switch_values() == {"a": {"euc_weight": "0"}, "b": {"euc_weight": "1"}}


