"""Raw KITTI-360 / KITTI odometry -> the prepared dataset format (see the contracts / datasets.py).

DIR/dataset.yaml, DIR/<seq>/index.csv, DIR/<seq>/images/<frame:010d>.png, DIR/<seq>/submaps/<frame:010d>.bin.

Everything is written into a temporary folder first and moved into place at the end (see
_AtomicDir), so an error (a DataError naming the file) leaves nothing half-written. Frames
lacking a pose, a scan or an image are left out and listed in dataset.yaml `skipped` with the
reason; a malformed file is an error, not a skip.

Sequences are independent, so each is prepared by its own job (`workers` spawned processes,
each writing its sequence folder into the staging folder); the parent lists the frames, gathers
the index rows and skips in sequence order and writes dataset.yaml, so the bytes do not depend
on `workers`.
"""

from __future__ import annotations

import csv
import logging
import multiprocessing
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

import cv2
import numpy as np
import yaml

from orchestrator.data import kitti, kitti360
from orchestrator.data.format import FORMAT, SPLITS
from orchestrator.data.splits import assign_roles
from orchestrator.data.stitch import FISHEYE_NAMES, rig_stitch_maps, stitch
from orchestrator.data.submaps import SubmapParams, build_submaps
from orchestrator.errors import DataError

log = logging.getLogger(__name__)

Panorama = Literal["rendered", "stitch", "perspective"]

# KITTI-360 sequences by number, after the paper: training drives, and evaluation on 0000
# (urban), 0003 (highway), 0018 (urban generalisation). The paper reports 0007 too; it is the
# one held out for validation here, since checkpoints must not be selected on a reported test.
# The paper trains on part of 0000 and tests on the rest; splits are per sequence here, so all of
# 0000 is test (pass `splits` to choose otherwise).
KITTI360_SPLITS: dict[str, str] = {
    "0002": "train", "0004": "train", "0005": "train", "0006": "train", "0009": "train", "0010": "train",
    "0007": "val", "0000": "test", "0003": "test", "0018": "test",
}
# KITTI odometry, after the paper: train 03-10, evaluate on 00. 02 (unused by the paper) validates.
KITTI_SPLITS: dict[str, str] = {"00": "test", "02": "val", **{f"{i:02d}": "train" for i in range(3, 11)}}

PANORAMA_SIZE = (512, 1024)
KITTI_IMAGE_SIZE = (368, 1232)  # [paper] image_2 resized to this (the sequences differ by a few pixels)


@dataclass
class _Sequence:
    name: str
    split: str
    rows: list[dict[str, Any]] = field(default_factory=list)


@dataclass(frozen=True)
class PrepareReport:
    out: Path
    sequences: dict[str, dict[str, Any]]  # name -> {"split", "frames", "queries"}
    skipped: list[dict[str, Any]]


# --------------------------------------------------------------------------- shared plumbing


def _sequence_number(name: str) -> str:
    """2013_05_28_drive_0003_sync -> 0003 (other names unchanged)."""
    return name.split("_")[-2] if name.count("_") >= 2 else name


def _kitti360_split(name: str, *, splits: Mapping[str, str] | None, all_names: list[str], synthetic: bool) -> str | None:
    """The split of a sequence: from `splits` (full name or 4-digit number), else the paper's
    mapping for real KITTI-360; synthetic roots (which reuse KITTI-360's names) and unknown names
    go by position, as `data synth` does: last -> test, second to last -> val, rest -> train."""
    number = _sequence_number(name)
    if splits is not None:
        return splits.get(name, splits.get(number))
    if not synthetic and number in KITTI360_SPLITS:
        return KITTI360_SPLITS[number]
    others = [n for n in all_names if synthetic or _sequence_number(n) not in KITTI360_SPLITS]
    from_end = len(others) - 1 - others.index(name)
    return "test" if from_end == 0 else "val" if from_end == 1 and len(others) >= 3 else "train"


def _check_splits(splits: Mapping[str, str] | None, *, names: list[str], root: Path) -> None:
    known = set(names) | {_sequence_number(n) for n in names}
    for name, split in (splits or {}).items():
        if split not in SPLITS:
            raise DataError(f"split of sequence {name!r} must be one of {', '.join(SPLITS)}, got {split!r}")
        if name not in known:
            raise DataError(f"{root}: no sequence {name!r} (found: {', '.join(names)})")


