"""A very small synthetic dataset for the training tests, built once per test session.

Both test_train.py and test_cli_train.py need it; the folder under pytest's session temp dir is
reused when it is already complete (synthesising it takes tens of seconds on a loaded machine).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml

from orchestrator.data.synth import synthesize


def tiny_world(factory: pytest.TempPathFactory) -> Path:
    """3 short sequences (train, val, test) of the tiny synthetic world."""
    out = factory.getbasetemp() / "i2ploc-train-world"
    if not (out / "dataset.yaml").is_file():
        shutil.rmtree(out, ignore_errors=True)
        synthesize(out=out, preset="tiny", sequences=3, seed=0, frames=28)
    return out


def memo_world(factory: pytest.TempPathFactory) -> Path:
    """The same data, but validation = a copy of the train sequence's index under another name.

    A memorisation check: with a few dozen pairs the loop cannot be expected to generalise to
    another world (benchmarks/bench_learning.py checks that), but it must learn what it sees.
    """
    world = tiny_world(factory)
    out = factory.getbasetemp() / "i2ploc-train-memo"
    if (out / "dataset.yaml").is_file():
        return out
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    meta = yaml.safe_load((world / "dataset.yaml").read_text())
    names = list(meta["sequences"])
    for n in names:
        (out / n).symlink_to(world / n)
    (out / "memo").mkdir()
    shutil.copy(world / names[0] / "index.csv", out / "memo" / "index.csv")
    meta["sequences"]["memo"] = {"split": "val", "frames": meta["sequences"][names[0]]["frames"]}
    meta["sequences"][names[1]]["split"] = "test"
    (out / "dataset.yaml").write_text(yaml.safe_dump(meta))
    return out


def shared_store_uri(factory: pytest.TempPathFactory) -> str:
    """One SQLite tracking store per test session: creating its schema runs MLflow's migrations (seconds)."""
    folder = factory.getbasetemp() / "i2ploc-mlruns"
    folder.mkdir(exist_ok=True)
    return f"sqlite:///{folder / 'mlflow.db'}"
