"""`i2ploc study list | show | plan | run | work`: ablation studies from study files."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.markup import escape
from rich.table import Table

from orchestrator.cli.common import (
    DevicesOpt,
    QuietOpt,
    SetOpt,
    group,
    load_checked,
)

# Shared with report, tune and demo: below the commands (a command module imports no other one).
from orchestrator.cli.live import launch, status_view  # noqa: F401 (status_view: re-exported)
from orchestrator.errors import UserError
from orchestrator.log import console, stdout_console
from orchestrator.preflight import preflight_study, preflight_tune  # noqa: F401 (re-exported)

if TYPE_CHECKING:
    from orchestrator import study as st

app = group(help="Ablation studies: list, show, plan, run and join (work) from study files.")

NameArg = Annotated[str, typer.Argument(metavar="NAME", help="Study name (studies/NAME.yaml) or path to a study file.")]
WorkersOpt = Annotated[int | None, typer.Option("--workers", "-w", min=1,
                                                help="Worker processes (default: one per device).")]
RunsDirOpt = Annotated[Path | None, typer.Option(
    "--runs-dir", metavar="DIR", help="Where run folders (last.pt, best.pt) live (default: mlruns/checkpoints). "
                                      "Point it at a shared filesystem, or at node-local disk: without a shared "
                                      "folder a moved run resumes from the checkpoint in the MLflow artifact store.")]
CheckpointEveryOpt = Annotated[float, typer.Option(
    "--checkpoint-every", metavar="MINUTES", min=0.0,
    help="Upload each run's resumable checkpoint to the MLflow artifact store this often (0: only when stopped).")]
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
def plan(name: NameArg, storage: StorageOpt = None, workers: WorkersOpt = None, set_: SetOpt = None,
         power: Annotated[bool, typer.Option("--power", help="Also the minimal detectable effect of the design "
                                             "and the seeds per row for power 0.8 (Holm over the comparisons).")] = False,
         effect: Annotated[float, typer.Option("--effect", metavar="POINTS", help="The effect --power plans for, in "
                                               "points of R@1 (default 5).")] = 5.0,
         seed_sd: Annotated[float | None, typer.Option("--seed-sd", metavar="POINTS", help="Seed-to-seed SD of R@1 "
                                                       "when the study has no finished runs to estimate it from.")]
         = None) -> None:
    """Every planned run with its state (done / running / failed / pending) and estimated time."""
    from orchestrator import launch as ln
    from orchestrator import study as st

    s = load_checked(name, set_=set_)
    if s.spec.seed_rule is not None:  # a seed rule: the runs of the round in progress
        from orchestrator.rounds import current_study

        s = current_study(s)
    if power:  # before anything is printed: no seed SD to plan with is one line, exit 2
        from orchestrator.report.power import study_power_lines

        power_lines = study_power_lines(s, effect=effect, seed_sd=seed_sd)
    entries = ln.plan_study(s, storage=storage)
    stdout_console.print(plan_table(s, entries))
    if s.spec.seed_rule is not None:
        from orchestrator.rounds import rounds_lines

        for line in rounds_lines(s):
            stdout_console.print(line, markup=False, highlight=False)
    if power:
        for line in power_lines:
            stdout_console.print(line, markup=False, highlight=False)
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
        set_: SetOpt = None, quiet: QuietOpt = False, runs_dir: RunsDirOpt = None,
        checkpoint_every: CheckpointEveryOpt = 30.0) -> None:
    """Run what is missing (resumes interrupted runs, retries failed ones); exit 1 unless every run finished.

    --set applies on top of every row: other configs (other config hashes), recorded on the launch's parent run.
    SIGTERM / SIGHUP / Ctrl-C: every run checkpoints after its current step; run the same command to resume.
    """
    launch(name, workers=workers, devices=devices, storage=storage, quiet=quiet, launch="run", set_=set_,
           runs_dir=runs_dir, checkpoint_every=checkpoint_every)


@app.command("work")
def work(name: NameArg, storage: Annotated[str, typer.Option("--storage", help="The shared queue, e.g. "
                                                                               "postgresql://user@host/db.")],
         workers: WorkersOpt = None, devices: DevicesOpt = None, set_: SetOpt = None, quiet: QuietOpt = False,
         runs_dir: RunsDirOpt = None, checkpoint_every: CheckpointEveryOpt = 30.0) -> None:
    """Join a study's shared queue from this machine (point MLFLOW_TRACKING_URI at the shared server).

    Give the same --set as the `study run` that filled the queue (another one is refused: it would
    add the runs of another variant of the study). SIGTERM, SIGHUP or SIGUSR1 (a scheduler's
    warning before the time limit): the runs checkpoint, go back in the queue for any worker to
    resume, and under Slurm SIGUSR1 also requeues this task.
    """
    launch(name, workers=workers, devices=devices, storage=storage, quiet=quiet, launch="work", set_=set_,
           runs_dir=runs_dir, checkpoint_every=checkpoint_every)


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


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"
