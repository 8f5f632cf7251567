"""`i2ploc`: the entry point. Commands parse, call a library function, render.

Exit codes (the process's, from `main`):
- 0 success; 1 a run that failed (the command printed one line naming it and the cause);
- 2 a usage error (unknown option or command, missing argument, bad choice) or a `UserError`
  (bad config value, missing file, wrong URL): one line on stderr, no traceback;
- 130 interrupted (Ctrl-C), with the command that resumes.
Anything else is a bug and keeps its traceback.

Command modules import nothing heavy (torch, mlflow, optuna, ...) at import time: each command
imports what it needs when it runs, so `i2ploc --help` answers at once.
"""

from __future__ import annotations

import functools
import itertools
import sys
from collections.abc import Iterator, Sequence
from typing import Any

import typer
import typer.main
from typer._click.core import Command

from orchestrator.cli import common
from orchestrator.cli import data as data_cli
from orchestrator.cli import demo as demo_cli
from orchestrator.cli import evaluate as evaluate_cli
from orchestrator.cli import model as model_cli
from orchestrator.cli import report as report_cli
from orchestrator.cli import runs as runs_cli
from orchestrator.cli import study as study_cli
from orchestrator.cli import train as train_cli
from orchestrator.cli import tune as tune_cli
from orchestrator.cli import ui as ui_cli
from orchestrator.errors import UserError

HELP_WIDTH = 120  # help pages use the terminal's width up to this (click's own cap is 80)

app = typer.Typer(
    name="i2ploc",
    no_args_is_help=False,  # the callback prints the help instead (no_args_is_help raises a usage error)
    invoke_without_command=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # Plain help (click's layout): flags without a "<bool>" type column, no boxes padded to the
    # terminal's width, the same text whether or not stdout is a terminal.
    rich_markup_mode=None,
    context_settings={"max_content_width": HELP_WIDTH},
)
app.callback()(common.global_options)
# In the order of a first session (README "A first session"); `i2ploc --help` lists them so.
app.command("demo", short_help="Everything at once: synthetic data, the demo study, its report.")(demo_cli.demo)
app.add_typer(data_cli.app, name="data", short_help="Generate, prepare, check and inspect datasets.")
app.add_typer(model_cli.app, name="model", short_help="Parameter counts, tokens and descriptor sizes of a preset.")
app.command("train", short_help="Train one run, tracked in MLflow (or continue one with --resume).")(train_cli.train)
app.command("eval", short_help="Evaluate a checkpoint on a split and log an evaluation run.")(evaluate_cli.evaluate)
app.add_typer(study_cli.app, name="study", short_help="Ablation studies: list, show, plan, run, work (and submit).")
app.command("report", short_help="A study's paper-style table: mean ± std over seeds, intervals, Δ and p vs the "
            "baseline.")(report_cli.report)
app.add_typer(tune_cli.app, name="tune", short_help="Search a study's tune block with Optuna; its best as a row.")
app.add_typer(runs_cli.app, name="runs", short_help="Compare the runs of a study side by side in the terminal.")
app.command("ui", short_help="MLflow UI and optuna-dashboard on 127.0.0.1 (Ctrl-C stops both).")(ui_cli.ui)

