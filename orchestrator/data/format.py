"""The prepared-dataset format on disk (`i2ploc data prepare` / `i2ploc data synth` output), torch-free.

Layout: DIR/dataset.yaml (format, source, image_size [H, W], sequences: {name: {split, frames}},
skipped) and, per sequence, DIR/<sequence>/index.csv with the columns INDEX_COLUMNS; image and
submap paths are relative to DIR; a submap is float32 rows (x, y, z, intensity).

This module only reads and validates that layout (numpy and yaml, no torch), so the writers
(`orchestrator.data.prepare`, `orchestrator.data.synth`), `data check` and the previews import
it without loading torch; the torch Datasets over it live in `orchestrator.data.datasets`.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from numpy.typing import NDArray

from orchestrator.errors import DataError
from orchestrator.yamlio import StrictSafeLoader

FORMAT = "i2ploc-prepared/1"
SOURCES = ("synthetic", "kitti360", "kitti")
SPLITS = ("train", "val", "test")
ROLES = ("query", "database")
INDEX_COLUMNS = ("frame", "east", "north", "role", "image", "submap")
_POINT_BYTES = 16  # float32 x, y, z, intensity

Split = Literal["train", "val", "test"]
Role = Literal["query", "database"]


# --------------------------------------------------------------------------- parsed dataset


@dataclass(frozen=True)
class FrameRecord:
    sequence: str
    frame: int
    east: float
    north: float
    role: Role
    image: str  # relative to the dataset root, as in index.csv
    submap: str
    submap_rows: int  # points in the submap file (from its size; non-finite rows included)


@dataclass(frozen=True)
class SequenceInfo:
    name: str
    split: Split  # as written in dataset.yaml (DataConfig may override it)
    frames: tuple[FrameRecord, ...]


@dataclass(frozen=True)
class PreparedDataset:
    root: Path
    source: str
    image_size: tuple[int, int]  # (H, W) of the stored images
    sequences: Mapping[str, SequenceInfo]
    skipped: tuple[Any, ...]

    def sequences_in(self, split: Split) -> tuple[str, ...]:
        return tuple(name for name, seq in self.sequences.items() if seq.split == split)


def open_dataset(root: Path) -> PreparedDataset:
    """Parse DIR/dataset.yaml and every listed sequence's index.csv; DataError on any problem.

    Checks that every indexed image and submap exists and that submap sizes are a positive
    multiple of 16 bytes (what can be told without reading the files).
    """
    root = Path(root)
    meta_path = root / "dataset.yaml"
    if not meta_path.is_file():
        raise DataError(f"{meta_path}: missing (not a prepared dataset; create it with `i2ploc data synth --out "
                        f"{root}` or `i2ploc data prepare ... --out {root}`)")
    try:
        # The project's strict reader: the safe loader, no key given twice, aliases bounded.
        meta = yaml.load(meta_path.read_text(encoding="utf-8"), Loader=StrictSafeLoader)  # noqa: S506
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise DataError(f"{meta_path}: unreadable ({_one_line(err)})") from None
    if not isinstance(meta, dict):
        raise DataError(f"{meta_path}: expected a mapping at the top level, got {type(meta).__name__}")
    if meta.get("format") != FORMAT:
        raise DataError(f"{meta_path}: format must be {FORMAT!r}, got {meta.get('format')!r}")
    source = meta.get("source")
    if source not in SOURCES:
        raise DataError(f"{meta_path}: source must be one of {', '.join(SOURCES)}, got {source!r}")
    size = meta.get("image_size")
    if not (isinstance(size, list | tuple) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
        raise DataError(f"{meta_path}: image_size must be [H, W] positive integers, got {size!r}")
    seqs = meta.get("sequences")
    if not isinstance(seqs, dict) or not seqs:
        raise DataError(f"{meta_path}: sequences must be a non-empty mapping, got {seqs!r}")
    skipped = meta.get("skipped") or []
    if not isinstance(skipped, list):
        raise DataError(f"{meta_path}: skipped must be a list, got {type(skipped).__name__}")

    sequences: dict[str, SequenceInfo] = {}
    for name, entry in seqs.items():
        name = str(name)
        if not is_path_component(name):  # a name is a folder of the dataset: `../x` would read outside it
            raise DataError(f"{meta_path}: sequence name {name!r} must be a single folder name (no '/', '..' "
                            "or absolute path)")
        if not isinstance(entry, dict):
            raise DataError(f"{meta_path}: sequences.{name} must be a mapping with split and frames")
        split = entry.get("split")
        if split not in SPLITS:
            raise DataError(f"{meta_path}: sequences.{name}.split must be one of {', '.join(SPLITS)}, got {split!r}")
        frames = _read_index(root=root, sequence=name)
        expected = entry.get("frames")
        if expected != len(frames):
            raise DataError(
                f"{root / name / 'index.csv'}: has {len(frames)} frames, dataset.yaml sequences.{name}.frames says {expected!r}"
            )
        sequences[name] = SequenceInfo(name=name, split=split, frames=frames)
    return PreparedDataset(
        root=root, source=source, image_size=(size[0], size[1]), sequences=sequences, skipped=tuple(skipped)
    )


def is_path_component(name: str) -> bool:
    """`name` names one entry inside a folder: not empty, `.` or `..`, no separator, no NUL byte."""
    return bool(name) and name not in (".", "..") and not any(c in name for c in ("/", "\\", "\0"))


def _read_index(*, root: Path, sequence: str) -> tuple[FrameRecord, ...]:
    path = root / sequence / "index.csv"
    try:
        with path.open(newline="") as fh:
            reader = csv.DictReader(fh)
            columns = tuple(reader.fieldnames or ())
            missing = [c for c in INDEX_COLUMNS if c not in columns]
            if missing:
                raise DataError(f"{path}: missing column(s) {', '.join(missing)} (header: {','.join(columns)!r})")
            rows = [(reader.line_num, row) for row in reader]
    except FileNotFoundError:
        raise DataError(f"{path}: missing (dataset.yaml lists sequence {sequence!r})") from None
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise DataError(f"{path}: unreadable ({_one_line(err)})") from None

    records: list[FrameRecord] = []
    seen: set[int] = set()
    for line, row in rows:
        where = f"{path}: line {line}"
        if None in row or any(row[c] is None for c in INDEX_COLUMNS):
            raise DataError(f"{where}: expected {len(columns)} fields")
        try:
            frame = int(row["frame"])
        except ValueError:
            raise DataError(f"{where}: frame {row['frame']!r} is not an integer") from None
        if frame in seen:
            raise DataError(f"{where}: frame {frame} appears twice")
        seen.add(frame)
        coords = []
        for col in ("east", "north"):
            try:
                value = float(row[col])
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                raise DataError(f"{where}: {col} {row[col]!r} is not a finite number")
            coords.append(value)
        role = row["role"]
        if role not in ROLES:
            raise DataError(f"{where}: unknown role {role!r} (expected query or database)")
        for col in ("image", "submap"):
            rel = row[col]
            if not rel or Path(rel).is_absolute() or ".." in Path(rel).parts:
                raise DataError(f"{where}: {col} path {rel!r} must be relative to the dataset directory")
            target = root / rel
            if not target.is_file():
                raise DataError(f"{target}: missing ({col} of frame {frame} in {path})")
        nbytes = (root / row["submap"]).stat().st_size
        if nbytes == 0 or nbytes % _POINT_BYTES:
            raise DataError(
                f"{root / row['submap']}: size {nbytes} bytes is not a positive multiple of 16 (float32 x, y, z, intensity)"
            )
        records.append(
            FrameRecord(sequence=sequence, frame=frame, east=coords[0], north=coords[1], role=role,
                        image=row["image"], submap=row["submap"], submap_rows=nbytes // _POINT_BYTES)
        )
    return tuple(records)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())


def read_submap(path: Path) -> NDArray[np.float32]:
    """float32 (M, 4) rows of a .bin submap; DataError when missing, truncated or empty."""
    try:
        raw = np.fromfile(path, dtype=np.float32)
    except OSError as err:
        raise DataError(f"{path}: unreadable ({_one_line(err)})") from None
    if raw.size == 0:
        raise DataError(f"{path}: empty submap (no points)")
    if raw.size % 4:
        raise DataError(f"{path}: size {raw.size * 4} bytes is not a multiple of 16 (float32 x, y, z, intensity)")
    return raw.reshape(-1, 4)
