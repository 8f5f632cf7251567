"""Fixtures of the subprocess CLI tests (the helpers are in tests/cli_helpers.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_helpers import ENTRY_POINT, make_prepared


@pytest.fixture(scope="session", autouse=True)
def _entry_point_installed() -> None:
    assert ENTRY_POINT.is_file(), f"{ENTRY_POINT} missing: install the project (`pip install -e .`)"


@pytest.fixture
def project(tmp_path: Path) -> Path:
    """An empty project folder (the working directory of the command)."""
    (tmp_path / "proj").mkdir()
    return tmp_path / "proj"


@pytest.fixture(scope="session")
def prepared(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One tiny prepared dataset for the whole session (read only: copy it before breaking it)."""
    return make_prepared(tmp_path_factory.mktemp("cli-data") / "tiny")
