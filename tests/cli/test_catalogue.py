"""A catalogue of bad inputs, each run through the installed `i2ploc` as a user would.

Every case must end with exit code 2 (a user error) or 1 (a run that failed), exactly one
`error: ...` line on stderr naming the problem, no traceback, and nothing written: the project
folder and the input files are byte-for-byte as before. Most cases fail in the pre-flight checks
(orchestrator/preflight.py), before any MLflow run, worker or model exists, so they cost one
interpreter start each; the few that need torch (checkpoints, pretrained weights, the batch
check) are marked slow.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import shutil
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import yaml
from cli_helpers import assert_one_error_line, run_i2ploc

Setup = Callable[[Path, Path], None]  # (project folder, a private copy of the tiny dataset)


@dataclass(frozen=True)
class Case:
    id: str
    argv: tuple[str, ...]  # "{data}" is the dataset copy, "{proj}" the project folder, "{port}" a free port
    needle: str  # what the one error line must say
    setup: Setup | None = None
    code: int = 2
    marks: tuple = field(default_factory=tuple)


# ------------------------------------------------------------------ setups (each breaks one thing)
def _write(rel: str, text: str | bytes) -> Setup:
    def setup(proj: Path, data: Path) -> None:
        path = proj / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        (path.write_bytes if isinstance(text, bytes) else path.write_text)(text)
    return setup


def _edit_meta(change: Callable[[dict], None]) -> Setup:
    def setup(proj: Path, data: Path) -> None:
        meta = yaml.safe_load((data / "dataset.yaml").read_text())
        change(meta)
        (data / "dataset.yaml").write_text(yaml.safe_dump(meta))
    return setup


def _edit_index(change: Callable[[str], str]) -> Setup:
    def setup(proj: Path, data: Path) -> None:
        index = data / "s_train" / "index.csv"
        index.write_text(change(index.read_text()))
    return setup


def _truncate_submap(proj: Path, data: Path) -> None:
    path = data / "s_train" / "submaps" / "0002.bin"
    path.write_bytes(path.read_bytes()[:10])


def _remove_image(proj: Path, data: Path) -> None:
    (data / "s_val" / "images" / "0001.png").unlink()


def _no_dataset_yaml(proj: Path, data: Path) -> None:
    (data / "dataset.yaml").unlink()


def _nan_submap(proj: Path, data: Path) -> None:
    path = data / "s_train" / "submaps" / "0001.bin"
    np.full((256, 4), np.nan, dtype=np.float32).tofile(path)  # the right size: only reading it tells


def _corrupt_png(proj: Path, data: Path) -> None:
    (data / "s_train" / "images" / "0003.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"not a png" * 10)


class _Evil:  # a pickle that would run code when loaded without weights_only
    def __reduce__(self):
        return (exec, ("open('PWNED', 'w').write('x')",))


def _evil_pickle(rel: str) -> Setup:
    def setup(proj: Path, data: Path) -> None:
        import torch

        torch.save({"format": "i2ploc-checkpoint/1", "x": _Evil()}, proj / rel)
    return setup


def _torch_file(rel: str, make: Callable[[Path], dict]) -> Setup:
    def setup(proj: Path, data: Path) -> None:
        import torch

        torch.save(make(data), proj / rel)
    return setup


def _ckpt_without_config(data: Path) -> dict:
    return {"format": "i2ploc-checkpoint/1", "model": {}}


def _ckpt_bad_config(data: Path) -> dict:
    return {"format": "i2ploc-checkpoint/1", "model": {}, "config": {"train": {"epochs": "many"}}}


def _ckpt_wrong_weights(data: Path) -> dict:
    import torch

    from orchestrator.config import resolve_config

    cfg = resolve_config(preset="tiny", overrides={"data.path": str(data)})
    return {"format": "i2ploc-checkpoint/1", "config": cfg.model_dump(mode="json"),
            "model": {"foo.weight": torch.zeros(3)}}


def _other_state_dict(data: Path) -> dict:
    import torch

    return {"foo.weight": torch.zeros(3)}


STUDY_OK = """\
name: cat
description: a catalogue study
seeds: [0]
base:
  data: {{path: {data}, num_points: 256}}
  train: {{epochs: 1, batch_size: {batch}}}
