"""`i2ploc demo` (what `make demo` runs): synthetic data -> the demo study -> its report."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import typer

from orchestrator.cli import live
from orchestrator.cli.common import (
    WORLD_STAMP,
    DevicesOpt,
    QuietOpt,
    SetOpt,
    load_checked,
    print_report,
    quiet_logging,
    world_stamp,
)
from orchestrator.data.layout import DEFAULT_LAYOUT
from orchestrator.errors import UserError
from orchestrator.log import stdout_console
from orchestrator.uri import absolute, tracking_uri
from orchestrator.util import atomic_write

log = logging.getLogger(__name__)

DEMO_STUDY = "demo"
# The demo's world (studies/demo.yaml reads it from data/demo) is the default world of `i2ploc data
# synth` (orchestrator.data.layout.DEFAULT_LAYOUT), sized for the 10-minute budget on 2 cores.
SYNTH_PRESET = "tiny"
SYNTH_LAYOUT = DEFAULT_LAYOUT
SYNTH_SEED = 0


def _world_stamp() -> str:
    return world_stamp(preset=SYNTH_PRESET, seed=SYNTH_SEED, layout=SYNTH_LAYOUT.synth_kwargs())


def demo(
    workers: Annotated[int | None, typer.Option("--workers", "-w", min=1, help="Worker processes.")] = None,
    devices: DevicesOpt = None,
    set_: SetOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Generate the synthetic data if absent, run the demo study, print its report and the MLflow UI command.

    --set applies on top of every row of the demo study (e.g. --set train.epochs=2 for a quicker look).
    """
    from orchestrator import report as rp
    from orchestrator import workers as q

    study = load_checked(DEMO_STUDY, set_=set_)  # a bad --set: one line, nothing generated
    quiet_logging(quiet)
    data = Path(study.runs[0].config.data.path)
    world = _world_stamp()
    stamp = data / WORLD_STAMP
    if (data / "dataset.yaml").is_file() and (not stamp.is_file() or stamp.read_text() != world):
        # A data/demo from another version of the demo world would be reused silently otherwise.
        raise UserError(f"{data} holds another demo world than this version's ({stamp.name} differs); "
                        f"move it aside or delete it, then run the demo again")
    if not (data / "dataset.yaml").is_file():
        from orchestrator.data.synth import synthesize

        log.info("generating the synthetic dataset in %s (once)", data)
        synthesize(out=data, preset=SYNTH_PRESET, seed=SYNTH_SEED, overwrite=(data / "raw").exists(),
                   **SYNTH_LAYOUT.synth_kwargs())
        atomic_write(stamp, world)
    if workers is None and q.parse_devices(devices, workers=None) == ["cpu"]:
        # On CPU, two single-threaded runs side by side use 2 cores better than one run with 2 threads
        # (data loading runs in the training process: data.workers is 0 in the demo).
        workers = max(1, min(2, q.cpu_threads(1)))
    try:
        live.launch(DEMO_STUDY, workers=workers, devices=devices, storage=None, quiet=quiet, launch="run",
                         set_=set_)
    finally:
        table = rp.build_report(study)
        if any(r.seeds for r in table.rows):
            print_report(table)
        stdout_console.print("Open the runs in MLflow:\n  " + mlflow_command(tracking_uri()),
                             highlight=False, soft_wrap=True)  # one line, to copy as it is


def mlflow_command(uri: str) -> str:
    """The `mlflow server` command for this store; a relative SQLite path made absolute so it works anywhere."""
    return f"mlflow server --backend-store-uri {absolute(uri)} --host 127.0.0.1 --port 5000"
