"""`i2ploc`: the entry point. Commands parse, call a library function, render.

Errors users can cause (orchestrator.errors.UserError) are printed here once, on one line,
with exit code 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys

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
    help="Run, track, tune and report ablation studies of SaliencyI2PLoc (image -> LiDAR localization).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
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


def main() -> None:
    try:
        app(standalone_mode=False)
    except UserError as err:
        common.print_error(str(err))
        sys.exit(2)
    except common.CLICK_USAGE_ERRORS as err:
        err.show()
        sys.exit(2)
    except common.CLICK_ABORT:
        common.print_error("aborted")
        sys.exit(130)
    except SystemExit:
        raise
    except KeyboardInterrupt:
        common.print_error("interrupted")
        sys.exit(130)


if __name__ == "__main__":
    main()
