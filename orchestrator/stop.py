"""Graceful stops: a signal asks the run to stop at the next optimiser step, not at once.

Schedulers stop jobs with signals (SIGTERM from `scancel`, preemption and the time limit; a warning
signal such as SIGUSR1 shortly before the limit; SIGHUP when a terminal closes; SIGINT on Ctrl-C).
A KeyboardInterrupt raised wherever the signal lands could cut an optimiser step in half and would
lose everything since the last epoch checkpoint, which for the paper preset is hours. So a worker's
first signal only *requests* a stop; the training loop looks at the request after every optimiser
step and at every epoch boundary, writes a checkpoint of exactly where it is and raises
`Preempted`. The run stays resumable: the next worker, on any host, continues from that step.

A second SIGINT (Ctrl-C pressed again) is the way out of a step that takes too long: it raises
KeyboardInterrupt at once. A repeated SIGTERM is ignored: the launcher forwards its own stop as a
SIGTERM after the terminal's SIGINT already reached the worker, and the scheduler's SIGKILL after
its grace period is the hard stop.
"""

from __future__ import annotations

import signal
import time
from typing import Any

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGUSR1)

_state: dict[str, Any] = {"reason": None, "signum": None, "at": 0.0}


class Preempted(BaseException):  # noqa: N818 (an event, not an error: the run is resumable)
    """Training stopped on request after writing a resumable checkpoint (`last.pt`).

    A BaseException, like KeyboardInterrupt: no `except Exception` on the way up (a run function's
    error handling, a best-effort block) may take it for a failure."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def request(reason: str, *, signum: int | None = None) -> None:
    """Ask the current run to stop at the next optimiser step (idempotent: the first reason stays)."""
    if _state["reason"] is None:
        _state.update(reason=reason, signum=signum, at=time.time())


def requested() -> str | None:
    """Why a stop was requested, or None."""
    return _state["reason"]


def requested_signal() -> int | None:
    return _state["signum"]


def reset() -> None:
    _state.update(reason=None, signum=None, at=0.0)


def check(where: str) -> None:
    """Raise Preempted when a stop was requested (call it only where a checkpoint was just written)."""
    if _state["reason"] is not None:
        raise Preempted(f"{_state['reason']} ({where})")


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def _handler(signum: int, frame: Any) -> None:
    if _state["reason"] is None:
        request(f"stopped by {signal_name(signum)}", signum=signum)
        return
    if signum == signal.SIGINT and _state["signum"] == signal.SIGINT:
        # Ctrl-C twice: the user does not want to wait for the step to end.
        for s in STOP_SIGNALS:
            signal.signal(s, _ignore)
        raise KeyboardInterrupt
    # Any other repeat (the launcher's SIGTERM after the terminal's SIGINT): already stopping.


def _ignore(signum: int, frame: Any) -> None:
    # A Python no-op rather than SIG_IGN: a signal already pending when the handler changes would
    # otherwise surface as "OSError: Signal 15 ignored due to race condition".
    return None


def install() -> None:
    """Make the stop signals graceful in this process (a worker; never the CLI's own `train`)."""
    for s in STOP_SIGNALS:
        signal.signal(s, _handler)
