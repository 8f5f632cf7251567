"""Running a study from the command line (`study run`, `study work`, `demo`): the launch under the
launcher's signals, the live view on a terminal, plain lines for a log file, the end summary.

Below the command modules: study.py and demo.py both call `launch` (a command module imports no
other command module).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.console import Group
from rich.live import Live
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from orchestrator.cli.common import (
    load_checked,
    on_interrupt,
    print_error,
    quiet_logging,
    run_command,
    same_command,
)
from orchestrator.log import console, stdout_console
from orchestrator.preflight import preflight_study

if TYPE_CHECKING:
    from orchestrator import launch as ln


def launch(name: str, *, workers: int | None, devices: str | None, storage: str | None, quiet: bool,
           launch: str, set_: list[str] | None = None, runs_dir: Path | None = None,
           checkpoint_every: float = 30.0) -> None:
    s = load_checked(name, set_=set_)
    quiet_logging(quiet)
    preflight_study(s)
    on_interrupt(same_command())
    from orchestrator import launch as ln  # mlflow, optuna: once the study is known to be runnable
    from orchestrator import workers as w

    live = None if quiet or not console.is_terminal else Live(console=console, refresh_per_second=4, transient=False)
    printed = [0]

    def update(snap: ln.Snapshot) -> None:
        if live is not None:
            live.update(status_view(snap))
        elif not quiet:  # a log file (Slurm, nohup, CI): one plain line per run start, epoch and end
            for line in snap.log_lines[printed[0]:]:
                plain_line(line)
            printed[0] = len(snap.log_lines)

    w.install_launcher_signals()  # SIGTERM / SIGHUP / SIGUSR1: stop the workers the way Ctrl-C does
    if live is not None:
        live.start()
    try:
        kwargs = {"workers": workers, "devices": devices, "storage": storage, "on_update": update, "launch": launch,
                  "checkpoints": runs_dir, "checkpoint_every_s": checkpoint_every * 60 if checkpoint_every > 0 else None}
        if s.spec.seed_rule is not None:  # seeds added in rounds until every Delta interval is narrow enough
            from orchestrator.rounds import run_rounds

            result = run_rounds(s, **kwargs)
        else:
            result = ln.run_study(s, **kwargs)  # type: ignore[arg-type]
    except KeyboardInterrupt as stop:
        if live is not None:
            live.stop()
            live = None
        stopped(s.name, stop=stop, resume=same_command() if launch == "work" else run_command(name, set_=set_))
    finally:
        if live is not None:
            live.stop()
    if result.executed == 0 and result.complete:
        plain_line(f"{s.name}: all {result.total} runs already finished; nothing to run", out=True)
        return
    msg = (f"{s.name}: {result.finished}/{result.total} runs finished; {result.executed} executed in "
           f"{_hms(result.wall_s)} with {result.workers} worker(s)")
    if result.overhead_per_run_s is not None:
        msg += f"; orchestration overhead {result.overhead_per_run_s:.1f} s/run"
    plain_line(msg, out=True)
    summary_table(result)
    for row, seed, h, reason in result.failed:
        plain_line(f"not finished: {row} seed {seed} ({h}): {(reason.strip().splitlines() or ['?'])[0][:200]}",
                   out=True)
    if result.complete:
        plain_line(f"next: i2ploc report {name}    i2ploc ui", out=True)
    if not result.complete:
        print_error(f"study {s.name}: {len(result.failed) or result.total - result.finished} run(s) not finished; "
                    f"`{run_command(name, set_=set_)}` retries / resumes them")
        raise typer.Exit(code=1)


def plain_line(text: str, *, out: bool = False) -> None:
    """One line as it is: no markup, no highlighting, no hard wrap at the console width (grep-able logs)."""
    (stdout_console if out else console).print(text, markup=False, highlight=False, soft_wrap=True)


def summary_table(result: ln.LaunchResult) -> None:
    """Every run of the study at the end of a launch: state, test R@1, MLflow run id."""
    if not result.runs:
        return
    if stdout_console.is_terminal:
        table = Table(title=f"{result.study}: runs", box=None, pad_edge=False)
        for col in ("row", "seed", "config hash", "state", "test R@1", "run id"):
            table.add_column(col, justify="right" if col in ("seed", "test R@1") else "left")
        for r in result.runs:
            table.add_row(r.row, str(r.seed), r.config_hash, r.state,
                          "-" if r.test_recall_at_1 is None else f"{r.test_recall_at_1:.3f}", r.run_id or "-")
        stdout_console.print(table)
        return
    for r in result.runs:
        r1 = "-" if r.test_recall_at_1 is None else f"{r.test_recall_at_1:.3f}"
        plain_line(f"run {r.row} seed {r.seed} ({r.config_hash}): {r.state} test R@1 {r1} run {r.run_id or '-'}",
                   out=True)


def stopped(study: str, *, stop: KeyboardInterrupt, resume: str) -> None:
    """A launch stopped by a signal: one line, the exit code of that signal (SIGTERM 143, SIGHUP 129,
    Ctrl-C 130); SIGUSR1 under Slurm (the time-limit warning) requeues this task first."""
    import signal

    from orchestrator import workers as w

    if not isinstance(stop, w.LauncherStop):  # Ctrl-C: the CLI's own line (`interrupted; resume with ...`), exit 130
        on_interrupt(resume)
        raise stop
    signum = stop.signum
    requeued = ""
    if signum == signal.SIGUSR1:
        from orchestrator import slurm

        if slurm.requeue_self():
            requeued = "; this Slurm task is requeued"
    print_error(f"study {study}: stopped by {signal.Signals(signum).name}; running runs were checkpointed and go back in the queue"
                f"{requeued}; resume with `{resume}`")
    raise typer.Exit(code=128 + int(signum))


def status_view(snap: ln.Snapshot) -> Group:
    """The live view (pure): study counts, one line per worker, the latest events."""
    elapsed = time.time() - snap.started if snap.started else 0.0
    head = Text.assemble((f"{snap.study}  ", "bold"), (f"done {snap.done}", "green"), "  ",
                         (f"running {snap.running}", "cyan"), "  ", (f"pending {snap.pending}", "yellow"), "  ",
                         (f"failed {snap.failed}", "red"), f"  of {snap.total}   {_hms(elapsed)}")
    table = Table(box=None, show_header=True, pad_edge=False)
    for col in ("worker", "device", "run", "progress", "time", "ETA"):
        table.add_column(col)
    now = time.time()
    for i, w in sorted(snap.workers.items()):
        if w.state == "running":
            within = w.batch / w.batches if w.batches else 0.0  # the epoch in progress, step by step
            frac = min(1.0, (w.epoch + within) / w.epochs) if w.epochs else 0.0
            bar = "█" * int(frac * 20) + "░" * (20 - int(frac * 20))
            where = f"epoch {min(w.epoch + 1, w.epochs)}/{w.epochs}" + (f" batch {w.batch}/{w.batches}" if w.batches
                                                                         else "")
            last = f"  R@1 {w.metric:.3f}" if w.metric is not None else ""
            eta = w.eta_s(now=now)
            table.add_row(f"w{i}", w.device, escape(f"{w.row} seed {w.seed} ({w.config_hash})"),
                          f"{bar} {where}{last}", _hms(now - w.started), "?" if eta is None else _hms(eta))
        else:
            table.add_row(f"w{i}", w.device, f"[dim]{w.state}[/]", "", "", "")
    events = Text("\n".join(snap.last_events[-3:]), style="dim")
    return Group(head, table, events)


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"
