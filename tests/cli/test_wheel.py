"""The built wheel, installed in a fresh venv and run from an empty folder (issue 22 item 10).

`pip wheel --no-deps .` must ship the built-in studies beside the packages (orchestrator/, models/,
studies/), so `i2ploc study list` and `i2ploc study show demo` work outside a checkout; a project's
own ./studies keeps priority. No network: the wheel is built without build isolation (the
project's venv has setuptools), the fresh venv gets the dependencies through a .pth file naming
the project venv's site-packages, and the wheel is installed with --no-deps --no-index.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = sorted(p.name for p in (ROOT / "studies").glob("*.yaml"))


def _run(*cmd: str | Path, cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Built from a copy of the sources: an in-tree build would leave build/ in the checkout.
    src = tmp_path_factory.mktemp("wheel-src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in ("orchestrator", "models", "studies"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    out = tmp_path_factory.mktemp("wheel")
    res = _run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
               "-w", out, ".", cwd=src)
    assert res.returncode == 0, res.stderr
    (whl,) = out.glob("i2ploc-*.whl")
    return whl


@pytest.fixture(scope="module")
def fresh_i2ploc(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    venv = tmp_path_factory.mktemp("fresh") / "venv"
    res = _run(sys.executable, "-m", "venv", "--without-pip", venv, cwd=venv.parent)
    assert res.returncode == 0, res.stderr
    python = venv / "bin" / "python"
    site = Path(_run(python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])",
                     cwd=venv.parent).stdout.strip())
    # The dependencies (torch, mlflow, ...) from the project venv, after the fresh venv's own packages.
    # Only a path: the project venv's own .pth files (its editable install of i2ploc) are not run.
    (site / "project-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    res = _run(sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", "-q", wheel,
               cwd=venv.parent)
    assert res.returncode == 0, res.stderr
    return venv / "bin" / "i2ploc"


@pytest.mark.slow
def test_wheel_holds_the_packages_and_the_builtin_studies(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    assert sorted(n.removeprefix("studies/") for n in names if n.startswith("studies/")) == SHIPPED
    assert "orchestrator/cli/main.py" in names and "models/i2ploc.py" in names


def _env(folder: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return {**env, "MLFLOW_TRACKING_URI": f"sqlite:///{folder / 'mlruns' / 'mlflow.db'}", "COLUMNS": "200"}


@pytest.mark.slow
def test_installed_wheel_lists_and_shows_the_builtin_studies_from_an_empty_folder(fresh_i2ploc: Path,
                                                                                  tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    where = _run(fresh_i2ploc.parent / "python", "-c", "import orchestrator; print(orchestrator.__file__)", cwd=empty)
    assert str(fresh_i2ploc.parents[1]) in where.stdout, where  # the wheel's code, not the checkout's
    res = _run(fresh_i2ploc, "study", "list", cwd=empty, env=_env(empty))
    assert res.returncode == 0, res.stderr
    for name in SHIPPED:
        assert Path(name).stem in res.stdout, (name, res.stdout)
    res = _run(fresh_i2ploc, "study", "show", "demo", cwd=empty, env=_env(empty))
    assert res.returncode == 0, res.stderr
    assert "Attn+Euc+Hyp" in res.stdout and "site-packages" in " ".join(res.stdout.split())
    assert sorted(p.name for p in empty.iterdir()) == []  # listing and showing wrote nothing


@pytest.mark.slow
def test_a_projects_own_studies_keep_priority_over_the_shipped_ones(fresh_i2ploc: Path, tmp_path: Path) -> None:
    project = tmp_path / "proj"
    (project / "studies").mkdir(parents=True)
    (project / "studies" / "demo.yaml").write_text(
        "name: demo\ndescription: my own demo\nseeds: [0]\nrows: {only: {}}\n")
    res = _run(fresh_i2ploc, "study", "show", "demo", cwd=project, env=_env(project))
    assert res.returncode == 0, res.stderr
    text = " ".join(res.stdout.split())
    assert "my own demo" in text and "only" in text and "Attn+Euc+Hyp" not in text
