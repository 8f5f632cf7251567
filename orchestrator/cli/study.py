"""`i2ploc study list | show | plan | run | work`: ablation studies from study files."""

from __future__ import annotations

import shlex
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Group
from rich.live import Live
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from orchestrator.cli.common import (
    DevicesOpt,
    QuietOpt,
    SetOpt,
    group,
    on_interrupt,
    print_error,
    quiet_logging,
    same_command,
)
from orchestrator.errors import UserError
from orchestrator.log import console, stdout_console

if TYPE_CHECKING:
    from orchestrator import launch as ln
    from orchestrator import study as st

app = group(help="Ablation studies: list, show, plan, run and join (work) from study files.")

NameArg = Annotated[str, typer.Argument(metavar="NAME", help="Study name (studies/NAME.yaml) or path to a study file.")]
WorkersOpt = Annotated[int | None, typer.Option("--workers", "-w", min=1,
                                                help="Worker processes (default: one per device).")]
StorageOpt = Annotated[str | None, typer.Option(
    "--storage", help="Queue storage: postgresql://user@host/db to share across machines (default: a journal "
                      "file under mlruns/queue/).")]


@app.command("list")
def list_cmd() -> None:
    """The study files found (./studies, then the shipped ones); a broken one is listed with its error."""
    from orchestrator import study as st

    table = Table(title="studies")
    for col in ("name", "rows", "seeds", "runs", "description"):
        table.add_column(col, justify="right" if col in ("rows", "seeds", "runs") else "left")
    for path in st.list_studies():
        try:
            s = load_checked(path)
        except UserError as err:  # one bad file must not hide the others
            table.add_row(path.stem, "-", "-", "-", f"[red]error:[/] {escape(str(err))}")
            continue
        table.add_row(s.name, str(len(s.rows)), str(len(s.spec.seeds)), str(len(s.unique_runs())),
                      escape(s.spec.description))
    stdout_console.print(table)


def load_checked(name: str | Path, *, set_: list[str] | None = None) -> st.Study:
    """The study, its file checked first: UTF-8 YAML with no key given twice (names the line); a
    command's `--set key=value` on top of every row (checked in full here, before anything runs)."""
    from orchestrator import preflight
    from orchestrator import study as st
    from orchestrator.config import parse_set_options

    overrides = parse_set_options(set_ or [])  # a malformed --set fails before the file is even read
    preflight.check_study_file(st.study_path(str(name)))
    return st.with_overrides(st.load_study(name), overrides)


@app.command("show")
def show(name: NameArg, set_: SetOpt = None) -> None:
    """Rows, their overrides and config hashes (nothing runs)."""
    from orchestrator import study as st

    s = load_checked(name, set_=set_)
    stdout_console.print(f"[bold]{s.name}[/]  {s.spec.description}\n[dim]{s.path}[/]")
    table = Table()
    table.add_column("row")
    table.add_column("overrides (beyond base)")
    table.add_column("config hashes (per seed)")
    base = st.flatten_overrides(s.spec.base)
    for row, overrides in s.rows.items():
        extra = {k: v for k, v in overrides.items() if base.get(k, object()) != v or k not in base}
        label = row + (" (baseline)" if row == s.baseline else "")
        table.add_row(label, ", ".join(f"{k}={v}" for k, v in extra.items()) or "-",
                      " ".join(r.config_hash for r in s.runs_of(row)))
    stdout_console.print(table)
    stdout_console.print(f"base: {base or '-'}; seeds: {s.spec.seeds}; {len(s.unique_runs())} unique runs"
                         + ("; has a tune block" if s.spec.tune else ""))


@app.command("plan")
def plan(name: NameArg, storage: StorageOpt = None, workers: WorkersOpt = None, set_: SetOpt = None) -> None:
    """Every planned run with its state (done / running / failed / pending) and estimated time."""
    from orchestrator import launch as ln
    from orchestrator import study as st

    s = load_checked(name, set_=set_)
    entries = ln.plan_study(s, storage=storage)
    stdout_console.print(plan_table(s, entries))
    counts = {k: sum(e.state == k for e in entries) for k in ("done", "running", "failed", "pending")}
    left = st.remaining_seconds(entries, workers=workers or 1)
    eta = "unknown (nothing finished yet)" if left is None else _hms(left)
    stdout_console.print(f"{len(entries)} runs: " + ", ".join(f"{v} {k}" for k, v in counts.items())
                         + f"; estimated time left with {workers or 1} worker(s): {eta}")
    from orchestrator.preflight import missing_data

    for line in missing_data([e.run.config for e in entries if e.state != "done"]):  # plan runs nothing: say so
        console.print(f"[yellow]warning:[/] {escape(line)}", highlight=False, soft_wrap=True)


