"""`i2ploc train`: train one run (tracked in MLflow), or continue one with --resume."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from orchestrator.cli.common import PresetOpt, QuietOpt, SetOpt, print_error
from orchestrator.config import config_hash, parse_set_options, resolve_config
from orchestrator.errors import UserError
from orchestrator.log import setup_logging, stdout_console

DataOpt = Annotated[str | None, typer.Option("--data", "-d", help="Prepared dataset folder (default: data.path).")]
ResumeOpt = Annotated[str | None, typer.Option("--resume", help="MLflow run id of a training run to continue.")]
ExperimentOpt = Annotated[str, typer.Option("--experiment", "-e", help="MLflow experiment of a new run.")]
RunDirOpt = Annotated[Path | None, typer.Option("--run-dir", help="Checkpoint folder (default: outputs/runs/<name>).")]


def metrics_table(metrics: dict[str, float], *, title: str) -> Table:
    """Rows: split (val / test) x direction; columns: R@N, max F1, AP."""
    table = Table(title=title)
    table.add_column("split")
    cols = ["recall@1", "recall@5", "recall@10", "recall@15", "recall@20", "max_f1", "ap"]
    for c in cols:
        table.add_column(c.replace("recall", "R"), justify="right")
    prefixes = sorted({k.split("/")[0] for k in metrics if "/" in k}, key=lambda p: (p != "val", p))
    for prefix in prefixes:
        for direction, label in (("", "2D->3D"), ("3d2d/", "3D->2D")):
            values = [metrics.get(f"{prefix}/{direction}{c}") for c in cols]
            if all(v is None for v in values):
                continue
            table.add_row(f"{prefix} {label}", *("-" if v is None else f"{100 * v:.1f}" if "recall" in c else f"{v:.3f}"
                                                 for c, v in zip(cols, values, strict=True)))
    return table


def train(
    preset: PresetOpt = "tiny",
    data: DataOpt = None,
    set_: SetOpt = None,
    resume: ResumeOpt = None,
    experiment: ExperimentOpt = "train",
    run_dir: RunDirOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Train one run: validation every epoch (epoch 0 = untrained), best checkpoint on val, test at the end."""
    from orchestrator.runner import execute_run, resume_target

    if quiet:
        setup_logging(quiet=True)
    if resume:
        if set_ or data:
            raise UserError("--resume continues a run with its own config: drop --set / --data")
        target = resume_target(resume)
        cfg, folder, experiment, name = target.cfg, target.run_dir, target.experiment, target.run_name
    else:
        overrides = parse_set_options(set_ or [])
        if data is not None:
            overrides["data.path"] = data
        cfg = resolve_config(preset=preset, overrides=overrides)
        name = f"{cfg.preset}-{config_hash(cfg)}-{time.strftime('%Y%m%d-%H%M%S')}"
        folder = run_dir or Path("outputs") / "runs" / name
    if not Path(cfg.data.path).is_dir():
        raise UserError(f"data.path {cfg.data.path!r}: no such folder (create it with `i2ploc data synth`)")
    outcome = execute_run(cfg, run_dir=folder, experiment=experiment, run_name=name, quiet=quiet)
    if outcome.status != "FINISHED":
        # Not the user's input at fault (e.g. a diverged loss): exit 1, the message on one line.
        print_error(f"run {outcome.run_id} {outcome.status}: {(outcome.error or 'stopped').splitlines()[0]}")
        raise typer.Exit(code=1)
    stdout_console.print(metrics_table(outcome.metrics, title=f"run {outcome.run_id} ({name})"))
    stdout_console.print(f"checkpoints: {folder}  |  {outcome.duration_s:.0f} s")
