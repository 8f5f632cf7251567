"""`i2ploc eval`: evaluate a checkpoint on a split and log it as an evaluation run."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from orchestrator.cli.train import metrics_table
from orchestrator.log import stdout_console

RunIdOpt = Annotated[str | None, typer.Option("--run-id", help="MLflow id of the training run to evaluate.")]
CheckpointOpt = Annotated[Path | None, typer.Option("--checkpoint", help="A best.pt / last.pt checkpoint file.")]
DataOpt = Annotated[str | None, typer.Option("--data", "-d", help="Prepared dataset (default: the run's data.path).")]
SplitOpt = Annotated[str, typer.Option("--split", help="val or test.")]


def evaluate(run_id: RunIdOpt = None, checkpoint: CheckpointOpt = None, data: DataOpt = None,
             split: SplitOpt = "test") -> None:
    """Evaluate a checkpoint (Recall@N both directions, max F1, AP) and log an evaluation run."""
    from orchestrator.runner import evaluate_checkpoint

    out = evaluate_checkpoint(checkpoint=checkpoint, train_run_id=run_id, data=data, split=split)
    stdout_console.print(metrics_table(out.metrics, title=f"{split} of {out.checkpoint}"))
    linked = f" (of training run {out.train_run_id})" if out.train_run_id else ""
    stdout_console.print(f"evaluation run {out.run_id}{linked}")
