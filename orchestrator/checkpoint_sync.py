"""Checkpoints that follow a run to another host, through the MLflow artifact store.

Without a shared filesystem a run folder lives on one node; a run preempted there and taken over
by a worker on another node would start again from scratch. So the resumable checkpoint
(`last.pt`) and the model selected on validation so far (`best.pt`) are also uploaded as the run's
artifacts `checkpoints/last.pt` and `checkpoints/best.pt` (replacing the ones before: one copy
each, not a pile), at every stop and every `every_s` seconds of training, with their SHA-256, size
and epoch as the tags `i2ploc.last_checkpoint` / `i2ploc.best_checkpoint`. A worker about to run a
config whose folder holds no readable checkpoint asks the store for the newest unfinished run of
that config, downloads both, and uses them only if sizes and hashes match the tags and both load
with `weights_only` as checkpoints of the same config and run.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path

from orchestrator import tags as T
from orchestrator import tracking
from orchestrator.train.checkpoint import LAST, load_checkpoint, load_resumable
from orchestrator.train.checkpoint import load_weights as torch_load

log = logging.getLogger(__name__)

ARTIFACT_DIR = "checkpoints"
LAST_ARTIFACT = f"{ARTIFACT_DIR}/{LAST}"
BEST = "best.pt"
FILES = ((LAST, T.LAST_CHECKPOINT), (BEST, T.BEST_CHECKPOINT))  # the order they are uploaded and checked in
_TAG = re.compile(r"sha256=(?P<sha>[0-9a-f]{64}) size=(?P<size>\d+) epoch=(?P<epoch>\d+)")


def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class CheckpointSync:
    """The training loop's checkpoint hook: uploads `last.pt` at a stop and every `every_s` seconds."""

    def __init__(self, tracker: tracking.RunTracker, *, every_s: float | None) -> None:
        self.tracker = tracker
        self.every_s = every_s
        self.last_upload = time.monotonic()
        self.uploads = 0

    def __call__(self, path: Path, stopping: bool) -> None:
        due = self.every_s is not None and time.monotonic() - self.last_upload >= self.every_s
        if stopping or due:
            self.upload(path)

    def upload(self, path: Path) -> bool:
        """Best effort: a store that is down must not cost the run (the local file still resumes it)."""
        if isinstance(self.tracker, tracking.NullTracker) or not path.is_file():
            return False
        try:
            # best.pt first: once last.pt's tag is new, a fetch finds a best.pt at least as new
            for name, tag_key in reversed(FILES):
                file = path.parent / name
                if not file.is_file():
                    continue
                epoch = int(torch_load(file).get("epoch", 0))
                tag = f"sha256={file_digest(file)} size={file.stat().st_size} epoch={epoch}"
                self.tracker.log_artifact(file, artifact_path=ARTIFACT_DIR)
                self.tracker.set_tags({tag_key: tag})  # after the file: a tag never names a missing upload
        except Exception:
            log.warning("could not upload the checkpoint %s to the artifact store", path, exc_info=True)
            return False
        self.last_upload = time.monotonic()
        self.uploads += 1
        return True


def fetch_if_missing(run_dir: Path, *, experiment: str, identity: Mapping[str, str],
                     data_digest: str | None) -> str | None:
    """Put the newest unfinished run's uploaded checkpoint into `run_dir/last.pt` when the folder has
    no readable one. Returns the run id it came from, or None (nothing to fetch, or it failed checks)."""
    if load_resumable(run_dir) is not None:
        return None
    try:
        runs = tracking.find_runs(experiment=experiment, tags=dict(identity))
    except Exception:
        log.warning("could not ask the tracking store for a checkpoint of %s", dict(identity), exc_info=True)
        return None
    candidates = [r for r in runs if r.status != "FINISHED" and T.LAST_CHECKPOINT in r.tags
                  and (data_digest is None or r.data_digest in (None, data_digest))]
    for r in reversed(candidates):  # newest first
        got = _download_verified(r.run_id, tags=r.tags, run_dir=run_dir, config_hash=identity.get(T.CONFIG_HASH))
        if got:
            return r.run_id
    return None


def _download_verified(run_id: str, *, tags: Mapping[str, str], run_dir: Path, config_hash: str | None) -> bool:
    run_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=run_dir, prefix=".fetch-") as tmp:
        got = {}
        for name, tag_key in FILES:
            if tag_key not in tags:
                if name == LAST:
                    return False
                continue  # a run stopped before it validated once has no best.pt yet
            path = _one_verified(run_id, name=name, tag=tags[tag_key], dst=Path(tmp))
            if path is None:
                return False
            ckpt = load_checkpoint(path) if name == LAST else torch_load(path)
            if ckpt.get("mlflow_run_id") != run_id or (name == LAST and config_hash
                                                        and ckpt.get("config_hash") != config_hash):
                log.warning("run %s: the downloaded %s belongs to another config or run; not used", run_id, name)
                return False
            got[name] = path
        for name, path in got.items():
            os.replace(path, run_dir / name)
    # a warning: it is what a task's log must show about a run that moved hosts (workers log warnings)
    log.warning("resuming run %s from its checkpoint in the artifact store (%s)", run_id, tags[T.LAST_CHECKPOINT])
    return True


def _one_verified(run_id: str, *, name: str, tag: str, dst: Path) -> Path | None:
    """The artifact `checkpoints/NAME` downloaded, when it matches its tag and loads with weights_only."""
    m = _TAG.fullmatch(tag.strip())
    if not m:
        log.warning("run %s: checkpoint tag %r is malformed; not used", run_id, tag)
        return None
    try:
        path = tracking.download_artifact(run_id, f"{ARTIFACT_DIR}/{name}", dst=dst)
    except Exception as err:
        log.warning("run %s: its %s could not be downloaded (%s)", run_id, name, str(err).splitlines()[0][:200])
        return None
    size, sha = path.stat().st_size, file_digest(path)
    if size != int(m["size"]) or sha != m["sha"]:
        log.warning("run %s: the downloaded %s does not match its tag (size %d vs %s, sha256 %s vs %s); not used",
                    run_id, name, size, m["size"], sha[:12], m["sha"][:12])
        return None
    try:
        torch_load(path)  # weights_only: an untrusted file
    except Exception as err:
        log.warning("run %s: the downloaded %s does not load (%s); not used", run_id, name, type(err).__name__)
        return None
    return path
