"""A real Slurm for the tests: the one `.ci/run` started (I2PLOC_TEST_SLURM_CONF), else our own,
started with scripts/slurm-local.sh in a temp folder on free ports and stopped at session end.

Skipped (with the reason) only where Slurm cannot run here and this is not CI; in CI (CI=true) a
missing Slurm is a failure: the slurm-marked tests are the only check of `study submit` on a real
scheduler.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SLURM_LOCAL = REPO / "scripts" / "slurm-local.sh"
DAEMONS = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "scontrol", "scancel", "sinfo")


def _in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def _unavailable(reason: str) -> None:
    if _in_ci():
        pytest.fail(f"CI=true but no Slurm: {reason} (.ci/run starts one with scripts/slurm-local.sh)")
    pytest.skip(f"no Slurm here: {reason}; run scripts/slurm-local.sh start and export "
                "I2PLOC_TEST_SLURM_CONF=<its SLURM_CONF>, or install slurm-wlm munge and run as root")


def _which(name: str) -> str | None:
    return shutil.which(name) or next((str(p) for d in ("/usr/sbin", "/sbin") if (p := Path(d) / name).is_file()),
                                      None)


def _free_port_pair() -> int:
    """A port p with p and p + 1 free on loopback (slurmctld, slurmd)."""
    for _ in range(50):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port >= 65535:
            continue
        try:
            with socket.socket() as s:
                s.bind(("127.0.0.1", port + 1))
            return port
        except OSError:
            continue
    raise RuntimeError("no two consecutive free ports")


@pytest.fixture(scope="session")
def slurm_conf() -> Iterator[Path]:
    """The SLURM_CONF of a running single-node Slurm whose node is idle."""
    given = os.environ.get("I2PLOC_TEST_SLURM_CONF")
    if given:
        assert Path(given).is_file(), f"I2PLOC_TEST_SLURM_CONF={given}: no such file"
        yield Path(given)
        return
    missing = [d for d in DAEMONS if _which(d) is None]
    if missing:
        _unavailable(f"{', '.join(missing)} not installed (apt-get install -y slurm-wlm munge)")
    if os.geteuid() != 0:
        _unavailable("slurmd must run as root to start jobs")
    base = Path(tempfile.mkdtemp(prefix="i2ploc-slurm-"))
    env = {**os.environ, "I2PLOC_SLURM_DIR": str(base), "I2PLOC_SLURM_PORT": str(_free_port_pair()),
           "PATH": os.environ.get("PATH", "") + ":/usr/sbin:/sbin"}
    started = subprocess.run(["bash", str(SLURM_LOCAL), "start"], env=env, capture_output=True, text=True,
                             timeout=180)
    try:
        # installed but not starting is a real failure, not a skip
        assert started.returncode == 0, f"slurm-local.sh start failed:\n{started.stdout}\n{started.stderr}"
        conf = base / "etc" / "slurm.conf"
        assert f"export SLURM_CONF={conf}" in started.stdout, started.stdout
        yield conf
    finally:
        subprocess.run(["bash", str(SLURM_LOCAL), "stop"], env=env, capture_output=True, timeout=120)
        shutil.rmtree(base, ignore_errors=True)


@pytest.fixture
def slurm_env(slurm_conf: Path) -> dict[str, str]:
    """What a command needs to talk to that Slurm."""
    return {"SLURM_CONF": str(slurm_conf)}
