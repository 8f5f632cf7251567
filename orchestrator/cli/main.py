"""`i2ploc`: the entry point. Commands parse, call a library function, render.

Errors users can cause (orchestrator.errors.UserError) are printed here once, on one line,
with exit code 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys

import typer

from orchestrator.cli import common
from orchestrator.cli import model as model_cli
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
