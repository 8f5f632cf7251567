"""The one worker machinery, shared by the study queue (orchestrator.queue) and the tuner (orchestrator.tune).

A worker is a process that takes Optuna trials from a storage and executes a run for each. What
both kinds have in common lives here, once, with one set of constants:

- Leases. A worker that takes a trial writes {heartbeat, host, worker, pid} as trial user attrs
  (pid last: its presence is what makes other processes judge the lease) and refreshes the
  heartbeat from a thread while the run executes. PostgreSQL storages also get Optuna's native
  heartbeat, which `fail_stale_trials` reads.
- The stale sweep. A RUNNING trial is stale when its pid is gone (same host: detected at once,
  e.g. after kill -9) or its heartbeat is older than the grace period (another host). Stale
  trials are failed with outcome `released`; the caller puts a copy of each back in its own way.
- Processes. Workers start with the spawn method (fork would copy open storage connections and
  torch's thread pool) and bind their device, thread counts (OMP / MKL / torch) and tracking
  URI before anything imports torch. A worker's device is an index into the GPUs visible to the
  launcher (its CUDA_VISIBLE_DEVICES, else the GPUs of its Slurm allocation, else every GPU), and
  the worker gets the physical GPU behind that index as its own CUDA_VISIBLE_DEVICES.
- Stops. SIGTERM, SIGINT, SIGHUP and SIGUSR1 ask a worker to stop (orchestrator.train.stop): the
  run in progress checkpoints after its current optimiser step, its trial is put back in the queue
  and the worker exits. A second Ctrl-C interrupts at once.
- Supervision. The launcher polls its workers; on a stop it forwards SIGTERM, waits up to JOIN_S
  for them to checkpoint and exit, then kills what is left (no orphans).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import multiprocessing.queues
import os
import platform
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from optuna.exceptions import UpdateFinishedTrialError
from optuna.trial import FrozenTrial, TrialState

from orchestrator import optuna_access as oa
from orchestrator.util import pid_alive  # noqa: F401 (w.pid_alive: what callers of the lease machinery use)

log = logging.getLogger(__name__)

# A worker records a heartbeat every HEARTBEAT_S; a trial silent for GRACE_S is stale. The grace
# is generous because a false "stale" would let a second worker start the same run.
HEARTBEAT_S = 10
GRACE_S = 60
POLL_S = 0.25  # how often an idle worker looks for work again (one journal read; the tail of a launch waits on it)
JOIN_S = 25  # how long a launcher waits for a stopped worker to checkpoint and exit (Slurm's KillWait is 30 s)
CHECKPOINTS = Path("mlruns") / "checkpoints"
CHECKPOINT_EVERY_S = 1800.0  # how often a study worker uploads its run's resumable checkpoint

class RunFn(Protocol):
    """The run function of every worker: runner.execute_run, or a test's stand-in with its signature
    (a module-level function: it is pickled by name into spawned workers)."""

    def __call__(self, cfg: Any, *, run_dir: Path, experiment: str, run_name: str,
                 tags: Mapping[str, str] | None = None, parent_run_id: str | None = None,
                 epoch_callback: Callable[[int, Mapping[str, float]], None] | None = None, quiet: bool = True,
                 step_callback: Callable[[int, int, int], None] | None = None,
                 checkpoint_every_s: float | None = None) -> Any: ...


def default_run_fn(*args: Any, **kwargs: Any) -> Any:
    """runner.execute_run, imported when first called (in the worker, after its environment is set)."""
    from orchestrator.runner import execute_run

    return execute_run(*args, **kwargs)

# Lease user attrs (the same on queue and tuning trials) and the outcome of a released trial.
A_HOST, A_PID, A_WORKER, A_BEAT, A_OUTCOME = "host", "pid", "worker", "heartbeat", "outcome"
RELEASED = "released"


@dataclass(frozen=True, kw_only=True)
class WorkerSpec:
    """What every worker process needs (picklable: workers start with the spawn method)."""

    index: int
    device: str  # "cpu" or an index into the launcher's visible GPUs
    threads: int  # intra-op threads (torch, OMP, MKL)
    storage_url: str | None
    queue_dir: str | None
    parent_run_id: str | None
    checkpoints: str
    run_fn: RunFn = default_run_fn  # runner.execute_run's signature; a module-level function (pickled by name)
    gpu: str | None = None  # the physical GPU behind `device` (CUDA_VISIBLE_DEVICES of the worker)
    checkpoint_every_s: float | None = CHECKPOINT_EVERY_S
    tracking_uri: str | None = None
    poll_s: float = POLL_S
    heartbeat_s: float = HEARTBEAT_S
    grace_s: int | None = None

    def storage_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of storage.open_storage for this worker."""
        out: dict[str, Any] = {"queue_dir": Path(self.queue_dir) if self.queue_dir else None}
        if self.grace_s is not None:
            out["grace_s"] = self.grace_s
        return out


