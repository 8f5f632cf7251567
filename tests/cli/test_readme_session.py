"""README "A first session" runs top to bottom as written (issue 22 item 11).

The block is parsed from README.md. A fast test checks that its commands parse and that its paths
agree (the folder `data synth` writes is the one every later command and the demo study read);
a slow one runs it as a script through the installed `i2ploc` in a fresh project folder, at tiny
sizes: smaller worlds, one epoch (`--set train.epochs=1` on every command that takes --set, so
`report` and `tune best` read the runs `study run` and `tune run` made), two trials.
"""

from __future__ import annotations

import os
import shlex
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest
from cli_helpers import ENTRY_POINT

from orchestrator.cli import main as cli_main

ROOT = Path(__file__).resolve().parents[2]
PROGRAM = ".venv/bin/i2ploc"


def first_session() -> list[list[str]]:
    """The i2ploc command lines of README's "A first session" block (comments dropped), as argv."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## A first session", 1)[1].split("\n## ", 1)[0]
    block = section.split("```", 2)[1]
    out = []
    for line in block.splitlines():
        line = line.split("  #", 1)[0].strip()
        if line.startswith(PROGRAM):
            out.append(shlex.split(line)[1:])
    return out


def _option(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


def test_first_session_commands_parse_and_agree_on_their_paths() -> None:
    commands = first_session()
    assert len(commands) >= 10, commands
    root = cli_main.command()
    for argv in commands:  # each line parses as `i2ploc` would (options, values, choices)
        ctx = root.make_context("i2ploc", list(argv), resilient_parsing=False)
        cmd, args = root, list(ctx._protected_args) + list(ctx.args)
        while hasattr(cmd, "commands") and args:
            name, args = args[0], args[1:]
            cmd = cmd.commands[name]  # type: ignore[attr-defined]
            ctx = cmd.make_context(name, args, parent=ctx)
            args = list(getattr(ctx, "_protected_args", [])) + list(ctx.args) if hasattr(cmd, "commands") else []
    synth = [a for a in commands if a[:2] == ["data", "synth"]]
    assert len(synth) == 1
    written = _option(synth[0], "--out")
    read = [_option(a, "--data") for a in commands if "--data" in a]
    read += [a[2] for a in commands if a[:2] in (["data", "check"], ["data", "inspect"])]
    assert read and all(Path(r) == Path(written) for r in read), (written, read)
    from orchestrator import study as st

    studies = {a[2] for a in commands if a[0] in ("study", "tune") and len(a) > 2} | {
        a[1] for a in commands if a[0] == "report"}
    for name in studies:
        s = st.load_study(ROOT / "studies" / f"{name}.yaml")
        assert {Path(r.config.data.path) for r in s.runs} == {Path(written)}, (name, written)


def test_a_missing_data_folder_is_named_with_the_command_that_makes_it(tmp_path: Path) -> None:
    from cli_helpers import run_i2ploc

    (tmp_path / "studies").mkdir()
    shutil.copy2(ROOT / "studies" / "demo.yaml", tmp_path / "studies" / "demo.yaml")
    res = run_i2ploc("study", "plan", "demo", cwd=tmp_path)
    assert res.code == 0, res.stderr
    assert "data.path 'data/demo'" in res.stderr and "`i2ploc data synth --out data/demo`" in res.stderr
    assert not (tmp_path / "mlruns").exists()  # the plan read nothing into being
    res = run_i2ploc("study", "run", "demo", cwd=tmp_path)
    assert res.code == 2 and "`i2ploc data synth --out data/demo`" in res.stderr, res.stderr


TINY_WORLD = ["--sequences", "4", "--eval-sequences", "1", "--frames", "12", "--eval-frames", "40"]
TAKES_SET = (["train"], ["study", "plan"], ["study", "run"], ["report"], ["tune", "run"], ["tune", "best"])


def tiny(argv: list[str]) -> list[str]:
    """The README's command at tiny sizes (the same command, extra options only)."""
    out = list(argv)
    if out[:2] == ["data", "synth"]:
        out += TINY_WORLD
    if any(out[:len(p)] == p for p in TAKES_SET):
        out += ["--set", "train.epochs=1"]
    if out[:2] == ["tune", "run"]:
        out[out.index("--n-trials") + 1] = "2"
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_first_session_runs_top_to_bottom(tmp_path: Path) -> None:
    project = tmp_path / "proj"
    project.mkdir()
    shutil.copytree(ROOT / "studies", project / "studies")  # `tune best --write-row` edits the copy
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{project / 'mlruns' / 'mlflow.db'}",
           "OMP_NUM_THREADS": "1", "COLUMNS": "200"}
    for argv in map(tiny, first_session()):
        if argv[0] == "ui":  # a server: it must come up, print its addresses and stop on SIGTERM
            port = _free_port()
            proc = subprocess.Popen([str(ENTRY_POINT), *argv, "--port", str(port)], cwd=project, env=env,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                    start_new_session=True)
            out, t0 = "", time.time()
            assert proc.stdout is not None
            while "Ctrl-C" not in out and time.time() - t0 < 180:
                line = proc.stdout.readline()
                if not line:
                    break
                out += line
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=60) == 0 and f"127.0.0.1:{port}" in out, out
            continue
        res = subprocess.run([str(ENTRY_POINT), *argv], cwd=project, env=env, capture_output=True, text=True,
                             timeout=900, stdin=subprocess.DEVNULL)
        assert res.returncode == 0, (argv, res.stderr[-3000:])
        if argv[:2] == ["data", "synth"]:  # stamped with the world's parameters (what `i2ploc demo` compares)
            assert (project / argv[argv.index("--out") + 1] / "demo-world.json").is_file()
        if argv[:2] == ["study", "run"]:
            assert "6/6 runs finished" in res.stdout, res.stdout
        if argv[0] == "report":
            assert "Attn+Euc+Hyp" in res.stdout
    assert "tuned" in (project / "studies" / "demo.yaml").read_text()  # tune best --write-row wrote its row


def test_data_synth_defaults_stamp_the_demo_world() -> None:
    """`data synth --out data/demo` with its defaults makes the world `i2ploc demo` would, and stamps it
    so: a later `i2ploc demo` reuses the README's folder instead of refusing it as another world."""
    from orchestrator.cli import data as data_cli
    from orchestrator.cli.common import world_stamp
    from orchestrator.cli.demo import _world_stamp
    from orchestrator.data.layout import WorldLayout

    params = {p.name: p.default for p in cli_main.command().commands["data"].commands["synth"].params}
    layout = WorldLayout(sequences=params["sequences"], frames=params["frames"], eval_frames=params["eval_frames"],
                         eval_sequences=params["eval_sequences"], train_spacing=params["train_spacing"])
    stamp = world_stamp(preset=str(params["preset"].value), seed=params["seed"], layout=layout.synth_kwargs(),
                        panorama=str(params["panorama"].value))
    assert stamp == _world_stamp()
    assert data_cli.WORLD_STAMP == "demo-world.json"  # the name the first demo version wrote
