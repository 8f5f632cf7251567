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

import itertools
import sys
from collections.abc import Sequence

import typer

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

app = typer.Typer(
    name="i2ploc",
    no_args_is_help=False,  # the callback prints the help instead (no_args_is_help raises a usage error)
    invoke_without_command=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # Plain help (click's layout): flags without a "<bool>" type column, no boxes padded to the
    # terminal's width, the same text whether or not stdout is a terminal.
    rich_markup_mode=None,
)
app.callback()(common.global_options)
app.add_typer(model_cli.app, name="model")
app.command("train")(train_cli.train)
app.command("eval")(evaluate_cli.evaluate)
app.add_typer(data_cli.app, name="data")
app.add_typer(study_cli.app, name="study")
app.command("report")(report_cli.report)
app.command("demo")(demo_cli.demo)
app.add_typer(runs_cli.app, name="runs")
app.add_typer(tune_cli.app, name="tune")
app.command("ui")(ui_cli.ui)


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
        code = app(args=list(argv), prog_name="i2ploc", standalone_mode=False)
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
