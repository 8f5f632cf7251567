"""The CLI boundary through the installed entry point: usage errors, exit codes, --version, imports."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from importlib.metadata import version
from pathlib import Path

import pytest
from cli_helpers import ENTRY_POINT, assert_one_error_line, run_i2ploc

# (argv, the text the one error line must contain): each is a usage error -> exit 2.
USAGE_ERRORS = [
    (["train", "--nonexistent-flag"], "No such option: --nonexistent-flag"),
    (["bogus"], "No such command 'bogus'"),
    (["study", "plan"], "Missing argument"),
    (["report"], "Missing argument"),
    (["eval", "--split", "foo"], "'foo' is not one of 'val', 'test'"),
    (["report", "demo", "--format", "docx"], "'docx' is not one of"),
    (["runs", "compare", "x", "--kind", "nope"], "'nope' is not one of"),
    (["model", "summary", "--set"], "'--set' requires an argument"),
    (["data", "synth", "--out", "x", "--sequences", "0"], "--sequences"),
    (["data", "synth", "--out", "x", "--panorama", "fisheye"], "'fisheye' is not one of"),
    (["tune", "demo"], "No such command 'demo'"),  # the search is `tune run NAME`
    (["study", "run", "demo", "-d", "0"], "No such option: -d"),  # -d is --data; devices are -D
    (["ui", "--port", "notaport"], "Invalid value for '--port'"),
]


@pytest.mark.parametrize(("argv", "needle"), USAGE_ERRORS, ids=[" ".join(a) for a, _ in USAGE_ERRORS])
def test_usage_errors_are_one_line_and_exit_2(argv: list[str], needle: str, project: Path) -> None:
    res = run_i2ploc(*argv, cwd=project)
    line = assert_one_error_line(res, code=2, needle=needle)
    assert "--help" in line  # the hint where the usage is explained
    assert not (project / "mlruns").exists()  # nothing written


def test_user_error_exits_2(project: Path) -> None:
    res = run_i2ploc("train", "--set", "train.epoch=3", cwd=project)
    assert_one_error_line(res, code=2, needle="'train.epoch'")


def test_version_prints_the_installed_version(project: Path) -> None:
    res = run_i2ploc("--version", cwd=project)
    assert res.code == 0 and res.stdout.strip() == f"i2ploc {version('i2ploc')}" and res.stderr == ""


def test_bare_group_prints_its_help(project: Path) -> None:
    res = run_i2ploc("study", cwd=project)
    assert res.code == 0 and "Usage: i2ploc study" in res.stdout and "plan" in res.stdout


def test_help_has_no_stray_bool_metavar(project: Path) -> None:
    res = run_i2ploc("--help", cwd=project)
    assert res.code == 0 and "--verbose" in res.stdout and "<bool>" not in res.stdout


def _with_extra_command(body: str) -> list[str]:
    """A python -c program: the real app plus one command with `body`, run through the real main()."""
    code = textwrap.dedent(f"""
        import sys, typer
        from orchestrator.cli import main as m
        @m.app.command("probe")
        def probe() -> None:
            {body}
        sys.argv = ["i2ploc", "probe"]
        m.main()
    """)
    return [sys.executable, "-c", code]


@pytest.mark.parametrize(("body", "code", "needle"), [
    ("raise typer.Exit(code=1)", 1, None),
    ("raise typer.Exit(code=3)", 3, None),
    ("raise KeyboardInterrupt", 130, "error: interrupted"),
    ("from orchestrator.errors import DataError; raise DataError('x.csv: line 3: bad')", 2, "error: x.csv: line 3"),
])
def test_the_app_return_code_is_the_process_exit_code(body: str, code: int, needle: str | None,
                                                      project: Path) -> None:
    proc = subprocess.run(_with_extra_command(body), cwd=project, capture_output=True, text=True, timeout=60)
    assert proc.returncode == code, proc.stderr
    assert "Traceback" not in proc.stderr
    if needle:
        assert proc.stderr.strip().splitlines() == [proc.stderr.strip()] and proc.stderr.startswith(needle)


HEAVY = ("torch", "timm", "torchvision", "mlflow", "optuna", "open3d", "matplotlib", "pandas", "scipy", "cv2")


def test_importing_the_cli_imports_nothing_heavy() -> None:
    code = f"import sys, orchestrator.cli.main; print([m for m in {HEAVY!r} if m in sys.modules])"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert proc.stdout.strip() == "[]"


def test_every_help_answers_without_heavy_imports() -> None:
    # Every group and command: --help exits 0 and still imports none of HEAVY (the commands import
    # what they need only when they run).
    code = textwrap.dedent(f"""
        import contextlib, io, sys
        import typer
        from orchestrator.cli.main import app, run
        paths = [[]]
        group = typer.main.get_group(app)
        def walk(cmd, prefix):
            for name, sub in getattr(cmd, "commands", {{}}).items():
                paths.append(prefix + [name])
                walk(sub, prefix + [name])
        walk(group, [])
        bad = []
        for p in paths:
            with contextlib.redirect_stdout(io.StringIO()) as out:
                code = run([*p, "--help"])
            if code != 0 or "Usage: i2ploc" not in out.getvalue():
                bad.append((p, code))
        print(len(paths), bad, [m for m in {HEAVY!r} if m in sys.modules])
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    count, rest = proc.stdout.split(" ", 1)
    assert int(count) >= 20 and rest.strip() == "[] []", proc.stdout


def test_entry_point_is_the_installed_script() -> None:
    assert ENTRY_POINT.read_text().count("orchestrator.cli.main") == 1


def test_cli_choices_match_the_library() -> None:
    from orchestrator.cli.common import Preset
    from orchestrator.cli.report import ReportFormat
    from orchestrator.config import PRESETS

    assert {p.value for p in Preset} == set(PRESETS)
    from orchestrator import report as rp

    assert {f.value for f in ReportFormat} == set(rp.FORMATS)


def test_demo_refuses_a_data_demo_of_another_demo_world(project: Path) -> None:
    # A data/demo left by an earlier version of the demo (no stamp, or another one) is not reused.
    demo = project / "data" / "demo"
    demo.mkdir(parents=True)
    (demo / "dataset.yaml").write_text("format: i2ploc-prepared/1\n")
    before = sorted(p.name for p in demo.iterdir())
    assert_one_error_line(run_i2ploc("demo", cwd=project), code=2, needle="holds another demo world")
    (demo / "demo-world.json").write_text('{"sequences": 10}')
    assert_one_error_line(run_i2ploc("demo", cwd=project), code=2, needle="demo-world.json differs")
    assert sorted(p.name for p in demo.iterdir()) == before + ["demo-world.json"]  # nothing deleted or written