rows:
  a: {{}}
  b: {{model.saliency: false}}
"""


def _study(text: str, *, name: str = "cat.yaml", encoding: str = "utf-8") -> Setup:
    def setup(proj: Path, data: Path) -> None:
        (proj / "studies").mkdir(exist_ok=True)
        text_ = text.replace("{data}", str(data)).replace("{proj}", str(proj))
        (proj / "studies" / name).write_bytes(text_.encode(encoding))
    return setup


def _study_ok(*, batch: int = 2, data: str = "{data}") -> Setup:
    return _study(STUDY_OK.format(data=data, batch=batch))


def _both(*setups: Setup) -> Setup:
    def setup(proj: Path, data: Path) -> None:
        for s in setups:
            s(proj, data)
    return setup


slow = (pytest.mark.slow,)  # needs torch in the CLI process (checkpoint / pretrained loads, the batch check)

CASES = [
    # ---------------------------------------------------------------- train: config and data
    Case("train-unknown-key", ("train", "--set", "train.epoch=3"), "'train.epoch'"),
    Case("train-bad-value", ("train", "--set", "train.epochs=-1"), "train.epochs"),
    Case("train-set-without-value", ("train", "--set", "novalue"), "expected key=value"),
    Case("train-no-data-folder", ("train", "--data", "{proj}/nowhere"), "no such folder"),
    Case("train-no-dataset-yaml", ("train", "--data", "{data}"), "dataset.yaml: missing", _no_dataset_yaml),
    Case("train-dataset-yaml-not-yaml", ("train", "--data", "{data}"), "unreadable",
         lambda p, d: (d / "dataset.yaml").write_text("format: [unclosed\n")),
    Case("train-wrong-format", ("train", "--data", "{data}"), "format must be",
         _edit_meta(lambda m: m.update(format="other/9"))),
    Case("train-frames-mismatch", ("train", "--data", "{data}"), "dataset.yaml sequences.s_train.frames says",
         _edit_meta(lambda m: m["sequences"]["s_train"].update(frames=99))),
    Case("train-index-missing-column", ("train", "--data", "{data}"), "missing column(s) role",
         _edit_index(lambda t: t.replace(",role,", ",kind,", 1))),
    Case("train-index-nan-position", ("train", "--data", "{data}"), "is not a finite number",
         _edit_index(lambda t: t.replace("\n1,3.0,", "\n1,nan,", 1))),
    Case("train-image-missing", ("train", "--data", "{data}"), "0001.png: missing", _remove_image),
    Case("train-submap-truncated", ("train", "--data", "{data}"), "not a positive multiple of 16", _truncate_submap),
    Case("train-run-dir-unwritable", ("train", "--data", "{data}", "--run-dir", "/proc/i2ploc-run"), "cannot write"),
    Case("train-batch-larger-than-split", ("train", "--data", "{data}", "--set", "train.batch_size=64"),
         "larger than the train split", marks=slow),
    Case("train-pretrained-missing", ("train", "--data", "{data}", "--set", "train.batch_size=2", "--set", "model.pretrained={proj}/none.pt"),
         "file not found", marks=slow),
    Case("train-pretrained-text-file", ("train", "--data", "{data}", "--set", "train.batch_size=2", "--set", "model.pretrained={proj}/w.pt"),
         "not a torch checkpoint", _write("w.pt", "these are not weights\n"), marks=slow),
    Case("train-pretrained-malicious", ("train", "--data", "{data}", "--set", "train.batch_size=2", "--set", "model.pretrained={proj}/w.pt"),
         "not a torch checkpoint", _evil_pickle("w.pt"), marks=slow),
    Case("train-pretrained-other-model", ("train", "--data", "{data}", "--set", "train.batch_size=2", "--set", "model.pretrained={proj}/w.pt"),
         "does not fit the image tower", _torch_file("w.pt", _other_state_dict), marks=slow),
    # ---------------------------------------------------------------- eval: checkpoints
    Case("eval-neither", ("eval",), "exactly one of --run-id and --checkpoint"),
    Case("eval-two-devices", ("eval", "--checkpoint", "{proj}/best.pt", "--devices", "0,1"), "one device"),
    Case("eval-set-model-key", ("eval", "--checkpoint", "{proj}/best.pt", "--set", "model.clusters=3"),
         "eval.* and data.* keys only"),
    Case("eval-missing-checkpoint", ("eval", "--checkpoint", "{proj}/best.pt"), "no such file"),
    Case("eval-text-checkpoint", ("eval", "--checkpoint", "{proj}/best.pt"), "not an i2ploc checkpoint",
         _write("best.pt", "hello\n"), marks=slow),
    Case("eval-malicious-checkpoint", ("eval", "--checkpoint", "{proj}/best.pt"), "not an i2ploc checkpoint",
         _evil_pickle("best.pt"), marks=slow),
    Case("eval-checkpoint-without-config", ("eval", "--checkpoint", "{proj}/best.pt"), "incomplete i2ploc checkpoint",
         _torch_file("best.pt", _ckpt_without_config), marks=slow),
    Case("eval-checkpoint-invalid-config", ("eval", "--checkpoint", "{proj}/best.pt"), "its config does not validate",
         _torch_file("best.pt", _ckpt_bad_config), marks=slow),
    Case("eval-checkpoint-wrong-weights", ("eval", "--checkpoint", "{proj}/best.pt"),
         "its weights do not fit its config's model", _torch_file("best.pt", _ckpt_wrong_weights), marks=slow),
    # ---------------------------------------------------------------- study files
    Case("study-unknown-name", ("study", "plan", "nosuchstudy"), "no study named 'nosuchstudy'"),
    Case("study-not-utf8", ("study", "run", "cat"), "not UTF-8",
         _study("name: cat\ndescription: caf\xe9\nrows: {a: {}}\n", encoding="latin-1")),
    Case("study-duplicate-row", ("study", "run", "cat"), "duplicate key 'a' (first given on line 4)",
         _study("name: cat\nseeds: [0]\nrows:\n  a: {}\n  b: {}\n  a: {model.saliency: false}\n")),
    Case("study-duplicate-override", ("study", "show", "cat"), "duplicate key 'train'",
         _study("name: cat\nseeds: [0]\nbase:\n  train: {epochs: 1}\n  train: {epochs: 2}\nrows: {a: {}}\n")),
    Case("study-yaml-syntax", ("study", "plan", "cat"), "cat.yaml: line 4", _study("name: cat\nrows:\n  a: [\n")),
    Case("study-typo-in-base", ("study", "run", "cat"), "unknown key",
         _study("name: cat\nseeds: [0]\nbase: {train.epoch: 1}\nrows: {a: {}}\n")),
    Case("study-data-missing", ("study", "run", "cat"), "no such folder", _study_ok(data="{proj}/nodata")),
    Case("study-batch-too-large", ("study", "run", "cat"), "larger than the train split", _study_ok(batch=64),
         marks=slow),
    Case("study-work-without-storage", ("study", "work", "cat"), "Missing option '--storage'", _study_ok()),
    Case("tune-without-tune-block", ("tune", "run", "cat"), "tune", _study_ok(), marks=slow),
    # ---------------------------------------------------------------- reports and data commands
    Case("report-out-unwritable", ("report", "cat", "--format", "md", "--out", "/proc/x.md"), "/proc/x.md",
         _study_ok()),
    Case("report-out-is-a-folder", ("report", "cat", "--format", "csv", "--out", "{proj}"), "is a folder",
         _study_ok()),
    Case("report-bad-metric", ("report", "cat", "--metric", "test/recall@abc"), "--metric 'test/recall@abc'",
         _study_ok()),
    Case("report-unknown-split", ("report", "cat", "--metric", "train/recall@1"), "--metric 'train/recall@1'",
         _study_ok()),
    Case("report-rich-to-file", ("report", "cat", "--out", "{proj}/r.txt"), "--out needs --format", _study_ok()),
    Case("inspect-out-unwritable", ("data", "inspect", "{data}", "--out", "/proc/x.png"), "/proc/x.png"),
    Case("inspect-unknown-sequence", ("data", "inspect", "{data}", "--sequence", "nope", "--out", "{proj}/p.png"),
         "nope"),
    Case("check-broken-dataset", ("data", "check", "{data}"), "1 problem(s) found", _truncate_submap),
    Case("prepare-no-root", ("data", "prepare", "kitti360", "--root", "{proj}/raw", "--out", "{proj}/out"), "raw"),
    Case("ui-bad-storage-url", ("ui", "--port", "{port}", "--storage", "mysql://x/y"), "mysql"),
    # ---------------------------------------------------------------- a failed run: exit 1, one line naming it
    Case("train-undecodable-image", ("train", "--data", "{data}", "--run-dir", "{proj}/run", "-q", "--set",
                                     "train.epochs=1", "--set", "train.batch_size=2", "--set", "data.num_points=256",
                                     "--set", "eval.diagnostics=false"),
         "FAILED", _corrupt_png, code=1, marks=slow),
    Case("train-all-nan-submap", ("train", "--data", "{data}", "--run-dir", "{proj}/run", "-q", "--set",
                                  "train.epochs=1", "--set", "train.batch_size=2", "--set", "data.num_points=256",
                                  "--set", "eval.diagnostics=false"),
         "0001.bin", _nan_submap, code=1, marks=slow),
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _snapshot(*folders: Path) -> dict[str, str]:
    out = {}
    for folder in folders:
        for p in sorted(folder.rglob("*")):
            out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
    return out


@pytest.mark.parametrize("case", [pytest.param(c, id=c.id, marks=c.marks) for c in CASES])
def test_bad_input_gives_one_line_and_writes_nothing(case: Case, project: Path, prepared: Path,
                                                     tmp_path: Path) -> None:
    data = tmp_path / "data"
    shutil.copytree(prepared, data)
    if case.setup is not None:
        case.setup(project, data)
    before = _snapshot(project, data)
    argv = [a.replace("{data}", str(data)).replace("{proj}", str(project)).replace("{port}", str(_free_port()))
            for a in case.argv]
    res = run_i2ploc(*argv, cwd=project)
    assert_one_error_line(res, code=case.code, needle=case.needle)
    assert not (project / "PWNED").exists()  # no checkpoint ran code
    after = _snapshot(project, data)
    if case.code == 1:  # a failed run keeps its MLflow record, run folder and grouping cache; the inputs stay
        kept = (str(project / "mlruns"), str(project / "run"), str(data / ".cache"))
        after = {k: v for k, v in after.items() if not k.startswith(kept)}
    assert after == before


def test_catalogue_size() -> None:
    assert len(CASES) >= 30 and len({c.id for c in CASES}) == len(CASES)


def test_one_broken_study_file_does_not_break_study_list(project: Path, prepared: Path) -> None:
    _study_ok()(project, prepared)
    _study("name: latin\ndescription: caf\xe9\nrows: {a: {}}\n", name="latin.yaml", encoding="latin-1")(
        project, prepared)
    _study("name: dup\nrows:\n  a: {}\n  a: {}\n", name="dup.yaml")(project, prepared)
    res = run_i2ploc("study", "list", cwd=project)
    assert res.code == 0 and "Traceback" not in res.stderr, res.stderr
    text = " ".join(res.stdout.split())
    assert "cat" in text and "a catalogue study" in text  # the good one, listed as usual
    assert "latin" in text and "not UTF-8" in text  # the broken ones, with their errors
    assert "dup" in text and "duplicate key 'a'" in text


@pytest.mark.slow
def test_pickle_fixture_would_run_code_without_weights_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The malicious cases above prove something only if the file really is hostile.
    import torch

    monkeypatch.chdir(tmp_path)
    torch.save({"x": _Evil()}, tmp_path / "evil.pt")
    with pytest.raises(pickle.UnpicklingError):
        torch.load(tmp_path / "evil.pt", weights_only=True)
    assert not (tmp_path / "PWNED").exists()
    torch.load(tmp_path / "evil.pt", weights_only=False)
    assert (tmp_path / "PWNED").exists()


def test_prepared_fixture_passes_the_checks(prepared: Path) -> None:
    from orchestrator.data.check import check_dataset

    assert check_dataset(prepared) == []
    assert np.fromfile(prepared / "s_train" / "submaps" / "0000.bin", dtype=np.float32).size == 256 * 4


# ------------------------------------------------------------------ value ranges (issue 22 item 6)
# Values that parse but mean nothing: caught at validation, one line, exit 2, before anything is
# written (a run never starts to fail later on a NaN learning rate, 1 epoch read from `true`, ...).
VALUE_CASES = [
    Case("train-lr-infinite", ("train", "--data", "{data}", "--set", "train.lr_image=.inf"),
         "train.lr_image: Input should be a finite number"),
    Case("train-lr-nan", ("train", "--data", "{data}", "--set", "train.lr_point=.nan"),
         "train.lr_point: Input should be a finite number"),
    Case("train-lr-zero", ("train", "--data", "{data}", "--set", "train.lr_aggregator=0"),
         "train.lr_aggregator: Input should be greater than 0"),
    Case("train-epochs-true", ("train", "--data", "{data}", "--set", "train.epochs=true"),
         "train.epochs: expected a number, not true/false"),
    Case("train-batch-size-zero", ("train", "--data", "{data}", "--set", "eval.batch_size=0"),
         "eval.batch_size: Input should be greater than or equal to 1"),
    Case("train-workers-negative", ("train", "--data", "{data}", "--set", "data.workers=-1"),
         "data.workers: Input should be greater than or equal to 0"),
    Case("train-radius-infinite", ("train", "--data", "{data}", "--set", "eval.positive_radius=.inf"),
         "eval.positive_radius: Input should be a finite number"),
    Case("train-recall-at-zero", ("train", "--data", "{data}", "--set", "eval.recall_at=[0, 5]"),
         "eval.recall_at.0: Input should be greater than or equal to 1"),
    Case("train-recall-at-empty", ("train", "--data", "{data}", "--set", "eval.recall_at=[]"),
         "eval.recall_at: needs at least one N"),
    Case("study-seed-true", ("study", "plan", "cat"), "seeds.0: Input should be a valid integer",
         _study(STUDY_OK.format(data="{data}", batch=2).replace("seeds: [0]", "seeds: [true]"))),
    Case("study-row-max-minutes-nan", ("study", "run", "cat"), "train.max_minutes: Input should be a finite number",
         _study(STUDY_OK.format(data="{data}", batch=2).replace("b: {model.saliency: false}",
                                                                "b: {train.max_minutes: .nan}"))),
    Case("train-select-metric-unknown", ("train", "--data", "{data}", "--set", "eval.select_metric=recall@3"),
         "select_metric 'recall@3' is not a validation metric"),
    Case("study-run-empty-storage", ("study", "run", "cat", "--storage", ""), "--storage '': empty", _study_ok()),
    Case("study-plan-empty-storage", ("study", "plan", "cat", "--storage", ""), "--storage '': empty", _study_ok()),
]


@pytest.mark.parametrize("case", [pytest.param(c, id=c.id, marks=c.marks) for c in VALUE_CASES])
def test_bad_value_gives_one_line_and_writes_nothing(case: Case, project: Path, prepared: Path, tmp_path: Path) -> None:
    test_bad_input_gives_one_line_and_writes_nothing(case, project, prepared, tmp_path)


# ------------------------------------------------------------------ files that are not what they say (issue 22 items 7, 8)
# A YAML alias bomb (a few hundred bytes of aliases of aliases, billions of values expanded), a
# study "file" that is a FIFO (reading it would block for ever), a folder or a symlink loop, and
# a prepared dataset whose sequence names step out of it: one line naming the file, exit 2.
ALIAS_BOMB = "".join(f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 9) if i else ', '.join(['x'] * 9)}]\n"
                     for i in range(9))


def _fifo(rel: str) -> Setup:
    def setup(proj: Path, data: Path) -> None:
        (proj / rel).parent.mkdir(parents=True, exist_ok=True)
        os.mkfifo(proj / rel)
    return setup


def _symlink_loop(rel: str) -> Setup:
    def setup(proj: Path, data: Path) -> None:
        (proj / rel).parent.mkdir(parents=True, exist_ok=True)
        (proj / rel).symlink_to(proj / rel)
    return setup


def _rename_sequence(new: str) -> Setup:
    def setup(proj: Path, data: Path) -> None:
        meta = yaml.safe_load((data / "dataset.yaml").read_text())
        meta["sequences"][new] = meta["sequences"].pop("s_train")
        (data / "dataset.yaml").write_text(yaml.safe_dump(meta))
    return setup


HARDENING_CASES = [
    Case("study-alias-bomb", ("study", "plan", "cat"), "cat.yaml: its aliases expand to more than",
         _study(STUDY_OK.format(data="{data}", batch=2) + "reference:\n  values:\n" + "".join(
             "    " + line + "\n" for line in ALIAS_BOMB.splitlines()))),
    Case("study-alias-loop", ("study", "show", "cat"), "refers to a value that contains it",
         _study(STUDY_OK.format(data="{data}", batch=2) + "description_loop: &d [1, *d]\n")),
    Case("study-file-is-a-fifo", ("study", "plan", "cat"), "cat.yaml: is a FIFO", _fifo("studies/cat.yaml")),
    Case("study-file-is-a-folder", ("study", "show", "cat"), "cat.yaml: is a folder",
         lambda p, d: (p / "studies" / "cat.yaml").mkdir(parents=True)),
    Case("study-file-symlink-loop", ("study", "run", "cat"), "cat.yaml: cannot be read", _symlink_loop("studies/cat.yaml")),
    Case("study-path-is-a-fifo", ("study", "plan", "{proj}/x.yaml"), "x.yaml: is a FIFO", _fifo("x.yaml")),
    Case("dataset-sequence-name-parent", ("train", "--data", "{data}"), "sequence name '../s_train' must be a single",
         _rename_sequence("../s_train")),
    Case("dataset-sequence-name-absolute", ("train", "--data", "{data}"), "must be a single folder name",
         _rename_sequence("/tmp/s_train")),
    Case("dataset-sequence-name-nested", ("study", "run", "cat"), "must be a single folder name",
         _both(_rename_sequence("s_train/../../s_train"), _study_ok())),
    Case("dataset-yaml-alias-bomb", ("train", "--data", "{data}"), "aliases expand to more than",
         lambda p, d: (d / "dataset.yaml").write_text((d / "dataset.yaml").read_text() + ALIAS_BOMB)),
]


@pytest.mark.parametrize("case", [pytest.param(c, id=c.id, marks=c.marks) for c in HARDENING_CASES])
def test_unreadable_or_hostile_file_gives_one_line(case: Case, project: Path, prepared: Path, tmp_path: Path) -> None:
    test_bad_input_gives_one_line_and_writes_nothing(case, project, prepared, tmp_path)


def test_alias_bomb_fifo_and_loop_do_not_break_study_list(project: Path, prepared: Path) -> None:
    _study_ok()(project, prepared)
    _study("name: bomb\nrows: {a: {}}\nreference:\n  values:\n"
           + "".join("    " + line + "\n" for line in ALIAS_BOMB.splitlines()), name="bomb.yaml")(project, prepared)
    _fifo("studies/fifo.yaml")(project, prepared)
    _symlink_loop("studies/loop.yaml")(project, prepared)
    res = run_i2ploc("study", "list", cwd=project, timeout=60)
    assert res.code == 0 and "Traceback" not in res.stderr, res.stderr
    text = " ".join(res.stdout.split())
    assert "a catalogue study" in text  # the good one, listed as usual
    assert "aliases expand" in text and "is a FIFO" in text and "cannot be read" in text