def _resize(image: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    if size is None or image.shape[:2] == tuple(size):
        return image
    return cv2.resize(image, (size[1], size[0]), interpolation=cv2.INTER_AREA)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise DataError(f"{path}: could not write image")


def _write_index(path: Path, rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["frame", "east", "north", "role", "image", "submap"])
        writer.writeheader()
        for row in rows:
            writer.writerow({**row, "east": f"{row['east']:.4f}", "north": f"{row['north']:.4f}"})


class _AtomicDir:
    """Staging folder for the prepared files, moved into `out` by commit(); removed on any error.

    A new `out` is the renamed staging folder (atomic). An existing `out` (e.g. `data synth`
    prepares beside its raw/ folder) gets the staged sequence folders moved in, with the old
    dataset.yaml removed first and the new one moved in last: a crash in between leaves a folder
    that is visibly not prepared, never a mix passing for a dataset.
    """

    def __init__(self, *, out: Path, overwrite: bool) -> None:
        if out.exists() and not out.is_dir():
            raise DataError(f"{out}: exists and is not a folder")
        if (out / "dataset.yaml").exists() and not overwrite:
            raise DataError(f"{out}: already holds a prepared dataset (choose another --out or pass --overwrite)")
        self.out = out
        self.in_place = out.exists()
        parent = out if self.in_place else out.parent
        parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(dir=parent, prefix=f".{out.name}.prepare-"))

    def commit(self) -> None:
        if not self.in_place:
            os.replace(self.tmp, self.out)
            return
        old_meta = self.out / "dataset.yaml"
        old_sequences: list[str] = []
        if old_meta.exists():
            try:
                old_sequences = list((yaml.safe_load(old_meta.read_text()) or {}).get("sequences") or {})
            except (OSError, yaml.YAMLError, AttributeError):
                old_sequences = []
            old_meta.unlink()
        staged = [p for p in self.tmp.iterdir() if p.name != "dataset.yaml"]
        staged_names = {p.name for p in staged}
        for name in {*map(str, old_sequences), *staged_names}:
            if Path(name).name != name or name in ("", ".", ".."):
                continue  # only plain folder names directly inside out
            target = self.out / name
            if name in staged_names or (target / "index.csv").exists():
                shutil.rmtree(target, ignore_errors=True)
        for p in staged:
            os.replace(p, self.out / p.name)
        os.replace(self.tmp / "dataset.yaml", old_meta)
        self.tmp.rmdir()

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)


_Job = TypeVar("_Job")
_Result = TypeVar("_Result")