def plan_table(s: st.Study, entries: list[st.PlanEntry]) -> Table:
    table = Table(title=f"plan: {s.name}")
    for col in ("row", "seed", "config hash", "status", "time"):
        table.add_column(col, justify="right" if col in ("seed", "time") else "left")
    style = {"done": "green", "running": "cyan", "failed": "red", "pending": "yellow"}
    for e in entries:
        shared = f" (= {', '.join(e.also_rows)})" if e.also_rows else ""
        t = "?" if e.duration_s is None else ("~" if e.estimated else "") + _hms(e.duration_s)
        table.add_row(e.run.row + shared, str(e.run.seed), e.run.config_hash,
                      f"[{style[e.state]}]{e.state}[/]", t)
    return table


@app.command("run")
def run(name: NameArg, workers: WorkersOpt = None, devices: DevicesOpt = None, storage: StorageOpt = None,
        set_: SetOpt = None, quiet: QuietOpt = False) -> None:
    """Run what is missing (resumes interrupted runs, retries failed ones); exit 1 unless every run finished.

    --set applies on top of every row: other configs (other config hashes), recorded on the launch's parent run.
    """
    launch(name, workers=workers, devices=devices, storage=storage, quiet=quiet, launch="run", set_=set_)


@app.command("work")
def work(name: NameArg, storage: Annotated[str, typer.Option("--storage", help="The shared queue, e.g. "
                                                                               "postgresql://user@host/db.")],
         workers: WorkersOpt = None, devices: DevicesOpt = None, set_: SetOpt = None, quiet: QuietOpt = False) -> None:
    """Join a study's shared queue from this machine (point MLFLOW_TRACKING_URI at the shared server).

    Give the same --set as the `study run` that filled the queue (another one is refused: it would
    add the runs of another variant of the study).
    """
    launch(name, workers=workers, devices=devices, storage=storage, quiet=quiet, launch="work", set_=set_)


