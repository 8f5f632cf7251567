"""orchestrator.workers on a real Optuna journal storage and real processes: leases, the heartbeat,
the stale sweep and the signal handling both the study queue and the tuner rely on."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
from optuna.storages.journal import JournalFileBackend, JournalStorage
from optuna.trial import TrialState

from orchestrator import workers as w

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def study(tmp_path: Path) -> optuna.Study:
    storage = JournalStorage(JournalFileBackend(str(tmp_path / "w.journal")))
    return optuna.create_study(study_name="w", storage=storage)


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_leased_trial_is_live_until_its_pid_dies(study: optuna.Study) -> None:
    trial = study.ask()
    w.lease(study._storage, trial._trial_id, worker="me", host="here", native=False)
    frozen = study._storage.get_trial(trial._trial_id)
    assert frozen.user_attrs[w.A_PID] == os.getpid() and frozen.user_attrs[w.A_WORKER] == "me"
    assert not w.is_stale(frozen, host="here", grace_s=60)
    assert w.release_stale(study, host="here", grace_s=60) == []
    study._storage.set_trial_user_attr(trial._trial_id, w.A_PID, _dead_pid())  # as after kill -9
    [released] = w.release_stale(study, host="here", grace_s=60)
    assert released.number == trial.number
    after = study._storage.get_trial(trial._trial_id)
    assert after.state == TrialState.FAIL and after.user_attrs[w.A_OUTCOME] == w.RELEASED
    assert w.release_stale(study, host="here", grace_s=60) == []  # released once


def test_another_hosts_lease_goes_stale_only_after_the_grace(study: optuna.Study) -> None:
    trial = study.ask()
    w.lease(study._storage, trial._trial_id, worker="far", host="elsewhere", native=False)
    frozen = study._storage.get_trial(trial._trial_id)
    now = frozen.user_attrs[w.A_BEAT]
    assert not w.is_stale(frozen, host="here", grace_s=60, now=now + 59)
    assert w.is_stale(frozen, host="here", grace_s=60, now=now + 61)


def test_heartbeat_thread_refreshes_the_lease(study: optuna.Study) -> None:
    trial = study.ask()
    w.lease(study._storage, trial._trial_id, worker="me", host="here", native=False)
    first = study._storage.get_trial(trial._trial_id).user_attrs[w.A_BEAT]
    with w.heartbeat(study._storage, trial._trial_id, every=0.05, native=False):
        time.sleep(0.4)
    assert study._storage.get_trial(trial._trial_id).user_attrs[w.A_BEAT] > first


def test_pid_alive_sees_a_zombie_as_gone() -> None:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.time() + 10
    while time.time() < deadline and w.pid_alive(proc.pid):  # exits, stays a zombie until waited for
        time.sleep(0.05)
    assert not w.pid_alive(proc.pid)
    proc.wait()
    assert w.pid_alive(os.getpid())


_STOPPABLE = (
    "import signal, sys, time\n"
    "from orchestrator import stop\n"
    "stop.install()\n"
    "print('ready', flush=True)\n"
    "try:\n"
    # Short sleeps, as a training loop's steps: a process-directed signal may land on a BLAS pool
    # thread, and then only wakes the main thread at its next bytecode.
    "    for step in range(300):\n"
    "        time.sleep(0.1)\n"
    "        if stop.requested():\n"
    "            time.sleep(0.5)  # the checkpoint, during which the second signal arrives\n"
    "            print('stopped after step', step, stop.requested(), flush=True)\n"
    "            sys.exit(0)\n"
    "    print('never stopped', flush=True)\n"
    "except KeyboardInterrupt:\n"
    "    print('interrupted at once', flush=True)\n"
)


def _stoppable() -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-c", _STOPPABLE], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    time.sleep(0.2)  # inside the loop
    return proc


def test_the_launchers_sigterm_after_the_terminals_sigint_is_one_graceful_stop() -> None:
    """The terminal's SIGINT and the launcher's forwarded SIGTERM arrive together: the first asks for
    a stop at the next step, the second does not cut the checkpoint short; no race error."""
    for _ in range(3):  # the race needs both signals pending at once: try it a few times
        proc = _stoppable()
        os.kill(proc.pid, signal.SIGINT)
        os.kill(proc.pid, signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0 and "stopped after step" in out and "stopped by SIGINT" in out, (out, err)
        assert "race condition" not in err and "Traceback" not in err, err


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGUSR1])
def test_a_scheduler_signal_asks_for_a_stop_at_the_next_step(sig: signal.Signals) -> None:
    proc = _stoppable()
    os.kill(proc.pid, sig)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0 and f"stopped by {sig.name}" in out, (out, err)


def test_ctrl_c_twice_interrupts_at_once() -> None:
    proc = _stoppable()
    os.kill(proc.pid, signal.SIGINT)
    time.sleep(0.2)  # inside the "checkpoint"
    os.kill(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert "interrupted at once" in out and "stopped after step" not in out, (out, err)


def test_gpu_indices_map_into_the_visible_mask(monkeypatch: pytest.MonkeyPatch) -> None:
    """A worker given device 1 under CUDA_VISIBLE_DEVICES=2,3 gets physical GPU 3; an index past the
    mask is an error naming what is visible."""
    from orchestrator.errors import UserError

    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "2,3")
    assert w.visible_gpus() == ["2", "3"]
    assert w.parse_devices(None, workers=None) == ["0", "1"]
    assert [w.physical_gpu(d) for d in w.parse_devices("0,1", workers=4)] == ["2", "3", "2", "3"]
    with pytest.raises(UserError, match=r"GPU 3 is not visible.*CUDA_VISIBLE_DEVICES=2,3.*indices 0-1"):
        w.parse_devices("3", workers=None)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    with pytest.raises(UserError, match="no GPU is visible"):
        w.parse_devices("0", workers=None)


def test_slurm_allocation_gives_the_gpus_when_no_mask_is_set(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    monkeypatch.setenv("SLURM_JOB_ID", "77")
    monkeypatch.setenv("SLURM_JOB_GPUS", "4,6")
    monkeypatch.setenv("SLURM_STEP_GPUS", "4,6")
    assert w.visible_gpus() == ["4", "6"]
    assert w.physical_gpu("1") == "6"


@pytest.mark.parametrize("devices, workers, expected", [(None, 2, None), ("cpu", 3, ["cpu"] * 3)])
def test_devices_and_threads_split_the_machine(devices: str | None, workers: int, expected: list[str] | None,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")  # no GPU visible: every worker on the CPU
    slots = w.parse_devices(devices, workers=workers)
    assert slots == (expected or ["cpu"] * workers)
    assert w.cpu_threads(len(slots)) == max(1, len(os.sched_getaffinity(0)) // len(slots))


# --------------------------------------------------------------------------- leaving the process
def test_a_spawned_worker_flushes_its_events_then_exits_without_the_interpreter_shutdown(tmp_path: Path) -> None:
    """run_then_exit: every event the worker put arrives, exit code 0, and the interpreter's own
    shutdown (atexit handlers, module teardown: seconds with torch loaded) is skipped."""
    import queue as stdlib_queue

    import workers_targets

    events = w.event_queue()
    marker = tmp_path / "atexit-ran"
    [proc] = w.spawn(workers_targets.put_events_then_return, [(events, 500, str(marker))], name="t")
    got = []
    while len(got) < 500:
        try:
            got.append(events.get(timeout=60)["n"])
        except stdlib_queue.Empty:
            break
    proc.join(timeout=60)
    assert got == list(range(500))
    assert proc.exitcode == 0 and not marker.exists()

    [failing] = w.spawn(workers_targets.raise_error, [(events,)], name="t")
    failing.join(timeout=60)
    assert failing.exitcode == 1  # an exception still takes the normal path


def test_a_slurm_task_splits_its_own_cpus_not_the_nodes(monkeypatch: pytest.MonkeyPatch) -> None:
    cores = len(os.sched_getaffinity(0))
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", "1")
    assert w.cpu_threads(1) == 1
    monkeypatch.delenv("SLURM_CPUS_PER_TASK")
    assert w.cpu_threads(1) == cores