def default_workers() -> int:
    """The CPUs this process may run on (cgroup/affinity aware, unlike os.cpu_count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _init_worker(level: int, threads: int) -> None:
    # A spawned worker starts without the parent's logging set-up; keep its level so the
    # warnings of a sequence (e.g. no ground plane found) still reach the terminal.
    import open3d as o3d

    from orchestrator.log import setup_logging

    setup_logging(quiet=level >= logging.WARNING, verbose=level <= logging.DEBUG)
    o3d.utility.set_max_threads(threads)  # the workers share the CPUs: no oversubscription


def _run_jobs(fn: Callable[[_Job], _Result], jobs: Sequence[_Job], *, workers: int | None) -> list[_Result]:
    """fn over jobs, in order: in this process for workers 0/1 (or one job), else in a spawn pool.

    An error in a job (a DataError naming a file) is re-raised here as it is; the jobs still
    running are waited for, the pending ones cancelled, so that the caller's staging folder can
    be removed with no worker writing into it any more.
    """
    n = min(len(jobs), default_workers() if workers is None else max(workers, 1))
    if n <= 1:
        return [fn(job) for job in jobs]
    # spawn, not fork: open3d's thread pool may already be running in this process.
    ctx = multiprocessing.get_context("spawn")
    level = logging.getLogger().getEffectiveLevel()
    threads = max(1, default_workers() // n)
    with ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_init_worker,
                             initargs=(level, threads)) as pool:
        futures = [pool.submit(fn, job) for job in jobs]
        try:
            return [f.result() for f in futures]
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise


def _finish(
    *, staging: _AtomicDir, source: str, image_size: tuple[int, int], sequences: list[_Sequence],
    skipped: list[dict[str, Any]],
) -> PrepareReport:
    kept = [s for s in sequences if s.rows]
    if not kept:
        reasons = "; ".join(sorted({str(s.get("reason")) for s in skipped})[:3]) or "no sequences"
        raise DataError(f"nothing to prepare: no frame has a pose, a scan and an image ({reasons})")
    for seq in kept:
        _write_index(staging.tmp / seq.name / "index.csv", seq.rows)
    meta = {
        "format": FORMAT,
        "source": source,
        "image_size": [int(image_size[0]), int(image_size[1])],
        "sequences": {s.name: {"split": s.split, "frames": len(s.rows)} for s in kept},
        "skipped": skipped,
    }
    (staging.tmp / "dataset.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    staging.commit()
    for line in skipped_lines(skipped):
        log.warning("skipped %s", line)
    summary = {
        s.name: {"split": s.split, "frames": len(s.rows), "queries": sum(r["role"] == "query" for r in s.rows)}
        for s in kept
    }
    return PrepareReport(out=staging.out, sequences=summary, skipped=skipped)


SKIPPED_SHOWN = 3  # per reason, the console names the frames of this many sequences; dataset.yaml lists all


def skipped_lines(skipped: Sequence[Mapping[str, Any]], *, limit: int = SKIPPED_SHOWN) -> list[str]:
    """One console line per skipped sequence (`SEQUENCE: reason`) and one per reason frames were
    skipped for: `N frames: reason (SEQ frames 0-1, 7; SEQ2 frame 3 and K more sequences)`, the
    frames of the first `limit` sequences named (a standing start without poses in every sequence
    is one line, not one per frame)."""
    lines, frames = [], {}
    for item in skipped:
        where, reason = str(item.get("sequence", "?")), str(item.get("reason", "no reason recorded"))
        if item.get("frame") is None:
            lines.append(f"{where}: {reason}")
        else:
            frames.setdefault(reason, {}).setdefault(where, []).append(int(item["frame"]))
    for reason, per_seq in frames.items():
        n = sum(len(f) for f in per_seq.values())
        named = [f"{seq} frame{'s' if len(f) > 1 else ''} {_ranges(f)}" for seq, f in list(per_seq.items())[:limit]]
        more = len(per_seq) - limit
        tail = f" and {more} more sequence{'s' if more > 1 else ''}" if more > 0 else ""
        lines.append(f"{n} frame{'s' if n > 1 else ''}: {reason} ({'; '.join(named)}{tail}; all in dataset.yaml "
                     "`skipped`)")
    return lines


def _ranges(frames: Sequence[int]) -> str:
    """Frame numbers as sorted ranges: [7, 0, 1, 2] -> "0-2, 7"."""
    runs: list[list[int]] = []  # [first, last] of each run of consecutive frames
    for f in sorted(set(frames)):
        if runs and f == runs[-1][1] + 1:
            runs[-1][1] = f
        else:
            runs.append([f, f])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


@dataclass
class _SequenceResult:
    """What a sequence's job hands back to the parent: its index rows and the frames it dropped."""

    rows: list[dict[str, Any]]
    skipped: list[dict[str, Any]]


def _write_sequence(
    *, folder: Path, name: str, frames: list[int], positions: dict[int, np.ndarray],
    image_of: Callable[[int], np.ndarray], submaps: Iterator[tuple[int, np.ndarray]],
) -> _SequenceResult:
    """Write images + submaps of `frames` (travel order) into folder/<name> -> the rows of the
    index (roles by 3 m of travel) and the frames skipped for an empty submap."""
    base = folder / name
    (base / "images").mkdir(parents=True)
    (base / "submaps").mkdir()
    wanted = set(frames)
    written: list[int] = []
    skipped: list[dict[str, Any]] = []
    for frame, submap in submaps:
        if frame not in wanted:
            continue  # a scan that only contributes to the map (it has no image)
        if len(submap) == 0:
            skipped.append({"sequence": name, "frame": frame, "reason": "empty submap (no map point within 20 m)"})
            continue
        submap.astype(np.float32).tofile(base / "submaps" / f"{frame:010d}.bin")
        _write_png(base / "images" / f"{frame:010d}.png", image_of(frame))
        written.append(frame)
    if not written:
        return _SequenceResult(rows=[], skipped=skipped)
    roles = assign_roles(positions=np.stack([positions[f] for f in written]))
    rows = [{
        "frame": frame, "east": float(positions[frame][0]), "north": float(positions[frame][1]), "role": role,
        "image": f"{name}/images/{frame:010d}.png", "submap": f"{name}/submaps/{frame:010d}.bin",
    } for frame, role in zip(written, roles, strict=True)]
    return _SequenceResult(rows=rows, skipped=skipped)


@dataclass
class _Planned:
    """A sequence as the parent lists it: what it skipped while listing, and its job (if any frame is left)."""

    seq: _Sequence
    skipped: list[dict[str, Any]]
    job: Any = None


