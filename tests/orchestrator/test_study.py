"""Study files: schema errors, expansion, hashes, plan, the shipped studies and the CLI."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from orchestrator.cli.main import app
from orchestrator.config import config_hash, resolve_config
from orchestrator.errors import ConfigError
from orchestrator.study import (
    PACKAGE_STUDIES,
    RunRecord,
    load_study,
    make_plan,
    parse_study,
    remaining_seconds,
)

SRC = Path("studies/t.yaml")
BASE = {"name": "t", "base": {"preset": "tiny"}, "seeds": [0, 1], "baseline": "a",
        "rows": {"a": {"loss.euc_weight": 0}, "b": {"loss.euc_weight": 1}}}


def _parse(**changes):
    return parse_study({**BASE, **changes}, path=SRC)


def _error(**changes) -> str:
    with pytest.raises(ConfigError) as err:
        _parse(**changes)
    msg = str(err.value)
    assert "\n" not in msg and str(SRC) in msg  # one line, names the file
    return msg


# ----------------------------------------------------------------------------- schema errors
def test_top_level_typo_suggests_the_key() -> None:
    msg = _error(seed=[0])
    assert "unknown key 'seed'" in msg and "did you mean 'seeds'" in msg


def test_row_override_typo_names_the_row_and_suggests() -> None:
    msg = _error(rows={"a": {"model.salency": True}})
    assert "rows.a" in msg and "model.salency" in msg and "did you mean 'saliency'" in msg


def test_wrong_type_names_the_key_path() -> None:
    msg = _error(seeds="zero")
    assert "seeds" in msg and "'zero'" in msg


def test_wrong_value_type_in_a_row_names_row_and_key() -> None:
    msg = _error(rows={"a": {"train.epochs": "many"}})
    assert "rows.a" in msg and "train.epochs" in msg and "'many'" in msg


def test_baseline_must_name_a_row() -> None:
    msg = _error(baseline="A")
    assert "baseline" in msg and "no row named 'A'" in msg and "did you mean 'a'" in msg


def test_reference_rows_must_exist() -> None:
    msg = _error(reference={"source": "paper", "values": {"c": {"recall@1": 1.0}}})
    assert "reference.values.c" in msg


def test_rows_may_not_set_the_seed() -> None:
    assert "seeds" in _error(rows={"a": {"train.seed": 3}})


def test_a_row_may_not_set_a_grid_axis() -> None:
    assert "grid axis" in _error(grid={"loss.euc_weight": [0, 1]})


def test_tune_block_typo_in_nested_model_suggests() -> None:
    msg = _error(tune={"objective": "val/recall@1", "n_trials": 3, "space": {"loss.hyp_weight": {"lo": 0.1}}})
    assert "tune.space.loss.hyp_weight" in msg and "did you mean 'low'" in msg


@pytest.mark.parametrize("param, expected", [
    ({"low": 1, "high": 0.5}, "'low' must be below 'high'"),
    ({"low": 0, "high": 1, "log": True}, "log-scale range needs low > 0"),
    ({"choices": []}, "categorical parameter needs a non-empty 'choices'"),
    ({"type": "int", "low": 0.5, "high": 3}, "int parameter needs integer"),
])
def test_tune_space_ranges_are_checked(param: dict, expected: str) -> None:
    assert expected in _error(tune={"n_trials": 3, "space": {"loss.hyp_weight": param}})


def test_tune_space_keys_must_be_config_keys() -> None:
    msg = _error(tune={"n_trials": 3, "space": {"loss.hyp_wieght": {"low": 0.1, "high": 1}}})
    assert "tune.space" in msg and "did you mean 'loss.hyp_weight'" in msg


def test_tune_needs_a_budget() -> None:
    assert "n_trials" in _error(tune={"space": {"loss.hyp_weight": {"low": 0.1, "high": 1}}})


def test_tune_block_parses_with_defaults() -> None:
    s = _parse(tune={"n_trials": 5, "space": {"loss.temperature": {"low": 0.01, "high": 0.5, "log": True},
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


# ----------------------------------------------------------------------------- expansion
def test_rows_times_seeds_with_seed_in_the_config() -> None:
    s = _parse()
    assert [(r.row, r.seed) for r in s.runs] == [("a", 0), ("a", 1), ("b", 0), ("b", 1)]
    assert all(r.config.train.seed == r.seed for r in s.runs)
    assert len({r.config_hash for r in s.runs}) == 4


def test_hash_is_the_resolved_config_hash() -> None:
    run = _parse().runs[0]
    assert run.config_hash == config_hash(resolve_config(preset="tiny",
                                                         overrides={"loss.euc_weight": 0, "train.seed": 0}))


def test_nested_and_dotted_overrides_are_the_same_run() -> None:
    dotted = _parse(base={"preset": "tiny", "train.epochs": 2})
    nested = _parse(base={"preset": "tiny", "train": {"epochs": 2}})
    assert [r.config_hash for r in dotted.runs] == [r.config_hash for r in nested.runs]


def test_rows_resolving_to_the_same_config_share_one_run() -> None:
    # euc_weight 1.0 is the default: row "c" is row "b" spelled differently
    s = _parse(rows={"a": {"loss.euc_weight": 0}, "b": {"loss.euc_weight": 1}, "c": {}})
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
    s = _parse(switches={"Euc": "loss.euc_weight", "Patch": "model.image_tokenizer=patch"})
    assert s.switch_values() == {"a": {"Euc": False, "Patch": True}, "b": {"Euc": True, "Patch": True}}


def test_without_switches_differing_keys_become_columns() -> None:
    assert _parse().switch_values() == {"a": {"euc_weight": "0"}, "b": {"euc_weight": "1"}}


# ----------------------------------------------------------------------------- plan
def test_plan_states_and_estimates() -> None:
    s = _parse(seeds=[0, 1, 2])
    a0, a1, a2, b0, b1, b2 = (r.config_hash for r in s.runs)
    records = [RunRecord(run_id="1", config_hash=a0, status="FINISHED", duration_s=100.0),
               RunRecord(run_id="2", config_hash=a1, status="FAILED", duration_s=None),
               RunRecord(run_id="3", config_hash=b0, status="FINISHED", duration_s=300.0),
               RunRecord(run_id="4", config_hash=b1, status="RUNNING", duration_s=None),
               RunRecord(run_id="5", config_hash=a1, status="FINISHED", duration_s=120.0)]  # a retry finished
    plan = {(e.run.row, e.run.seed): e for e in make_plan(s, records=records)}
    assert plan["a", 0].state == "done" and plan["a", 0].duration_s == 100.0 and not plan["a", 0].estimated
    assert plan["a", 1].state == "done"
    assert plan["b", 1].state == "running" and plan["b", 2].state == "pending"
    assert plan["a", 2].duration_s == pytest.approx(110.0) and plan["a", 2].estimated  # mean of row a
    assert plan["b", 2].duration_s == pytest.approx(300.0)
    left = remaining_seconds(list(plan.values()), workers=2)
    assert left == pytest.approx((110.0 + 300.0 + 300.0) / 2)


def test_plan_with_nothing_finished_has_no_estimate() -> None:
    plan = make_plan(_parse(), records=[])
    assert all(e.state == "pending" and e.duration_s is None for e in plan)
    assert remaining_seconds(plan) is None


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


# ----------------------------------------------------------------------------- CLI
@pytest.fixture
def cli_ws(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    (tmp_path / "studies").mkdir()
    (tmp_path / "studies" / "t.yaml").write_text(yaml.safe_dump(BASE))
    return tmp_path


def _text(result) -> str:
    return re.sub(r"\s+", " ", result.output)


def test_cli_list_show_plan(cli_ws: Path) -> None:
    runner = CliRunner()
    listed = runner.invoke(app, ["study", "list"])
    assert listed.exit_code == 0 and "t" in listed.output and "paper-modules" in listed.output
    shown = runner.invoke(app, ["study", "show", "t"])
    s = load_study("t")
    assert shown.exit_code == 0 and all(r.config_hash in shown.output for r in s.runs)
    planned = runner.invoke(app, ["study", "plan", "t"])
    assert planned.exit_code == 0, planned.output
    assert "4 runs: 0 done, 0 running, 0 failed, 4 pending" in _text(planned)
    assert not (cli_ws / "mlruns" / "queue").exists()  # planning writes no queue


def test_cli_unknown_study_is_exit_2(cli_ws: Path, monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    from orchestrator.cli.main import main

    monkeypatch.setattr("sys.argv", ["i2ploc", "study", "plan", "nope"])
    with pytest.raises(SystemExit) as exc:
        main()
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "no study named 'nope'" in re.sub(r"\s+", " ", err) and "Traceback" not in err


def test_live_view_shows_counts_and_each_workers_run() -> None:
    import time

    from rich.console import Console

    from orchestrator.cli.study import status_view
    from orchestrator.launch import Snapshot, WorkerView

    snap = Snapshot(study="t", total=4, done=1, running=1, pending=2, started=time.time() - 5,
                    workers={0: WorkerView(device="cpu", row="Attn", seed=1, config_hash="abc123", epoch=2, epochs=4,
                                           started=time.time() - 3, state="running"),
                             1: WorkerView(device="0", state="idle")},
                    last_events=["none seed 0 (ffff): FINISHED"])
    console = Console(width=160, record=True)
    console.print(status_view(snap))
    text = console.export_text()
    assert "done 1" in text and "running 1" in text and "pending 2" in text and "of 4" in text
    assert "Attn seed 1 (abc123)" in text and "epoch 2/4" in text and "idle" in text
    assert "FINISHED" in text