@app.command("submit")
def submit(
    name: NameArg,
    storage: Annotated[str | None, typer.Option("--storage", help="The queue the tasks share: "
                                                "postgresql://user@host/db (required).")] = None,
    workers: Annotated[int, typer.Option("--workers", "-w", min=1, help="Array tasks, one worker each.")] = 1,
    partition: Annotated[str | None, typer.Option("--partition", help="Slurm partition.")] = None,
    gpus_per_worker: Annotated[int, typer.Option("--gpus-per-worker", min=0, help="GPUs per task.")] = 0,
    cpus_per_worker: Annotated[int | None, typer.Option("--cpus-per-worker", min=1, help="CPUs per task.")] = None,
    time_limit: Annotated[str | None, typer.Option("--time", help="Time limit per task (HH:MM:SS); a task "
                                                   "near it checkpoints and requeues itself.")] = None,
    max_parallel: Annotated[int | None, typer.Option("--max-parallel", min=1,
                                                     help="Tasks running at once (the array's %K).")] = None,
    warn_before: Annotated[int, typer.Option("--warn-before", min=1, help="Seconds before the time limit "
                                             "that Slurm sends the warning signal (USR1).")] = 120,
    sbatch_arg: Annotated[list[str] | None, typer.Option("--sbatch-arg", help="An extra sbatch option for the "
                                                         "script, e.g. --sbatch-arg=--mem=16G (repeatable).")] = None,
    set_: SetOpt = None,
    runs_dir: Annotated[str | None, typer.Option("--runs-dir", help="Run folders on the node; $VARS expand "
                                                 "there, e.g. '$TMPDIR/i2ploc' (default: mlruns/checkpoints).")] = None,
    checkpoint_every: Annotated[float | None, typer.Option(
        "--checkpoint-every", help="Minutes between checkpoint uploads to MLflow (default: study work's).")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Print the sbatch script; submit nothing.")] = False,
) -> None:
    """Submit the study's workers as one Slurm job array (each task runs `i2ploc study work`)."""
    from orchestrator import slurm
    from orchestrator.uri import tracking_uri

    s = load_checked(name, set_=set_)  # a bad study file or --set fails here, not in every task
    spec = slurm.make_spec(study=name, study_name=s.name, storage=storage, workers=workers,
                           max_parallel=max_parallel, partition=partition, gpus_per_worker=gpus_per_worker,
                           cpus_per_worker=cpus_per_worker, time_limit=time_limit, warn_before_s=warn_before,
                           sbatch_args=sbatch_arg, set_=set_, runs_dir=runs_dir, checkpoint_every=checkpoint_every,
                           tracking_uri=tracking_uri())
    done = slurm.submit(spec, dry_run=dry_run)
    if done.job_id is None:
        typer.echo(done.script, nl=False)
        console.print("(dry run: nothing submitted, nothing written)", markup=False)
        return
    stdout_console.print(f"submitted Slurm job {done.job_id}: {workers} task(s) of `i2ploc study work {s.name}` "
                         f"(script {done.script_path})", markup=False, highlight=False, soft_wrap=True)
    for line in slurm.follow_hints(spec, done.job_id):
        stdout_console.print(line, markup=False, highlight=False, soft_wrap=True)


def run_command(name: str, *, set_: list[str] | None = None) -> str:
    """The `i2ploc study run` command (shell-quoted) that makes or resumes the runs of NAME with these --set."""
    return shlex.join(["i2ploc", "study", "run", name, *(a for x in set_ or [] for a in ("--set", x))])


def launch(name: str, *, workers: int | None, devices: str | None, storage: str | None, quiet: bool,
           launch: str, set_: list[str] | None = None) -> None:
    s = load_checked(name, set_=set_)
    quiet_logging(quiet)
    preflight_study(s)
    on_interrupt(same_command())
    from orchestrator import launch as ln  # mlflow, optuna: once the study is known to be runnable

    live = None if quiet or not console.is_terminal else Live(console=console, refresh_per_second=4, transient=False)
    seen: list[str] = []

    def update(snap: ln.Snapshot) -> None:
        if live is not None:
            live.update(status_view(snap))
        else:  # plain log lines when not on a terminal
            for line in snap.last_events:
                if line not in seen:
                    seen.append(line)
                    console.print(line, markup=False, highlight=False)

    if live is not None:
        live.start()
    try:
        result = ln.run_study(s, workers=workers, devices=devices, storage=storage, on_update=update,
                              launch=launch)  # type: ignore[arg-type]
    finally:
        if live is not None:
            live.stop()
    if result.executed == 0 and result.complete:
        stdout_console.print(f"{s.name}: all {result.total} runs already finished; nothing to run")
        return
    msg = (f"{s.name}: {result.finished}/{result.total} runs finished; {result.executed} executed in "
           f"{_hms(result.wall_s)} with {result.workers} worker(s)")
    if result.overhead_per_run_s is not None:
        msg += f"; orchestration overhead {result.overhead_per_run_s:.1f} s/run"
    stdout_console.print(msg)
    for row, seed, h, reason in result.failed:
        stdout_console.print(f"[red]not finished[/]: {escape(row)} seed {seed} ({h}): "
                             f"{escape((reason.strip().splitlines() or ['?'])[0][:200])}")
    if not result.complete:
        print_error(f"study {s.name}: {len(result.failed) or result.total - result.finished} run(s) not finished; "
                    f"`{run_command(name, set_=set_)}` retries / resumes them")
        raise typer.Exit(code=1)


def preflight_study(s: st.Study) -> None:
    """Before any worker starts: every run's data, batch and pretrained weights; the output folders."""
    from orchestrator import preflight
    from orchestrator.launch import finished_hashes
    from orchestrator.uri import sqlite_path, tracking_uri

    store = sqlite_path(tracking_uri())
    done = finished_hashes(s)  # a store that does not exist yet is not created by reading it
    todo = [r.config for r in s.unique_runs() if r.config_hash not in done]
    outputs = [Path("mlruns"), *([store.parent] if store else [])]
    preflight.check_runs(todo, outputs=outputs)


def preflight_tune(s: st.Study, *, row: str | None) -> None:
    """Before a tuning worker starts: the tuned rows' data, batch and pretrained weights; the outputs."""
    from orchestrator import preflight
    from orchestrator.uri import sqlite_path, tracking_uri

    if s.spec.tune is None:
        return  # the tuner says so, with the file's name
    rows = [row] if row else (s.spec.tune.rows or list(s.rows))
    cfgs = [s.runs_of(r)[0].config for r in rows if s.runs_of(r)]
    store = sqlite_path(tracking_uri())
    preflight.check_runs(cfgs, outputs=[Path("mlruns"), *([store.parent] if store else [])])


def status_view(snap: ln.Snapshot) -> Group:
    """The live view (pure): study counts, one line per worker, the latest events."""
    elapsed = time.time() - snap.started if snap.started else 0.0
    head = Text.assemble((f"{snap.study}  ", "bold"), (f"done {snap.done}", "green"), "  ",
                         (f"running {snap.running}", "cyan"), "  ", (f"pending {snap.pending}", "yellow"), "  ",
                         (f"failed {snap.failed}", "red"), f"  of {snap.total}   {_hms(elapsed)}")
    table = Table(box=None, show_header=True, pad_edge=False)
    for col in ("worker", "device", "run", "progress", "time"):
        table.add_column(col)
    for i, w in sorted(snap.workers.items()):
        if w.state == "running":
            frac = w.epoch / w.epochs if w.epochs else 0.0
            bar = "█" * int(frac * 20) + "░" * (20 - int(frac * 20))
            table.add_row(f"w{i}", w.device, f"{w.row} seed {w.seed} ({w.config_hash})",
                          f"{bar} epoch {w.epoch}/{w.epochs}", _hms(time.time() - w.started))
        else:
            table.add_row(f"w{i}", w.device, f"[dim]{w.state}[/]", "", "")
    events = Text("\n".join(snap.last_events[-3:]), style="dim")
    return Group(head, table, events)


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"