def worker_name(index: int, *, host: str | None = None) -> str:
    return f"{host or platform.node()}:{os.getpid()}/w{index}"


# ---------------------------------------------------------------------------- leases
def lease(storage: Any, trial_id: int, *, worker: str, host: str, native: bool) -> None:
    """Mark a trial this process has just taken as ours (see the module docstring)."""
    # pid last: its presence is what makes other processes judge the lease
    for key, value in ((A_BEAT, time.time()), (A_HOST, host), (A_WORKER, worker), (A_PID, os.getpid())):
        storage.set_trial_user_attr(trial_id, key, value)
    if native:
        storage.record_heartbeat(trial_id)  # RDB: Optuna's own heartbeat (a journal has none)


def beat(storage: Any, trial_id: int, *, native: bool) -> None:
    storage.set_trial_user_attr(trial_id, A_BEAT, time.time())
    if native:
        storage.record_heartbeat(trial_id)  # Optuna's own (RDB): fail_stale_trials reads it


@contextlib.contextmanager
def heartbeat(storage: Any, trial_id: int, *, every: float, native: bool,
              on_beat: Callable[[], None] | None = None) -> Iterator[None]:
    """Keep the lease of `trial_id` alive from a thread while the block runs (`on_beat` at every beat)."""
    stop = threading.Event()

    def loop() -> None:
        while not stop.wait(every):
            try:
                beat(storage, trial_id, native=native)
                if on_beat is not None:
                    on_beat()
            except UpdateFinishedTrialError:
                return  # released as stale by someone else: nothing left to keep alive
            except Exception:  # a storage hiccup must not kill the run; the next beat retries
                log.debug("heartbeat failed", exc_info=True)

    thread = threading.Thread(target=loop, daemon=True, name=f"heartbeat-{trial_id}")
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=5)


@contextlib.contextmanager
def leased(storage: Any, trial_id: int, *, every: float, native: bool,
           on_stop: Callable[[BaseException], None], on_beat: Callable[[], None] | None = None) -> Iterator[None]:
    """The one way both workers run a trial they leased: its lease kept alive (`heartbeat`) while the
    block runs; a stop inside it (a signal's `Preempted`, a second Ctrl-C's KeyboardInterrupt) calls
    `on_stop(exc)`, which hands the trial back (the study queue re-queues its run, the tuner marks it
    released for a retry), then propagates so that the worker stops taking work."""
    from orchestrator.stop import Preempted

    with heartbeat(storage, trial_id, every=every, native=native, on_beat=on_beat):
        try:
            yield
        except (Preempted, KeyboardInterrupt) as stop:
            on_stop(stop)
            raise


def is_stale(t: FrozenTrial, *, host: str, grace_s: float, now: float | None = None) -> bool:
    """A RUNNING trial whose worker is gone (pid dead on this host) or silent past the grace period."""
    if t.state != TrialState.RUNNING:
        return False
    attrs = t.user_attrs
    now = time.time() if now is None else now
    if A_PID not in attrs:
        # popped but not yet leased (a worker between its pop and its first attr write)
        started = t.datetime_start.timestamp() if t.datetime_start else now
        return now - started > grace_s
    if attrs.get(A_HOST) == host:
        return not pid_alive(int(attrs[A_PID]))
    return now - float(attrs.get(A_BEAT, 0.0)) > grace_s


def release_stale(study: Any, *, host: str, grace_s: float) -> list[FrozenTrial]:
    """The stale sweep: fail every RUNNING trial whose worker is gone, with outcome `released`.

    Returns the trials this process released (another process may release some first); putting
    a copy back is the caller's business (the queue re-enqueues the run, the tuner the parameters).
    """
    fail_stale_native(study)  # PostgreSQL heartbeat (its callback re-enqueues a copy)
    storage = oa.storage_of(study)
    released = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if not is_stale(t, host=host, grace_s=grace_s):
            continue
        try:
            storage.set_trial_user_attr(oa.trial_id(t), A_OUTCOME, RELEASED)
            if not storage.set_trial_state_values(oa.trial_id(t), state=TrialState.FAIL):
                continue
        except UpdateFinishedTrialError:
            continue  # its worker finished it, or another process released it first
        log.debug("%s trial %d: worker %s is gone; released", study.study_name, t.number,
                  t.user_attrs.get(A_WORKER, "?"))
        released.append(t)
    return released


def fail_stale_native(study: Any) -> None:
    """Optuna's own heartbeat check (RDB storages; a no-op for journal files)."""
    from optuna.storages import fail_stale_trials

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # fail_stale_trials is marked experimental
        fail_stale_trials(study)


