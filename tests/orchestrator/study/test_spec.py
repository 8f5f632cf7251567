"""orchestrator.study.spec: schema errors, reading the file, the shipped studies, the comment-keeping edit."""

from __future__ import annotations

from pathlib import Path

import pytest
from study_cases import error, parse

from orchestrator.errors import ConfigError
from orchestrator.study import PACKAGE_STUDIES, add_row, load_study


# ----------------------------------------------------------------------------- schema errors
def test_top_level_typo_suggests_the_key() -> None:
    msg = error(seed=[0])
    assert "unknown key 'seed'" in msg and "did you mean 'seeds'" in msg


def test_row_override_typo_names_the_row_and_suggests() -> None:
    msg = error(rows={"a": {"model.salency": True}})
    assert "rows.a" in msg and "model.salency" in msg and "did you mean 'saliency'" in msg


def test_wrong_type_names_the_key_path() -> None:
    msg = error(seeds="zero")
    assert "seeds" in msg and "'zero'" in msg


def test_wrong_value_type_in_a_row_names_row_and_key() -> None:
    msg = error(rows={"a": {"train.epochs": "many"}})
    assert "rows.a" in msg and "train.epochs" in msg and "'many'" in msg


def test_baseline_must_name_a_row() -> None:
    msg = error(baseline="A")
    assert "baseline" in msg and "no row named 'A'" in msg and "did you mean 'a'" in msg


def test_reference_rows_must_exist() -> None:
    msg = error(reference={"source": "paper", "values": {"c": {"recall@1": 1.0}}})
    assert "reference.values.c" in msg


def test_rows_may_not_set_the_seed() -> None:
    assert "seeds" in error(rows={"a": {"train.seed": 3}})


def test_a_row_may_not_set_a_grid_axis() -> None:
    assert "grid axis" in error(grid={"loss.euc_weight": [0, 1]})


def test_tune_block_typo_in_nested_model_suggests() -> None:
    msg = error(tune={"objective": "val/recall@1", "n_trials": 3, "space": {"loss.hyp_weight": {"lo": 0.1}}})
    assert "tune.space.loss.hyp_weight" in msg and "did you mean 'low'" in msg


@pytest.mark.parametrize("param, expected", [
    ({"low": 1, "high": 0.5}, "'low' must be below 'high'"),
    ({"low": 0, "high": 1, "log": True}, "log-scale range needs low > 0"),
    ({"choices": []}, "categorical parameter needs a non-empty 'choices'"),
    ({"type": "int", "low": 0.5, "high": 3}, "int parameter needs integer"),
])
def test_tune_space_ranges_are_checked(param: dict, expected: str) -> None:
    assert expected in error(tune={"n_trials": 3, "space": {"loss.hyp_weight": param}})


def test_tune_space_keys_must_be_config_keys() -> None:
    msg = error(tune={"n_trials": 3, "space": {"loss.hyp_wieght": {"low": 0.1, "high": 1}}})
    assert "tune.space" in msg and "did you mean 'loss.hyp_weight'" in msg


def test_tune_needs_a_budget() -> None:
    assert "n_trials" in error(tune={"space": {"loss.hyp_weight": {"low": 0.1, "high": 1}}})


def test_tune_block_parses_with_defaults() -> None:
    s = parse(tune={"n_trials": 5, "space": {"loss.temperature": {"low": 0.01, "high": 0.5, "log": True},
                                             "loss.infonce": {"choices": ["one_way", "joint"]}}})
    t = s.spec.tune
    assert t.sampler == "tpe" and t.pruner == "median" and t.direction == "maximize"
    assert t.space["loss.infonce"].kind == "categorical" and t.space["loss.temperature"].kind == "float"


def test_yaml_syntax_error_names_file_and_line(tmp_path: Path) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text("name: bad\nrows: {a: [\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: line \d+ not valid YAML"):
        load_study(p)


def test_unknown_study_name_suggests(tmp_path: Path) -> None:
    (tmp_path / "demo.yaml").write_text("name: demo\n")
    with pytest.raises(ConfigError, match="did you mean 'demo'"):
        load_study("dmeo", search=[tmp_path])


# ----------------------------------------------------------------------------- shipped studies
PAPER_TAB4 = {  # METHOD.md section 4
    "none": (64.16, 76.51, 92.47, 0.78), "SphereCNN": (60.84, 78.31, 92.77, 0.75),
    "Attn": (66.27, 78.92, 93.07, 0.80), "Euc": (65.96, 80.42, 96.08, 0.79), "Hyp": (64.16, 77.71, 92.17, 0.79),
    "Attn+Euc": (68.98, 81.02, 93.67, 0.81), "Attn+Hyp": (68.07, 79.52, 94.58, 0.81),
    "Attn+Euc+Hyp": (69.28, 81.63, 93.98, 0.82),
}


@pytest.mark.parametrize("name", ["paper-modules", "paper-tokens", "paper-vs-code", "demo"])
def test_shipped_studies_validate(name: str) -> None:
    s = load_study(PACKAGE_STUDIES / f"{name}.yaml")
    assert s.name == name and s.baseline in s.rows
    assert len(s.unique_runs()) == len(s.runs)  # no two rows of a shipped study are the same run


