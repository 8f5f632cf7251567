"""Running the real `i2ploc` entry point in-process from tests."""

from __future__ import annotations

import pytest


def run_cli(monkeypatch: pytest.MonkeyPatch, *args: str) -> int:
    """The real entry point (its UserError -> exit 2 handling included), in-process."""
    from orchestrator.cli.main import main

    monkeypatch.setattr("sys.argv", ["i2ploc", *args])
    try:
        main()
    except SystemExit as stop:
        return int(stop.code or 0)
    return 0
