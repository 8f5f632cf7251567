"""`i2ploc train`: train one run (tracked in MLflow), or continue one with --resume."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from orchestrator.cli.common import (
    DataOpt,
    Preset,
    PresetOpt,
    QuietOpt,
    SetOpt,
    metrics_table,
    on_interrupt,
    print_error,
    quiet_logging,
    same_command,
)
from orchestrator.errors import UserError
from orchestrator.log import stdout_console

ResumeOpt = Annotated[str | None, typer.Option("--resume", help="MLflow run id of a training run to continue.")]
ExperimentOpt = Annotated[str, typer.Option("--experiment", "-e", help="MLflow experiment of a new run.")]
RunDirOpt = Annotated[Path | None, typer.Option("--run-dir", help="Checkpoint folder (default: outputs/runs/<name>).")]


def train(
    preset: PresetOpt = Preset.tiny,
    data: DataOpt = None,
    set_: SetOpt = None,
    resume: ResumeOpt = None,
    experiment: ExperimentOpt = "train",
    run_dir: RunDirOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Train one run: validation every epoch (epoch 0 = untrained), best checkpoint on val, test at the end."""
    from orchestrator import preflight
    from orchestrator.config import config_hash, parse_set_options, resolve_config
    from orchestrator.uri import sqlite_path, tracking_uri

    quiet_logging(quiet)
    if resume:
        if set_ or data:
            raise UserError("--resume continues a run with its own config: drop --set / --data")
        from orchestrator.runner import resume_target

        target = resume_target(resume)
        cfg, folder, experiment, name = target.cfg, target.run_dir, target.experiment, target.run_name
    else:
        overrides = parse_set_options(set_ or [])
        if data is not None:
            overrides["data.path"] = data
        cfg = resolve_config(preset=preset.value, overrides=overrides)
        name = f"{cfg.preset}-{config_hash(cfg)}-{time.strftime('%Y%m%d-%H%M%S')}"
        folder = run_dir or Path("outputs") / "runs" / name
    store = sqlite_path(tracking_uri())
    preflight.check_run(cfg, outputs=[folder, *([store.parent] if store else [])])
    from orchestrator.runner import execute_run  # torch: only once the inputs are known to be good

    try:
        outcome = execute_run(cfg, run_dir=folder, experiment=experiment, run_name=name, quiet=quiet)
    except KeyboardInterrupt:
        from orchestrator.train import read_run_id

        run_id = read_run_id(folder)  # None before the first checkpoint: nothing to continue
        on_interrupt(f"i2ploc train --resume {run_id}" if run_id else same_command())
        raise
    if outcome.status != "FINISHED":
        # Not the user's input at fault (e.g. a diverged loss): exit 1, the cause on one line (the
        # traceback is in the run's log and with -v).
        print_error(f"run {name} ({outcome.run_id}) {outcome.status}: "
                    f"{(outcome.error or 'stopped').strip().splitlines()[0]}")
        raise typer.Exit(code=1)
    stdout_console.print(metrics_table(outcome.metrics, title=f"run {outcome.run_id} ({name})"))
    stdout_console.print(f"checkpoints: {folder}  |  {outcome.duration_s:.0f} s")