# An example for every command that takes arguments (shown under its --help; a test parses each).
EXAMPLES: dict[str, tuple[str, ...]] = {
    "i2ploc": ("i2ploc demo", "i2ploc -v study run demo --workers 2", "i2ploc --system-metrics train --data data/demo"),
    "i2ploc demo": ("i2ploc demo", "i2ploc demo --workers 2 --set train.epochs=2"),
    "i2ploc data synth": ("i2ploc data synth --out data/demo",
                          "i2ploc data synth --out data/small --preset small --sequences 8 --seed 1"),
    "i2ploc data check": ("i2ploc data check data/demo",),
    "i2ploc data inspect": ("i2ploc data inspect data/demo --out preview.png",
                            "i2ploc data inspect data/demo --sequence test_00 --frame 12 --out frame.png"),
    "i2ploc data prepare kitti360": ("i2ploc data prepare kitti360 --root ~/datasets/KITTI-360 --out data/kitti360",
                                     "i2ploc data prepare kitti360 --root ~/datasets/KITTI-360 --out data/k360-small "
                                     "--split 2013_05_28_drive_0000_sync=train --height 128"),
    "i2ploc data prepare kitti": ("i2ploc data prepare kitti --root ~/datasets/kitti-odometry --out data/kitti",),
    "i2ploc model summary": ("i2ploc model summary --preset paper",
                             "i2ploc model summary --set model.family=ae_spherical --json"),
    "i2ploc train": ("i2ploc train --preset tiny --data data/demo",
                     "i2ploc train --data data/demo --set train.epochs=2 --set loss.euc_weight=0.5",
                     "i2ploc train --resume RUN_ID"),
    "i2ploc eval": ("i2ploc eval --run-id RUN_ID --split test",
                    "i2ploc eval --checkpoint outputs/runs/NAME/best.pt --data data/demo --set eval.positive_radius=10"),
    "i2ploc study show": ("i2ploc study show demo", "i2ploc study show demo --set train.epochs=2"),
    "i2ploc study plan": ("i2ploc study plan demo", "i2ploc study plan demo --workers 2 --set train.epochs=2"),
    "i2ploc study run": ("i2ploc study run demo --workers 2", "i2ploc study run demo --set train.epochs=2",
                         "i2ploc study run paper-modules --devices 0,1 --storage postgresql://user@db-host/i2ploc"),
    "i2ploc study work": ("i2ploc study work paper-modules --storage postgresql://user@db-host/i2ploc --devices 0",),
    "i2ploc study submit": ("i2ploc study submit paper-modules --storage postgresql://user@db-host/i2ploc "
                            "--workers 8 --dry-run",),
    "i2ploc report": ("i2ploc report demo", "i2ploc report demo --format md --out demo.md",
                      "i2ploc report demo --metric val/recall@1 --by sequence"),
    "i2ploc tune run": ("i2ploc tune run demo --n-trials 8", "i2ploc tune run demo --n-trials 8 --workers 2 "
                        "--set train.epochs=3"),
    "i2ploc tune best": ("i2ploc tune best demo", "i2ploc tune best demo --write-row tuned"),
    "i2ploc runs compare": ("i2ploc runs compare demo", "i2ploc runs compare demo --rows none --rows Attn "
                            "--metric 'test/recall@*'"),
    "i2ploc ui": ("i2ploc ui", "i2ploc ui --port 5050 --study demo"),
}

# What a value looks like, for options whose type alone would say `<str>` or `<list[str]>`
# (by the option's Python name); the rest by type below.
METAVARS = {
    "set_": "KEY=VALUE", "data": "DIR", "root": "DIR", "run_dir": "DIR", "runs_dir": "DIR", "resume": "RUN_ID",
    "run_id": "RUN_ID", "checkpoint": "FILE", "experiment": "NAME", "storage": "URL", "devices": "cpu|0,1,...",
    "metric": "SPLIT/METRIC", "row": "ROW", "rows": "ROW", "write_row": "ROW", "study": "NAME", "port": "PORT",
    "split": "SEQUENCE=SPLIT", "sequence": "NAME", "frame": "N", "partition": "NAME", "time_limit": "HH:MM:SS",
    "sbatch_arg": "OPTION", "run_fn": "MODULE:FUNCTION",
}
_TYPE_METAVARS = {"int": "N", "float": "X", "str": "TEXT", "Path": "PATH"}


