"""Shared fixtures. Real services only: a PostgreSQL cluster started in a temp dir on loopback."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
KITTI360_SAMPLE = SHARED / "data" / "kitti360-sample"
PARITY = REPO / "tests" / "data"  # the released code's loss values, copied from shared/data/parity

PG_BIN_DIRS = ("/usr/lib/postgresql/15/bin", "/usr/lib/postgresql/16/bin", "/usr/lib/postgresql/17/bin")


def _pg_bin(name: str) -> str | None:
    for d in PG_BIN_DIRS:
        p = Path(d) / name
        if p.exists():
            return str(p)
    return shutil.which(name)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    """A PostgreSQL server URL: the one `.ci/run` started (I2PLOC_TEST_POSTGRES_URL), else one of our own.

    Our own is initdb'd in a temp dir, listens on 127.0.0.1 only and is stopped at session end.
    """
    url = os.environ.get("I2PLOC_TEST_POSTGRES_URL")
    if url:
        yield url
        return
    initdb, pg_ctl = _pg_bin("initdb"), _pg_bin("pg_ctl")
    if not initdb or not pg_ctl:
        pytest.skip("PostgreSQL server binaries (initdb, pg_ctl) not found; install postgresql-15")
    run_as: list[str] = []
    owner: str | None = None
    if os.geteuid() == 0:  # initdb refuses to run as root: use an unprivileged account
        for user in ("postgres", "nobody"):
            if subprocess.run(["id", user], capture_output=True).returncode == 0:
                run_as, owner = ["runuser", "-u", user, "--"], user
                break
    # Not under pytest's temp dir: as root that dir is private (0700) and the server's account
    # could not enter it.
    base = Path(tempfile.mkdtemp(prefix="i2ploc-pg-"))
    datadir, sockdir = base / "data", base / "sock"
    sockdir.mkdir()
    if owner:
        shutil.chown(base, user=owner)
        shutil.chown(sockdir, user=owner)
    subprocess.run([*run_as, initdb, "-D", str(datadir), "-U", "i2ploc", "--auth=trust", "-E", "UTF8"],
                   check=True, capture_output=True)
    port = _free_port()
    opts = f"-c listen_addresses=127.0.0.1 -c port={port} -c unix_socket_directories={sockdir} -c max_connections=200"
    subprocess.run([*run_as, pg_ctl, "-D", str(datadir), "-o", opts, "-l", str(base / "log"), "-w", "start"],
                   check=True, capture_output=True)
    try:
        createdb = _pg_bin("createdb")
        for _ in range(50):
            r = subprocess.run([*run_as, createdb, "-h", "127.0.0.1", "-p", str(port), "-U", "i2ploc", "i2ploc_test"],
                               capture_output=True)
            if r.returncode == 0:
                break
            time.sleep(0.2)
        yield f"postgresql://i2ploc@127.0.0.1:{port}/i2ploc_test"
    finally:
        subprocess.run([*run_as, pg_ctl, "-D", str(datadir), "-m", "immediate", "stop"], capture_output=True)
        shutil.rmtree(base, ignore_errors=True)


@pytest.fixture
def kitti360_sample() -> Path:
    if not KITTI360_SAMPLE.is_dir():
        pytest.skip(f"real KITTI-360 sample not found at {KITTI360_SAMPLE} (it lives beside the repo in shared/)")
    return KITTI360_SAMPLE


@pytest.fixture
def parity_data() -> Path:
    # Part of the suite (tests/data/README.md): a missing file is a failure, not a skip.
    path = PARITY / "relation_losses.npz"
    assert path.is_file(), f"parity vectors missing at {path}"
    return path
