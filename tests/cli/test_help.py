"""Help pages as a user reads them (issue 22 item 12): an example on every command that takes
arguments (and each example parses), KEY=VALUE-style metavars instead of Python types, the full
one-line summary of every command at 120 columns, the top-level commands in workflow order."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
from cli_helpers import run_i2ploc

from orchestrator.cli import main as cli_main

PYTHON_TYPES = re.compile(r"<(str|int|float|bool|path|list\[[^>]*\]|int range|float range)>")


def _pages() -> list[tuple[str, object]]:
    return list(cli_main._walk(cli_main.command(), "i2ploc"))


def _takes_arguments(cmd: object) -> bool:
    return any(p.name != "help" for p in cmd.params)  # type: ignore[attr-defined]


def _help_text(path: str, *, columns: int, monkeypatch: pytest.MonkeyPatch) -> str:
    monkeypatch.setenv("COLUMNS", str(columns))
    root = cli_main.command()
    words = path.split()[1:]
    ctx = root.make_context("i2ploc", [], resilient_parsing=True)
    cmd = root
    for word in words:
        cmd = cmd.commands[word]  # type: ignore[attr-defined]
        ctx = cmd.make_context(word, [], parent=ctx, resilient_parsing=True)
    return cmd.get_help(ctx)


@pytest.mark.parametrize("path", [p for p, c in _pages() if _takes_arguments(c)])
def test_every_command_that_takes_arguments_shows_examples_that_parse(path: str) -> None:
    examples = cli_main.EXAMPLES.get(path)
    assert examples, f"{path}: no example in orchestrator/cli/main.py EXAMPLES"
    root = cli_main.command()
    for example in examples:
        argv = shlex.split(example)
        assert argv[0] == "i2ploc"
        # Parse it as `i2ploc` would (options, required values, choices), without running anything.
        ctx = root.make_context("i2ploc", argv[1:], resilient_parsing=False)
        cmd, args, reached = root, list(ctx._protected_args) + list(ctx.args), ["i2ploc"]
        while hasattr(cmd, "commands") and args:
            name, args = args[0], args[1:]
            cmd = cmd.commands[name]  # type: ignore[attr-defined]
            reached.append(name)
            ctx = cmd.make_context(name, args, parent=ctx)
            args = list(getattr(ctx, "_protected_args", [])) + list(ctx.args) if hasattr(cmd, "commands") else []
        # The example runs this very command (the top-level page shows examples of its commands).
        assert " ".join(reached) == path or path == "i2ploc", (example, path)


@pytest.mark.parametrize("path", [p for p, _ in _pages()])
def test_help_pages_show_value_shapes_not_python_types(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    text = _help_text(path, columns=120, monkeypatch=monkeypatch)
    assert not PYTHON_TYPES.findall(text), (path, PYTHON_TYPES.findall(text))
    if path in cli_main.EXAMPLES:
        assert "Examples:" in text and cli_main.EXAMPLES[path][0] in text


def test_set_option_reads_key_equals_value(project: Path) -> None:
    res = run_i2ploc("train", "--help", cwd=project, env={"COLUMNS": "120"})
    assert res.code == 0 and "-s, --set KEY=VALUE" in res.stdout and "<list[str]>" not in res.stdout
    assert "i2ploc train --preset tiny --data data/demo" in res.stdout  # its example


def _command_rows(text: str) -> list[str]:
    lines = text.split("Commands:\n", 1)[1].split("\n\n", 1)[0].splitlines()
    return [ln for ln in lines if ln.strip()]


@pytest.mark.parametrize("group", ["", "data", "data prepare", "model", "study", "tune", "runs"])
def test_command_lists_give_full_one_line_summaries_at_120_columns(group: str, project: Path) -> None:
    res = run_i2ploc(*group.split(), "--help", cwd=project, env={"COLUMNS": "120"})
    assert res.code == 0, res.stderr
    rows = _command_rows(res.stdout)
    node = cli_main.command()
    for word in group.split():
        node = node.commands[word]  # type: ignore[attr-defined]
    subs = {n: c for n, c in node.commands.items() if not c.hidden}  # type: ignore[attr-defined]
    assert len(rows) == len(subs), rows  # one line per command: nothing wrapped onto a second line
    for row, (name, cmd) in zip(rows, subs.items(), strict=True):
        assert row.split()[0] == name
        summary = row.split(None, 1)[1]
        assert summary == cmd.short_help and not summary.endswith("..."), (row, cmd.short_help)
        assert len(row) <= 120


def test_top_level_commands_in_workflow_order(project: Path) -> None:
    res = run_i2ploc("--help", cwd=project, env={"COLUMNS": "120"})
    names = [row.split()[0] for row in _command_rows(res.stdout)]
    assert names == list(cli_main.WORKFLOW)