def _metavar(param: Any) -> str | None:
    """A metavar for a typer parameter that has none; None keeps typer's (a flag, a list of choices)."""
    desc = getattr(param, "type_descriptor", None)
    if getattr(param, "is_flag", False) or desc is None:
        return None
    if desc.is_choice:  # typer shows <a|b|c>; a repeatable choice the same, not <list[a|b|c]>
        values = [str(getattr(c, "value", c)) for c in desc.choices or ()]
        return f"<{'|'.join(values)}>" if desc.is_list else None
    if param.param_type_name == "argument":
        return (param.name or "value").upper()
    if param.name in METAVARS:
        return METAVARS[param.name]
    if desc.is_path:
        return "PATH"
    bare = param.bare_type().removeprefix("list[").removesuffix("]")
    return _TYPE_METAVARS.get(bare)


def _walk(cmd: Command, path: str) -> Iterator[tuple[str, Command]]:
    yield path, cmd
    for name, sub in getattr(cmd, "commands", {}).items():
        yield from _walk(sub, f"{path} {name}")


# `i2ploc --help` lists the commands in the order of a first session (typer would put the groups last).
WORKFLOW = ("demo", "data", "model", "train", "eval", "study", "report", "tune", "runs", "ui")


def _plain_help(root: Command) -> Command:
    """Every page of the tree: KEY=VALUE-style metavars, its examples, one-line summaries not cut short,
    the top-level commands in workflow order."""
    commands = root.commands  # type: ignore[attr-defined]
    root.commands = {**{n: commands[n] for n in WORKFLOW if n in commands}, **commands}  # type: ignore[attr-defined]
    for path, cmd in _walk(root, "i2ploc"):
        for param in cmd.params:
            if param.metavar is None:
                param.metavar = _metavar(param)
            if param.param_type_name == "argument":  # "NAME  Study name ...", not "NAME <str>  Study name ..."
                param.display_type_rich = lambda ctx: None  # type: ignore[method-assign]
        if path in EXAMPLES:
            # `\b`: click keeps the lines of this paragraph as they are (no re-wrapping)
            cmd.epilog = "Examples:\n\n\b\n" + "\n".join(f"  {line}" for line in EXAMPLES[path])
        if cmd.short_help is None and cmd.help:
            # The first paragraph in full (click would cut it at its first sentence or ~45 characters).
            cmd.short_help = " ".join(cmd.help.split("\n\n")[0].split())
    return root


@functools.cache
def command() -> Command:
    """The click command tree of `app`, as `i2ploc` runs it."""
    return _plain_help(typer.main.get_command(app))


def usage_line(err: typer.TyperException, *, argv: Sequence[str]) -> str:
    """One line: the problem, the usage of the command at fault and where its help is."""
    ctx = getattr(err, "ctx", None)  # click's usage errors carry the context they were raised in
    problem = err.format_message().replace("Value error, ", "").rstrip(".")
    if ctx is None:  # raised while parsing, before the command's context existed: the words before the options
        words = list(itertools.takewhile(lambda a: not a.startswith("-"), argv))
        return f"{problem} (see '{' '.join(['i2ploc', *words])} --help')"
    usage = " ".join(ctx.get_usage().split())  # "Usage: i2ploc train [OPTIONS]"
    return f"{problem} ({usage}; see '{ctx.command_path} --help')"


def run(argv: Sequence[str]) -> int:
    """Run the CLI on `argv` and return the process's exit code."""
    common.set_command_line(argv)
    try:
        # Not standalone: typer hands back the command's exit code and raises usage errors, which
        # are formatted here on one line. Typer's bundled click raises them as TyperException.
        code = command().main(args=list(argv), prog_name="i2ploc", standalone_mode=False)
    except UserError as err:
        common.print_error(str(err))
        return 2
    except typer.TyperException as err:
        common.print_error(usage_line(err, argv=argv))
        return 2
    except (KeyboardInterrupt, typer.Abort):
        common.print_error(common.interrupted_message())
        return 130
    if code == 130:  # typer turns a KeyboardInterrupt inside a command into exit code 130
        common.print_error(common.interrupted_message())
    return code if isinstance(code, int) else 0


def main() -> None:
    sys.exit(run(sys.argv[1:]))


if __name__ == "__main__":
    main()
