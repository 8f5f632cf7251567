"""Running the real `i2ploc` entry point from tests: in-process (`run_cli`) or as the installed
program in a subprocess (`run_i2ploc`), as a user runs it.

Typer's CliRunner takes another path through typer's bundled click (it catches what the real
entry point must format itself), so exit codes and error lines are asserted on the real process:
its exit code, its stderr and what it left on disk.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml


def run_cli(monkeypatch: pytest.MonkeyPatch, *args: str) -> int:
    """The real entry point (its UserError -> exit 2 handling included), in-process."""
    from orchestrator.cli.main import main

    monkeypatch.setattr("sys.argv", ["i2ploc", *args])
    try:
        main()
    except SystemExit as stop:
        return int(stop.code or 0)
    return 0


ENTRY_POINT = Path(sys.executable).parent / "i2ploc"  # what `pip install -e .` put beside the interpreter


@dataclass(frozen=True)
class Result:
    code: int
    stdout: str
    stderr: str

    @property
    def err_lines(self) -> list[str]:
        return [ln for ln in self.stderr.splitlines() if ln.strip()]


def run_i2ploc(*args: str, cwd: Path, env: dict[str, str] | None = None, timeout: float = 120) -> Result:
    """`i2ploc ARGS...` in `cwd` with a private tracking store; no terminal (as in CI or a pipe)."""
    full_env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}",
                "OMP_NUM_THREADS": "1", "COLUMNS": "200", **(env or {})}
    proc = subprocess.run([str(ENTRY_POINT), *args], cwd=cwd, env=full_env, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)
    return Result(code=proc.returncode, stdout=proc.stdout, stderr=proc.stderr)


def assert_one_error_line(res: Result, *, code: int, needle: str) -> str:
    """Exit `code`, exactly one non-empty stderr line, `error: ...` containing `needle`, no traceback."""
    assert "Traceback" not in res.stderr + res.stdout, res.stderr
    assert res.code == code, (res.code, res.stderr)
    assert len(res.err_lines) == 1, res.stderr
    line = res.err_lines[0]
    assert line.startswith("error: ") and needle in line, line
    return line


def make_prepared(root: Path, *, frames: int = 6, image_hw: tuple[int, int] = (16, 32), points: int = 256) -> Path:
    """A minimal prepared dataset (i2ploc-prepared/1) written directly: three sequences (train, val,
    test) of `frames` frames each, random images and submaps. Enough for every check made before a
    run starts; built in milliseconds instead of `data synth`'s tens of seconds."""
    rng = np.random.default_rng(0)
    root.mkdir(parents=True, exist_ok=True)
    sequences = {}
    for name, split in (("s_train", "train"), ("s_val", "val"), ("s_test", "test")):
        (root / name / "images").mkdir(parents=True, exist_ok=True)
        (root / name / "submaps").mkdir(parents=True, exist_ok=True)
        rows = []
        for i in range(frames):
            img = f"{name}/images/{i:04d}.png"
            sub = f"{name}/submaps/{i:04d}.bin"
            cv2.imwrite(str(root / img), rng.integers(0, 255, (*image_hw, 3), dtype=np.uint8))
            pts = rng.normal(size=(points, 4)).astype(np.float32)
            pts.tofile(root / sub)
            rows.append({"frame": i, "east": 3.0 * i, "north": 0.0, "role": "query" if i % 2 else "database",
                         "image": img, "submap": sub})
        with (root / name / "index.csv").open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=["frame", "east", "north", "role", "image", "submap"])
            writer.writeheader()
            writer.writerows(rows)
        sequences[name] = {"split": split, "frames": frames}
    meta = {"format": "i2ploc-prepared/1", "source": "synthetic", "image_size": list(image_hw),
            "sequences": sequences, "skipped": []}
    (root / "dataset.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    return root


def group_pids(pgid: int) -> list[int]:
    """Live (not zombie) processes of a process group (what a stopped launcher must not leave behind)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out