def set_attrs(storage: Any, trial_id: int, attrs: dict[str, Any]) -> None:
    """Write the non-None attrs (long strings clipped: storages limit attr size)."""
    for key, value in attrs.items():
        if value is not None:
            storage.set_trial_user_attr(trial_id, key, value[:2000] if isinstance(value, str) else value)


# ---------------------------------------------------------------------------- the worker process
def prepare_process(spec: WorkerSpec) -> RunFn:
    """First thing in a worker process: device, threads, tracking store, signals, logging; returns
    the run function (torch is imported by it later, after the environment is set)."""
    os.environ["CUDA_VISIBLE_DEVICES"] = "" if spec.device == "cpu" else (spec.gpu or spec.device)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(spec.threads)
    if spec.tracking_uri:
        os.environ["MLFLOW_TRACKING_URI"] = spec.tracking_uri
    # Ctrl-C reaches every process of the terminal's group, the launcher forwards its SIGTERM /
    # SIGHUP / SIGUSR1: each asks the run to checkpoint and stop after its current step.
    from orchestrator import stop

    stop.install()
    from orchestrator.log import setup_logging

    setup_logging(quiet=True)  # a worker's warnings (released runs, failures) reach the terminal
    if "torch" in sys.modules:  # the run function uses torch: it read OMP_NUM_THREADS, make sure anyway
        sys.modules["torch"].set_num_threads(spec.threads)
    return spec.run_fn


def stop_requested() -> bool:
    from orchestrator import stop

    return stop.requested() is not None


# ---------------------------------------------------------------------------- the launcher side
def parse_devices(devices: str | None, *, workers: int | None) -> list[str]:
    """`cpu` / `0,1,...` / None (every visible GPU if any, else cpu) -> one device per worker.

    GPU indices are indices into the visible GPUs (`visible_gpus`); one that is not visible is an
    error naming what is (never a silent fall-back to the CPU)."""
    from orchestrator.errors import UserError

    visible = visible_gpus()
    if devices is None or devices.strip() == "":
        base = [str(i) for i in range(len(visible))] if visible else ["cpu"]
    elif devices.strip().lower() == "cpu":
        base = ["cpu"]
    else:
        base = [d.strip() for d in devices.split(",") if d.strip()]
        if not base or not all(d.isdigit() for d in base):
            raise UserError(f"--devices {devices!r}: expected 'cpu' or GPU indices like 0,1")
        missing = [d for d in base if int(d) >= len(visible)]
        if missing:
            raise UserError(f"--devices {devices}: GPU {', '.join(missing)} is not visible here; "
                            f"{describe_visible(visible)}")
    n = workers if workers is not None else (len(base) if base != ["cpu"] else 1)
    if n < 1:
        raise UserError(f"--workers {workers}: need at least 1")
    return [base[i % len(base)] for i in range(n)]


def visible_gpus() -> list[str]:
    """The physical GPUs this process may use, in index order, without importing torch: its
    CUDA_VISIBLE_DEVICES (ids or UUIDs) when set, else the GPUs of its Slurm allocation, else every
    GPU the driver lists."""
    mask = os.environ.get("CUDA_VISIBLE_DEVICES")
    if mask is not None:
        return [d.strip() for d in mask.split(",") if d.strip()]
    from orchestrator.slurm_env import allocated_gpus

    allocated = allocated_gpus()
    if allocated is not None:
        return allocated
    try:
        return [str(i) for i in range(len(list(Path("/proc/driver/nvidia/gpus").iterdir())))]
    except OSError:
        return []


def describe_visible(visible: Sequence[str]) -> str:
    if not visible:
        return "no GPU is visible (use --devices cpu)"
    mask = os.environ.get("CUDA_VISIBLE_DEVICES")
    where = f" (CUDA_VISIBLE_DEVICES={mask})" if mask is not None else ""
    return f"visible: {len(visible)} GPU(s){where}, indices 0-{len(visible) - 1}"


def physical_gpu(device: str, *, visible: Sequence[str] | None = None) -> str | None:
    """The physical GPU (as CUDA_VISIBLE_DEVICES names it) behind a device index; None for the CPU."""
    if device == "cpu":
        return None
    visible = visible_gpus() if visible is None else visible
    return visible[int(device)]