def _gather(planned: list[_Planned], *, fn: Callable[[Any], _SequenceResult], workers: int | None,
            skipped: list[dict[str, Any]]) -> list[_Sequence]:
    """Run the jobs of `planned`, then fill rows and `skipped` in sequence order (as a single
    process would: a sequence's listing skips, then its empty submaps)."""
    with_job = [p for p in planned if p.job is not None]
    results = dict(zip((id(p) for p in with_job), _run_jobs(fn, [p.job for p in with_job], workers=workers),
                       strict=True))
    for p in planned:
        skipped.extend(p.skipped)
        result = results.get(id(p))
        if result is None:
            continue
        p.seq.rows.extend(result.rows)
        skipped.extend(result.skipped)
        log.info("%s (%s): %d frames, %d queries", p.seq.name, p.seq.split, len(result.rows),
                 sum(r["role"] == "query" for r in result.rows))
    return [p.seq for p in planned]


# --------------------------------------------------------------------------- KITTI-360


class _Kitti360Images:
    """Where a frame's image comes from and how it becomes the stored one, per panorama mode."""

    def __init__(self, *, layout: kitti360.Kitti360Layout, mode: Panorama, image_size: tuple[int, int] | None,
                 cam_to_pose: Mapping[str, np.ndarray]) -> None:
        calib = layout.calibration
        self.layout, self.mode = layout, mode
        self.input_size: tuple[int, int] | None = None  # expected size of the files read
        self.out_size: tuple[int, int] | None = tuple(image_size) if image_size else None
        if mode == "perspective":
            persp = kitti360.read_perspective(path=calib / "perspective.txt")
            self.input_size = (persp.height, persp.width)
            self.out_size = self.out_size or self.input_size
        elif mode == "stitch":
            fisheyes = {n: kitti360.read_fisheye_yaml(path=calib / f"{n}.yaml") for n in FISHEYE_NAMES}
            self.out_size = self.out_size or PANORAMA_SIZE
            self.maps = rig_stitch_maps(fisheyes=fisheyes, cam_to_pose=cam_to_pose, size=self.out_size)  # once
        elif mode != "rendered":  # rendered: the first panorama read fixes the input size
            raise ValueError(f"panorama must be rendered, stitch or perspective, got {mode=}")

    def paths(self, seq: str, frame: int) -> list[Path]:
        if self.mode == "perspective":
            return [self.layout.perspective_image(seq, frame)]
        if self.mode == "stitch":
            return [self.layout.fisheye_image(seq, frame, camera=n[-2:]) for n in FISHEYE_NAMES]
        return [self.layout.panorama_image(seq, frame)]

    def load(self, seq: str, frame: int) -> np.ndarray:
        paths = self.paths(seq, frame)
        if self.mode == "stitch":
            fish = [kitti360.read_image(path=p, size=(c.height, c.width))
                    for p, c in zip(paths, self.maps.cameras, strict=True)]
            return stitch(images=fish, maps=self.maps)
        img = kitti360.read_image(path=paths[0], size=self.input_size)
        if self.input_size is None:  # rendered: every later panorama must match the first one
            self.input_size = img.shape[:2]
            self.out_size = self.out_size or self.input_size
        return _resize(img, self.out_size)


