"""orchestrator.util: the suggester, the flattener and the atomic write helper."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest

from orchestrator.util import atomic_write, flatten, suggest


def test_suggest_is_case_insensitive_and_keeps_the_choice_spelling() -> None:
    assert suggest("attn", ["none", "Attn", "Attn+Euc"]) == "; did you mean 'Attn'?"
    assert suggest("SEEDS", ["seeds", "rows"]) == "; did you mean 'seeds'?"
    assert suggest("zzz", ["seeds", "rows"]) == ""


def test_flatten_nested_and_dotted_keys_alike() -> None:
    assert flatten({"model": {"saliency": True, "heads": {"n": 2}}, "loss.euc_weight": 0}) == {
        "model.saliency": True, "model.heads.n": 2, "loss.euc_weight": 0}
    with pytest.raises(TypeError, match="must be a string"):
        flatten({"model": {1: True}})


@pytest.mark.parametrize("data", ["text ü\n", b"\x00bytes", lambda fh: fh.write(b"from a writer")])
def test_atomic_write_replaces_the_file_readable_by_all(tmp_path: Path, data) -> None:
    path = tmp_path / "sub" / "out.bin"
    path.parent.mkdir()
    path.write_text("old")
    atomic_write(path, data)
    expected = data.encode() if isinstance(data, str) else data if isinstance(data, bytes) else b"from a writer"
    assert path.read_bytes() == expected
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    assert [p.name for p in path.parent.iterdir()] == ["out.bin"]  # no temp file left


def test_atomic_write_failure_keeps_the_old_file_and_no_temp(tmp_path: Path) -> None:
    path = tmp_path / "out.txt"
    path.write_text("old")

    def broken(fh) -> None:
        fh.write(b"half")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        atomic_write(path, broken)
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_atomic_write_creates_missing_folders(tmp_path: Path) -> None:
    atomic_write(tmp_path / "a" / "b" / "c.txt", "x")
    assert (tmp_path / "a" / "b" / "c.txt").read_text() == "x"
