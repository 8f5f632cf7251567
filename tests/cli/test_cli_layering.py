"""Command modules import library code only (issue 22 item 16): what several commands share lives
below them (orchestrator/cli/common.py, orchestrator/preflight.py), so no command module imports
another one, at import time or inside a function. main.py composes them and is the exception."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

CLI = Path(__file__).resolve().parents[2] / "orchestrator" / "cli"
SHARED = {"common", "live", "main", "__init__"}  # not commands: the shared helpers and the entry point
COMMANDS = sorted(p.stem for p in CLI.glob("*.py") if p.stem not in SHARED)


def cli_imports(path: Path) -> set[str]:
    """The orchestrator.cli modules `path` imports anywhere in it (module level or in a function)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
        else:
            continue
        found.update(n.split(".")[2] for n in names if n.startswith("orchestrator.cli.") and len(n.split(".")) > 2)
    return found


@pytest.mark.parametrize("module", COMMANDS)
def test_a_command_module_imports_no_other_command_module(module: str) -> None:
    others = cli_imports(CLI / f"{module}.py") & set(COMMANDS)
    assert not others, f"orchestrator/cli/{module}.py imports the command module(s) {sorted(others)}"


def test_the_check_sees_a_lazy_import_of_a_command_module(tmp_path: Path) -> None:
    path = tmp_path / "x.py"
    path.write_text("def f():\n    from orchestrator.cli.study import launch\n    from orchestrator.cli import common\n")
    assert cli_imports(path) == {"study", "common"}