def prepare_kitti360(
    *,
    root: Path,
    out: Path,
    panorama: Panorama = "stitch",
    splits: Mapping[str, str] | None = None,
    image_size: tuple[int, int] | None = None,
    overwrite: bool = False,
    params: SubmapParams | None = None,
    workers: int | None = None,
) -> PrepareReport:
    """KITTI-360 tree at `root` -> prepared dataset at `out`.

    panorama: "stitch" (image_02 + image_03 fisheyes -> equirectangular, the paper's input),
    "rendered" (the panoramas a synthetic root ships under data_2d_pano), "perspective"
    (rectified image_00, the only camera of the real sample). image_size: (H, W) of the stored
    images; None = 512 x 1024 for stitched panoramas, the files' own size otherwise.
    splits: sequence (full name or 4-digit number) -> train/val/test; only those are prepared.
    None = the paper's mapping (KITTI360_SPLITS) for real data, by position for synthetic roots.
    workers: processes preparing sequences side by side (None: one per available CPU; 0 or 1:
    all in this process); the output does not depend on it.
    """
    params = params or SubmapParams()
    layout = kitti360.Kitti360Layout(root=Path(root))
    names = layout.sequences()
    _check_splits(splits, names=names, root=layout.root)
    calib = layout.calibration
    cam_to_pose = kitti360.read_cam_to_pose(path=calib / "calib_cam_to_pose.txt")
    if "image_00" not in cam_to_pose:
        raise DataError(f"{calib / 'calib_cam_to_pose.txt'}: missing entry 'image_00'")
    cam_to_velo = kitti360.read_cam_to_velo(path=calib / "calib_cam_to_velo.txt")
    images = _Kitti360Images(layout=layout, mode=panorama, image_size=image_size, cam_to_pose=cam_to_pose)
    source = _source_of(layout.root)

    staging = _AtomicDir(out=Path(out), overwrite=overwrite)
    try:
        planned: list[_Planned] = []
        for name in names:
            split = _kitti360_split(name, splits=splits, all_names=names, synthetic=source == "synthetic")
            if split is None:
                log.info("%s: not in the given splits, left out", name)
                continue
            item = _Planned(seq=_Sequence(name=name, split=split), skipped=[])
            planned.append(item)
            pose_file = layout.poses(name)
            if not pose_file.is_file():
                item.skipped.append({"sequence": name, "reason": f"no poses file ({pose_file.relative_to(layout.root)})"})
                continue
            poses = kitti360.read_poses(path=pose_file)
            scans = set(kitti360.frames_in(folder=layout.velodyne_dir(name), suffix=".bin"))
            on_disk = set(kitti360.frames_in(folder=images.paths(name, 0)[0].parent, suffix=".png"))
            # Frames are the scans and images on disk; poses without either are not frames.
            frames: list[int] = []
            for f in sorted(scans | on_disk):
                missing = [what for what, ok in (("pose", f in poses), ("scan", f in scans)) if not ok]
                missing += [f"image {p.relative_to(layout.root)}" for p in images.paths(name, f) if not p.is_file()]
                if missing:
                    item.skipped.append({"sequence": name, "frame": f, "reason": "no " + ", no ".join(missing)})
                else:
                    frames.append(f)
            if not frames:
                continue
            if images.mode == "rendered" and images.input_size is None:
                # The first panorama fixes the size every later one must have; read it here, so
                # that each job (in its own process) checks against the same size.
                images.load(name, frames[0])
            # Every posed scan builds the map, also those without an image.
            item.job = _Kitti360Job(
                folder=staging.tmp, name=name, frames=frames, images=images, params=params,
                velo_to_world={f: kitti360.velo_to_world(pose=poses[f], cam_to_pose=cam_to_pose["image_00"],
                                                         cam_to_velo=cam_to_velo)
                               for f in sorted(scans & poses.keys())},
                positions={f: poses[f][:2, 3] for f in frames},  # world (x, y) of the IMU: east, north
            )
        if images.out_size is None:
            raise DataError(f"{root}: no panorama found under {kitti360.PANORAMA_DIR}")
        skipped: list[dict[str, Any]] = []
        sequences = _gather(planned, fn=_prepare_kitti360_sequence, workers=workers, skipped=skipped)
        return _finish(staging=staging, source=source, image_size=images.out_size, sequences=sequences,
                       skipped=skipped)
    except BaseException:
        staging.abort()
        raise


@dataclass(frozen=True)
class _Kitti360Job:
    """One sequence's work, picklable for a spawned worker."""

    folder: Path  # the staging folder; the job writes folder/<name>
    name: str
    frames: list[int]  # frames with a pose, a scan and an image, in travel order
    images: _Kitti360Images
    params: SubmapParams
    velo_to_world: dict[int, np.ndarray]  # every posed scan (they all build the map), in frame order
    positions: dict[int, np.ndarray]


def _prepare_kitti360_sequence(job: _Kitti360Job) -> _SequenceResult:
    layout = job.images.layout
    map_scans = ((f, kitti360.read_velodyne(path=layout.velodyne(job.name, f)), T) for f, T in job.velo_to_world.items())
    return _write_sequence(folder=job.folder, name=job.name, frames=job.frames, positions=job.positions,
                           image_of=lambda f: job.images.load(job.name, f),
                           submaps=build_submaps(scans=map_scans, params=job.params))


def _source_of(root: Path) -> str:
    """KITTI-360 has no panoramas: a root with the rendered ones is `i2ploc data synth` output."""
    return "synthetic" if (Path(root) / kitti360.PANORAMA_DIR).is_dir() else "kitti360"


# --------------------------------------------------------------------------- KITTI odometry


