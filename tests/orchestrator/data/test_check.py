"""`check_dataset`: a clean prepared dataset has no problem; a damaged one reports all of them at once."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from cli_helpers import run_cli

from orchestrator.data.check import check_dataset


def write_tiny_dataset(out: Path, *, frames: int = 6, size: tuple[int, int] = (8, 16)) -> Path:
    """A small prepared dataset in the contract's format, written by hand (the format, not a writer, is under test)."""
    rng = np.random.default_rng(0)
    splits = {"seq_a": "train", "seq_b": "val", "seq_c": "test"}
    for s, (name, _) in enumerate(splits.items()):
        (out / name / "images").mkdir(parents=True)
        (out / name / "submaps").mkdir()
        with (out / name / "index.csv").open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["frame", "east", "north", "role", "image", "submap"])
            for f in range(frames):
                img, sub = f"{name}/images/{f:010d}.png", f"{name}/submaps/{f:010d}.bin"
                cv2.imwrite(str(out / img), rng.integers(0, 255, (*size, 3), dtype=np.uint8))
                rng.normal(size=(50, 4)).astype(np.float32).tofile(out / sub)
                w.writerow([f, 4.0 * f + 100 * s, 0.0, "query" if f % 2 else "database", img, sub])
    meta = {"format": "i2ploc-prepared/1", "source": "synthetic", "image_size": list(size),
            "sequences": {n: {"split": sp, "frames": frames} for n, sp in splits.items()}, "skipped": []}
    (out / "dataset.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    return out


@pytest.fixture
def clean(tmp_path: Path) -> Path:
    return write_tiny_dataset(tmp_path / "clean")


def test_a_clean_dataset_has_no_problem(clean: Path) -> None:
    assert check_dataset(clean) == []


def test_every_problem_is_listed(clean: Path, tmp_path: Path) -> None:
    ds = clean
    meta = yaml.safe_load((ds / "dataset.yaml").read_text())
    train, val, test = list(meta["sequences"])
    rows = list(csv.DictReader((ds / train / "index.csv").open()))
    # 1: a truncated submap; 2: a missing image; 3: an image of the wrong size.
    (ds / rows[0]["submap"]).write_bytes(b"\x00" * 20)
    (ds / rows[1]["image"]).unlink()
    cv2.imwrite(str(ds / rows[2]["image"]), np.zeros((5, 7, 3), np.uint8))
    # 4: an all-NaN submap.
    np.full((3, 4), np.nan, dtype=np.float32).tofile(ds / rows[3]["submap"])
    # 5: a bad role, 6: a bad coordinate (in another sequence's index).
    val_rows = list(csv.DictReader((ds / val / "index.csv").open()))
    val_rows[0]["role"] = "both"
    val_rows[1]["east"] = "nan"
    with (ds / val / "index.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(val_rows[0]))
        w.writeheader()
        w.writerows(val_rows)
    # 7: a frame count that disagrees, 8: a missing index.
    meta["sequences"][train]["frames"] += 1
    (ds / test / "index.csv").unlink()
    (ds / "dataset.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))

    problems = [str(p) for p in check_dataset(ds)]
    expected = [
        f"{rows[0]['submap']}: size 20 bytes is not a multiple of 16",
        f"{rows[1]['image']}: missing (image of line 3",
        f"{rows[2]['image']}: image is 5x7, dataset.yaml image_size says",
        f"{rows[3]['submap']}: no finite point",
        f"{val}/index.csv:2: unknown role 'both'",
        f"{val}/index.csv:3: east 'nan' is not a finite number",
        f"{train}/index.csv: has {len(rows)} frames, dataset.yaml says {len(rows) + 1}",
        f"{test}/index.csv: missing (dataset.yaml lists sequence",
    ]
    for e in expected:
        assert any(p.startswith(e) for p in problems), (e, problems)
    assert len(problems) == len(expected), problems
    assert all("\n" not in p for p in problems)


def test_broken_metadata(tmp_path: Path) -> None:
    assert [str(p) for p in check_dataset(tmp_path)] == ["dataset.yaml: missing (not a prepared dataset)"]
    (tmp_path / "dataset.yaml").write_text("format: other\nsource: moon\nimage_size: [0, 3]\nsequences: {}\n")
    problems = [str(p) for p in check_dataset(tmp_path)]
    assert len(problems) == 4, problems
    assert problems[0] == "dataset.yaml: format must be 'i2ploc-prepared/1', got 'other'"




def test_check_cli_lists_problems_and_exits_2(clean: Path, monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert run_cli(monkeypatch, "data", "check", str(clean)) == 0
    assert "no problems found" in capsys.readouterr().out
    (clean / "seq_a" / "submaps" / f"{0:010d}.bin").write_bytes(b"\x00" * 4)
    (clean / "seq_b" / "images" / f"{1:010d}.png").unlink()
    assert run_cli(monkeypatch, "data", "check", str(clean)) == 2
    captured = capsys.readouterr()
    lines = captured.out.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith("seq_a/submaps/0000000000.bin: size 4 bytes")
    assert lines[1].startswith("seq_b/images/0000000001.png: missing")
    assert "2 problem(s) found" in captured.err


def test_inspect_cli_writes_a_picture(clean: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "pics" / "preview.png"
    assert run_cli(monkeypatch, "data", "inspect", str(clean), "--out", str(out)) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 500
    assert img.std() > 10  # not a blank canvas
    assert run_cli(monkeypatch, "data", "inspect", str(clean), "--out", str(out), "--sequence", "nope") == 2
