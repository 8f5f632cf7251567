"""Raw KITTI-360 / KITTI odometry -> the prepared dataset format (see the contracts / datasets.py).

DIR/dataset.yaml, DIR/<seq>/index.csv, DIR/<seq>/images/<frame:010d>.png, DIR/<seq>/submaps/<frame:010d>.bin.

Everything is written into a temporary folder first and moved into place at the end (see
_AtomicDir), so an error (a DataError naming the file) leaves nothing half-written. Frames
lacking a pose, a scan or an image are left out and listed in dataset.yaml `skipped` with the
reason; a malformed file is an error, not a skip.
"""

from __future__ import annotations

import csv
import logging
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import yaml

from orchestrator.data import kitti, kitti360
from orchestrator.data.datasets import FORMAT, SPLITS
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
    summary = {
        s.name: {"split": s.split, "frames": len(s.rows), "queries": sum(r["role"] == "query" for r in s.rows)}
        for s in kept
    }
    return PrepareReport(out=staging.out, sequences=summary, skipped=skipped)


def _write_sequence(
    *, staging: _AtomicDir, seq: _Sequence, frames: list[int], positions: dict[int, np.ndarray],
    image_of: Callable[[int], np.ndarray], submaps: Iterator[tuple[int, np.ndarray]], skipped: list[dict[str, Any]],
) -> None:
    """Write images + submaps of `frames` (travel order) and the rows of the index (roles by 3 m of travel)."""
    base = staging.tmp / seq.name
    (base / "images").mkdir(parents=True)
    (base / "submaps").mkdir()
    wanted = set(frames)
    written: list[int] = []
    for frame, submap in submaps:
        if frame not in wanted:
            continue  # a scan that only contributes to the map (it has no image)
        if len(submap) == 0:
            skipped.append({"sequence": seq.name, "frame": frame, "reason": "empty submap (no map point within 20 m)"})
            continue
        submap.astype(np.float32).tofile(base / "submaps" / f"{frame:010d}.bin")
        _write_png(base / "images" / f"{frame:010d}.png", image_of(frame))
        written.append(frame)
    if not written:
        return
    roles = assign_roles(positions=np.stack([positions[f] for f in written]))
    for frame, role in zip(written, roles, strict=True):
        seq.rows.append({
            "frame": frame, "east": float(positions[frame][0]), "north": float(positions[frame][1]), "role": role,
            "image": f"{seq.name}/images/{frame:010d}.png", "submap": f"{seq.name}/submaps/{frame:010d}.bin",
        })
    log.info("%s (%s): %d frames, %d queries", seq.name, seq.split, len(written), roles.count("query"))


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
) -> PrepareReport:
    """KITTI-360 tree at `root` -> prepared dataset at `out`.

    panorama: "stitch" (image_02 + image_03 fisheyes -> equirectangular, the paper's input),
    "rendered" (the panoramas a synthetic root ships under data_2d_pano), "perspective"
    (rectified image_00, the only camera of the real sample). image_size: (H, W) of the stored
    images; None = 512 x 1024 for stitched panoramas, the files' own size otherwise.
    splits: sequence (full name or 4-digit number) -> train/val/test; only those are prepared.
    None = the paper's mapping (KITTI360_SPLITS) for real data, by position for synthetic roots.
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
        skipped: list[dict[str, Any]] = []
        sequences: list[_Sequence] = []
        for name in names:
            split = _kitti360_split(name, splits=splits, all_names=names, synthetic=source == "synthetic")
            if split is None:
                log.info("%s: not in the given splits, left out", name)
                continue
            seq = _Sequence(name=name, split=split)
            sequences.append(seq)
            pose_file = layout.poses(name)
            if not pose_file.is_file():
                skipped.append({"sequence": name, "reason": f"no poses file ({pose_file.relative_to(layout.root)})"})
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
                    skipped.append({"sequence": name, "frame": f, "reason": "no " + ", no ".join(missing)})
                else:
                    frames.append(f)
            if not frames:
                continue
            # Every posed scan builds the map, also those without an image.
            map_scans = (
                (f, kitti360.read_velodyne(path=layout.velodyne(name, f)),
                 kitti360.velo_to_world(pose=poses[f], cam_to_pose=cam_to_pose["image_00"], cam_to_velo=cam_to_velo))
                for f in sorted(scans & poses.keys())
            )
            _write_sequence(
                staging=staging, seq=seq, frames=frames,
                positions={f: poses[f][:2, 3] for f in frames},  # world (x, y) of the IMU: east, north
                image_of=lambda f, name=name: images.load(name, f),
                submaps=build_submaps(scans=map_scans, params=params), skipped=skipped,
            )
        if images.out_size is None:
            raise DataError(f"{root}: no panorama found under {kitti360.PANORAMA_DIR}")
        return _finish(staging=staging, source=source, image_size=images.out_size, sequences=sequences,
                       skipped=skipped)
    except BaseException:
        staging.abort()
        raise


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
) -> PrepareReport:
    """KITTI odometry at `root` -> prepared dataset: image_2 as images, each raw Velodyne scan as
    its frame's "submap" (the paper's protocol uses raw frames), planar (x, z) of the Velodyne in
    the first camera frame. Sequences without poses (11-21) are left out and reported."""
    layout = kitti.KittiLayout(root=Path(root))
    names = layout.sequences()
    _check_splits(splits, names=names, root=layout.root)
    mapping = dict(KITTI_SPLITS if splits is None else splits)
    staging = _AtomicDir(out=Path(out), overwrite=overwrite)
    try:
        skipped: list[dict[str, Any]] = []
        sequences: list[_Sequence] = []
        first_size: list[tuple[int, int]] = []
        for name in names:
            split = mapping.get(name)
            if split is None:
                log.info("%s: not in the splits, left out", name)
                continue
            if not layout.poses(name).is_file():
                skipped.append({"sequence": name, "reason": f"no poses file (poses/{name}.txt)"})
                continue
            calib = kitti.read_calib(path=layout.calib(name))
            poses = kitti.read_poses(path=layout.poses(name))
            # Velodyne origin in the first camera frame: T_cam0(0)<-cam0(i) . inv(Tr) . 0.
            velo_origin = poses @ np.linalg.inv(calib["Tr"])
            positions_all = kitti.planar_positions(poses=velo_origin)
            seq = _Sequence(name=name, split=split)
            sequences.append(seq)
            scans = set(kitti360.frames_in(folder=layout.velodyne(name, 0).parent, suffix=".bin"))
            images = set(kitti360.frames_in(folder=layout.image(name, 0).parent, suffix=".png"))
            frames = []
            for f in sorted(scans | images):
                missing = [w for w, ok in (("pose", f < len(poses)), ("scan", f in scans), ("image", f in images)) if not ok]
                if missing:
                    skipped.append({"sequence": name, "frame": f, "reason": "no " + ", no ".join(missing)})
                else:
                    frames.append(f)

            def image_of(f: int, name: str = name) -> np.ndarray:
                img = kitti360.read_image(path=layout.image(name, f))
                if not first_size:
                    first_size.append(img.shape[:2])
                # Sequences differ by a few pixels, so without a target size all must match the first.
                if image_size is None and img.shape[:2] != first_size[0]:
                    raise DataError(f"{layout.image(name, f)}: image is {img.shape[0]}x{img.shape[1]}, "
                                    f"earlier images are {first_size[0][0]}x{first_size[0][1]} (give an image size)")
                return _resize(img, image_size)

            def raw_scans(name: str = name, frames: list[int] = frames) -> Iterator[tuple[int, np.ndarray]]:
                for f in frames:
                    yield f, kitti360.read_velodyne(path=layout.velodyne(name, f))

            _write_sequence(staging=staging, seq=seq, frames=frames, positions={f: positions_all[f] for f in frames},
                            image_of=image_of, submaps=raw_scans(), skipped=skipped)
        size = image_size or (first_size[0] if first_size else None)
        if size is None:
            raise DataError(f"{root}: no frame has a pose, a scan and an image")
        return _finish(staging=staging, source="kitti", image_size=size, sequences=sequences, skipped=skipped)
    except BaseException:
        staging.abort()
        raise