def test_paper_modules_rows_and_reference_values() -> None:
    s = load_study(PACKAGE_STUDIES / "paper-modules.yaml")
    assert list(s.rows) == list(PAPER_TAB4)
    for row, (r1, r5, r20, f1) in PAPER_TAB4.items():
        assert s.spec.reference.values[row] == {"recall@1": r1, "recall@5": r5, "recall@20": r20, "max_f1": f1}
    sw = s.switch_values()
    assert sw["Attn+Euc+Hyp"] == {"SphereCNN": False, "Attn": True, "Euc": True, "Hyp": True}
    assert sw["SphereCNN"] == {"SphereCNN": True, "Attn": False, "Euc": False, "Hyp": False}


def test_paper_tokens_is_five_token_counts_by_attn() -> None:
    s = load_study(PACKAGE_STUDIES / "paper-tokens.yaml")
    cells = {(r.config.model.point_tokens, r.config.model.saliency) for r in s.runs}
    assert cells == {(n, a) for n in (512, 1024, 2048, 3072, 4096) for a in (False, True)}


def test_paper_vs_code_code_row_switches_every_code_variant() -> None:
    s = load_study(PACKAGE_STUDIES / "paper-vs-code.yaml")
    paper, code = s.runs_of("paper")[0].config, s.runs_of("code")[0].config
    assert (paper.loss.infonce, code.loss.infonce) == ("one_way", "joint")
    assert (paper.model.saliency_weighting, code.model.saliency_weighting) == ("normalized", "sigmoid")
    assert (paper.model.point_cls_token, code.model.point_cls_token) == (False, True)
    assert (paper.loss.relation_loss, code.loss.relation_loss) == ("mse", "smooth_l1")
    assert code.loss.angle_weight == 2 and code.loss.euc_weight == 0 and code.loss.hyp_weight == 0


def test_demo_is_small() -> None:
    s = load_study(PACKAGE_STUDIES / "demo.yaml")
    assert s.runs[0].config.preset == "tiny" and len(s.unique_runs()) <= 8 and len(s.rows) >= 3


# ----------------------------------------------------------------------------- editing
COMMENTED = """\
# head comment
name: t
base: {preset: tiny}   # the base
seeds: [0, 1]
rows:
  a: {loss.euc_weight: 0}   # the baseline
  b: {loss.euc_weight: 1}
# tail comment
baseline: a
"""


def test_add_row_keeps_every_line_and_comment(tmp_path: Path) -> None:
    path = tmp_path / "t.yaml"
    path.write_text(COMMENTED)
    add_row(path, row="c", overrides={"loss.euc_weight": 2.5, "model.saliency": True}, comment="tuned: trial 3")
    after = path.read_text()
    before_lines = COMMENTED.splitlines()
    assert after.splitlines()[:7] == before_lines[:7]  # everything up to the last row, to the letter
    assert after.splitlines()[-2:] == before_lines[-2:]  # and everything after the rows
    assert "  # tuned: trial 3\n  c: {loss.euc_weight: 2.5, model.saliency: true}\n" in after
    s = load_study(path)
    assert list(s.rows) == ["a", "b", "c"] and s.runs_of("c")[0].config.loss.euc_weight == 2.5


def test_add_row_refuses_and_writes_nothing(tmp_path: Path) -> None:
    path = tmp_path / "t.yaml"
    path.write_text(COMMENTED)
    with pytest.raises(ConfigError, match="exists already"):
        add_row(path, row="a", overrides={"loss.euc_weight": 3})

    def refuse(text: str) -> None:
        raise ConfigError("no")

    with pytest.raises(ConfigError, match="no"):
        add_row(path, row="c", overrides={"loss.euc_weight": 3}, check=refuse)
    assert path.read_text() == COMMENTED and [p.name for p in tmp_path.iterdir()] == ["t.yaml"]  # no temp file left


def test_add_row_keeps_hand_aligned_rows_byte_for_byte(tmp_path: Path) -> None:
    """`tune best --write-row` adds one line; the user's alignment, comments and the sections after
    `rows` stay exactly as written (a ruamel dump re-spaced the flow mappings)."""
    from orchestrator.study.spec import add_row

    text = (
        "name: aligned\n"
        "base: {preset: tiny}\n"
        "seeds: [0, 1]\n"
        "baseline: none\n"
        "rows:\n"
        "  none:         {model.saliency: false, loss.euc_weight: 0,   loss.hyp_weight: 0}   # baseline\n"
        "  Attn+Euc+Hyp: {model.saliency: true,  loss.euc_weight: 1,   loss.hyp_weight: 2}\n"
        "\n"
        "# the search\n"
        "tune: {space: {loss.euc_weight: {low: 0.1, high: 10, log: true}}, n_trials: 4}\n"
    )
    path = tmp_path / "aligned.yaml"
    path.write_text(text)
    out = add_row(path, row="tuned", overrides={"loss.euc_weight": 2.5}, comment="tuned by tune best")
    lines = out.splitlines()
    assert [ln for ln in lines if "tuned" not in ln] == text.splitlines()  # every old line, unchanged, in order
    i = lines.index("  Attn+Euc+Hyp: {model.saliency: true,  loss.euc_weight: 1,   loss.hyp_weight: 2}")
    assert lines[i + 1:i + 3] == ["  # tuned by tune best", "  tuned: {loss.euc_weight: 2.5}"]
    assert path.read_text() == out