def prepare_kitti(
    *,
    root: Path,
    out: Path,
    splits: Mapping[str, str] | None = None,
    image_size: tuple[int, int] | None = KITTI_IMAGE_SIZE,
    overwrite: bool = False,
    workers: int | None = None,
) -> PrepareReport:
    """KITTI odometry at `root` -> prepared dataset: image_2 as images, each raw Velodyne scan as
    its frame's "submap" (the paper's protocol uses raw frames), planar (x, z) of the Velodyne in
    the first camera frame. Sequences without poses (11-21) are left out and reported.
    workers: processes preparing sequences side by side (None: one per available CPU; 0 or 1:
    all in this process)."""
    layout = kitti.KittiLayout(root=Path(root))
    names = layout.sequences()
    _check_splits(splits, names=names, root=layout.root)
    mapping = dict(KITTI_SPLITS if splits is None else splits)
    staging = _AtomicDir(out=Path(out), overwrite=overwrite)
    try:
        planned: list[_Planned] = []
        size = image_size
        for name in names:
            split = mapping.get(name)
            if split is None:
                log.info("%s: not in the splits, left out", name)
                continue
            if not layout.poses(name).is_file():
                planned.append(_Planned(seq=_Sequence(name=name, split=split), skipped=[
                    {"sequence": name, "reason": f"no poses file (poses/{name}.txt)"}]))
                continue
            calib = kitti.read_calib(path=layout.calib(name))
            poses = kitti.read_poses(path=layout.poses(name))
            # Velodyne origin in the first camera frame: T_cam0(0)<-cam0(i) . inv(Tr) . 0.
            velo_origin = poses @ np.linalg.inv(calib["Tr"])
            positions_all = kitti.planar_positions(poses=velo_origin)
            item = _Planned(seq=_Sequence(name=name, split=split), skipped=[])
            planned.append(item)
            scans = set(kitti360.frames_in(folder=layout.velodyne(name, 0).parent, suffix=".bin"))
            images = set(kitti360.frames_in(folder=layout.image(name, 0).parent, suffix=".png"))
            frames = []
            for f in sorted(scans | images):
                missing = [w for w, ok in (("pose", f < len(poses)), ("scan", f in scans), ("image", f in images)) if not ok]
                if missing:
                    item.skipped.append({"sequence": name, "frame": f, "reason": "no " + ", no ".join(missing)})
                else:
                    frames.append(f)
            if not frames:
                continue
            if size is None:
                # Sequences differ by a few pixels, so without a target size all must match the
                # first image; it is read here so that every job checks against the same size.
                size = kitti360.read_image(path=layout.image(name, frames[0])).shape[:2]
            item.job = _KittiJob(folder=staging.tmp, layout=layout, name=name, frames=frames,
                                 positions={f: positions_all[f] for f in frames}, size=size,
                                 resize=image_size is not None)
        if size is None:
            raise DataError(f"{root}: no frame has a pose, a scan and an image")
        skipped: list[dict[str, Any]] = []
        sequences = _gather(planned, fn=_prepare_kitti_sequence, workers=workers, skipped=skipped)
        return _finish(staging=staging, source="kitti", image_size=size, sequences=sequences, skipped=skipped)
    except BaseException:
        staging.abort()
        raise


@dataclass(frozen=True)
class _KittiJob:
    """One KITTI sequence's work, picklable for a spawned worker."""

    folder: Path
    layout: kitti.KittiLayout
    name: str
    frames: list[int]
    positions: dict[int, np.ndarray]
    size: tuple[int, int]  # the stored size
    resize: bool  # False: every image must already have `size` (no target size was given)


def _prepare_kitti_sequence(job: _KittiJob) -> _SequenceResult:
    def image_of(f: int) -> np.ndarray:
        path = job.layout.image(job.name, f)
        img = kitti360.read_image(path=path)
        if job.resize:
            return _resize(img, job.size)
        if img.shape[:2] != tuple(job.size):
            raise DataError(f"{path}: image is {img.shape[0]}x{img.shape[1]}, "
                            f"earlier images are {job.size[0]}x{job.size[1]} (give an image size)")
        return img

    def raw_scans() -> Iterator[tuple[int, np.ndarray]]:
        for f in job.frames:
            yield f, kitti360.read_velodyne(path=job.layout.velodyne(job.name, f))

    return _write_sequence(folder=job.folder, name=job.name, frames=job.frames, positions=job.positions,
                           image_of=image_of, submaps=raw_scans())
