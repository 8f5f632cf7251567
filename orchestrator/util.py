"""Small helpers every layer uses: close-match hints, flattening nested dicts, atomic file writes.

Pure standard library (no pydantic, no torch): the CLI and the data layer import it at no cost.
"""

from __future__ import annotations

import contextlib
import difflib
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any


def suggest(word: str, choices: Iterable[str]) -> str:
    """`"; did you mean 'X'?"` for the closest choice, case-insensitively ("attn" finds "Attn"); else ""."""
    by_lower = {str(c).lower(): str(c) for c in choices}
    close = difflib.get_close_matches(word.lower(), list(by_lower), n=1, cutoff=0.6)
    return f"; did you mean {by_lower[close[0]]!r}?" if close else ""


def flatten(tree: Mapping[str, Any], *, prefix: str = "") -> dict[str, Any]:
    """{"model": {"saliency": True}, "loss.euc_weight": 0} -> {"model.saliency": True, "loss.euc_weight": 0}.

    A nested mapping is always a section (config values are never mappings); a key that is not a
    string raises TypeError (callers turn it into their own one-line error).
    """
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if not isinstance(key, str):
            raise TypeError(f"key {key!r} must be a string")
        dotted = f"{prefix}.{key}" if prefix else key
        if isinstance(value, Mapping):
            out.update(flatten(value, prefix=dotted))
        else:
            out[dotted] = value
    return out


@contextlib.contextmanager
def atomic_open(path: Path, mode: str = "w", *, public: bool = True) -> Iterator[IO[Any]]:
    """Write `path` all at once: a temp file in the same folder, renamed over `path` when the block
    ends; on any error (or Ctrl-C) the temp file is removed and `path` is left as it was.

    `public`: the file gets mode 0644 like any other output (mkstemp makes it owner-only).
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode=}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode, **({"encoding": "utf-8"} if mode == "w" else {})) as fh:
            yield fh
        if public:
            os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write(path: Path, data: str | bytes | Callable[[IO[bytes]], None], *, public: bool = True) -> Path:
    """Replace `path` with `data` (text, bytes, or a function writing to a binary file) atomically."""
    if isinstance(data, str):
        with atomic_open(path, "w", public=public) as fh:
            fh.write(data)
    elif isinstance(data, bytes):
        with atomic_open(path, "wb", public=public) as fh:
            fh.write(data)
    else:
        with atomic_open(path, "wb", public=public) as fh:
            data(fh)
    return Path(path)


def fsync_folder(folder: Path) -> None:
    """Make a rename or a new name in `folder` durable (or a power cut can bring back the old name)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def pid_alive(pid: int) -> bool:
    """Whether a process of this host exists and is not a zombie (a killed child its parent has not reaped)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, belongs to someone else
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True

