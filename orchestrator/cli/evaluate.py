"""`i2ploc eval`: evaluate a checkpoint on a split and log it as an evaluation run."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import typer

from orchestrator.cli.common import (
    DataOpt,
    DevicesOpt,
    QuietOpt,
    SetOpt,
    Split,
    metrics_table,
    print_error,
    quiet_logging,
)
from orchestrator.errors import UserError
from orchestrator.log import stdout_console

log = logging.getLogger(__name__)

RunIdOpt = Annotated[str | None, typer.Option("--run-id", help="MLflow id of the training run to evaluate.")]
CheckpointOpt = Annotated[Path | None, typer.Option("--checkpoint", help="A best.pt / last.pt checkpoint file.")]
SplitOpt = Annotated[Split, typer.Option("--split", help="The split to evaluate.")]


def evaluate(run_id: RunIdOpt = None, checkpoint: CheckpointOpt = None, data: DataOpt = None,
             split: SplitOpt = Split.test, devices: DevicesOpt = None, set_: SetOpt = None,
             quiet: QuietOpt = False) -> None:
    """Evaluate a checkpoint (Recall@N both directions, max F1, AP) and log an evaluation run.

    --set takes eval.* and data.* keys (e.g. eval.positive_radius=10); the checkpoint fixes the rest."""
    from orchestrator import preflight
    from orchestrator.config import parse_set_options

    quiet_logging(quiet)
    if (checkpoint is None) == (run_id is None):
        raise UserError("give exactly one of --run-id and --checkpoint")
    device = eval_device(devices)
    overrides = parse_set_options(set_ or [])
    fixed = [k for k in overrides if not k.startswith(("eval.", "data."))]
    if fixed:
        raise UserError(f"--set {fixed[0]}: an evaluation takes eval.* and data.* keys only "
                        "(the checkpoint fixes the model, the loss and the training)")
    if checkpoint is not None:
        preflight.check_checkpoint(checkpoint)
    if data is not None:
        preflight.check_data(data)
    from orchestrator.runner import evaluate_checkpoint  # torch, mlflow: once the inputs are known to be good

    try:
        out = evaluate_checkpoint(checkpoint=checkpoint, train_run_id=run_id, data=data, split=split.value,
                                  device=device, overrides=overrides)
    except UserError:
        raise
    except Exception as err:  # a failed evaluation (not the input: that was checked above): exit 1, one line
        log.debug("evaluation failed", exc_info=True)  # the traceback with -v
        print_error(f"evaluation of {checkpoint or run_id} failed: {type(err).__name__}: {' '.join(str(err).split())}")
        raise typer.Exit(code=1) from None
    stdout_console.print(metrics_table(out.metrics, title=f"{split.value} of {out.checkpoint}"))
    linked = f" (of training run {out.train_run_id})" if out.train_run_id else ""
    stdout_console.print(f"evaluation run {out.run_id}{linked}")


def eval_device(devices: str | None) -> str | None:
    """`--devices` of an evaluation: cpu or one GPU index (None: the runner's default)."""
    if devices is None:
        return None
    value = devices.strip().lower()
    if value == "cpu":
        return "cpu"
    if value.isdigit():
        return f"cuda:{int(value)}"
    raise UserError(f"--devices {devices!r}: an evaluation runs on one device: cpu or one GPU index like 0")