def cpu_threads(workers: int) -> int:
    """The cores split between the workers (GPU workers still use CPU threads)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    # A Slurm task owns --cpus-per-task cores; without a CPU-binding plugin its affinity is the whole node.
    slurm = os.environ.get("SLURM_CPUS_PER_TASK", "")
    if slurm.isdigit() and int(slurm) > 0:
        cores = min(cores, int(slurm))
    return max(1, cores // max(1, workers))


def spawn(target: Callable[..., Any], args: Sequence[tuple[Any, ...]], *, name: str) -> list[mp.process.BaseProcess]:
    """One spawned process per argument tuple: `target(*args[i])`, named `<name>-<i>` (see `run_then_exit`)."""
    ctx = mp.get_context("spawn")  # fork would copy open storage connections and torch threads
    procs = []
    for i, a in enumerate(args):
        p = ctx.Process(target=run_then_exit, args=(target, *a), name=f"{name}-{i}", daemon=False)
        p.start()
        procs.append(p)
    return procs


def run_then_exit(target: Callable[..., Any], *args: Any) -> None:
    """A worker process's body: `target(*args)`, then, once what it wrote is out, `os._exit(0)`.

    A worker's state lives in the stores (trials, MLflow runs, checkpoints), each written and
    committed call by call, so the interpreter's shutdown has nothing left to save; it only tears
    down torch, MLflow and open3d module by module, which took several seconds per worker, all of
    it launch wall time (issue 15). What does need flushing is done first: the progress queue's
    feeder thread, logging, stdio. An exception still takes the normal path (traceback, exit code 1).
    """
    launcher = os.getppid()
    target(*args)
    for a in args:
        if isinstance(a, mp.queues.Queue):  # events put by this process: let the feeder write them out
            a.close()
            if os.getppid() == launcher:
                a.join_thread()
            else:  # re-parented: the launcher is gone and nobody reads; a full pipe would block forever
                a.cancel_join_thread()
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(0)


def gate() -> Any:
    """What workers spawned early wait at (they import torch meanwhile) until the launcher has set
    up what they need: `open_gate` hands each one a value (e.g. the parent run id), or None: stop."""
    return mp.get_context("spawn").Queue()


def open_gate(gate: Any, value: str | None, *, workers: int) -> None:
    for _ in range(workers):
        gate.put(value if value is not None else "")


def wait_gate(gate: Any) -> str | None:
    """The launcher's value; None when it says stop or is gone (a launcher killed before it opened the gate)."""
    import queue as stdlib_queue

    parent = os.getppid()
    while True:
        try:
            value = gate.get(timeout=1.0)
            return value or None
        except stdlib_queue.Empty:
            if os.getppid() != parent or stop_requested():  # the launcher died, or we are told to stop
                return None


def event_queue() -> Any:
    """A queue the workers report progress on (WorkerEvent-like objects)."""
    return mp.get_context("spawn").Queue()


def supervise(procs: Sequence[mp.process.BaseProcess], *, tick: Callable[[list[bool]], None], poll_s: float) -> None:
    """Call `tick(alive flags)` every `poll_s` until every worker has exited (polling also reaps
    them: no zombies), and at once when one exits (the wait is on the process sentinels, so the
    launch ends when its last worker does, not up to `poll_s` later). On Ctrl-C: SIGTERM to the
    live workers (their run is marked interrupted), wait for them, then re-raise."""
    from multiprocessing.connection import wait

    try:
        while True:
            alive = [p.is_alive() for p in procs]
            tick(alive)
            if not any(alive):
                return
            wait([p.sentinel for p, up in zip(procs, alive, strict=True) if up], timeout=poll_s)
    except KeyboardInterrupt as err:
        stop(procs, sig=err.signum if isinstance(err, LauncherStop) else signal.SIGTERM)
        raise


def stop(procs: Sequence[mp.process.BaseProcess], *, join_s: float = JOIN_S, sig: int = signal.SIGTERM) -> None:
    """`sig` (the launcher's own stop signal, else SIGTERM) to the live workers: each checkpoints after
    its current step and exits; wait `join_s` in all, then SIGKILL whatever is left, so that no
    worker outlives its launcher."""
    for p in procs:
        if p.is_alive() and p.pid is not None:
            with contextlib.suppress(OSError):
                os.kill(p.pid, sig)
    deadline = time.monotonic() + join_s
    for p in procs:
        p.join(timeout=max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.is_alive():
            log.warning("worker %s did not stop within %.0f s: killed (its run resumes from its last checkpoint)",
                        p.name, join_s)
            with contextlib.suppress(OSError):
                p.kill()
            p.join(timeout=5)


class LauncherStop(KeyboardInterrupt):
    """A stop signal to the launcher itself (SIGTERM, SIGHUP, SIGUSR1): handled like Ctrl-C, but it
    remembers which signal came, for the exit code (128 + signal) and the message."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def install_launcher_signals() -> None:
    """In the launching process: SIGTERM / SIGHUP / SIGUSR1 raise LauncherStop (once)."""
    def handler(signum: int, frame: Any) -> None:
        for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGUSR1):
            signal.signal(s, _noop)
        raise LauncherStop(signum)

    for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGUSR1):
        signal.signal(s, handler)


def _noop(signum: int, frame: Any) -> None:
    return None
