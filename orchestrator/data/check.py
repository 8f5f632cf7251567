"""`i2ploc data check DIR`: every problem of a prepared dataset at once (open_dataset stops at the first)."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from orchestrator.data.format import FORMAT, INDEX_COLUMNS, ROLES, SOURCES, SPLITS


@dataclass(frozen=True)
class Problem:
    path: str  # the file at fault, relative to the dataset root ("." = the root itself)
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"


def _rel(root: Path, path: Path) -> str:
    return str(path.relative_to(root))


def _check_meta(root: Path, problems: list[Problem]) -> tuple[dict[str, dict], tuple[int, int] | None]:
    """dataset.yaml -> (sequences it lists, image size); problems appended, never raised."""
    path = root / "dataset.yaml"
    where = _rel(root, path)
    if not path.is_file():
        problems.append(Problem(where, "missing (not a prepared dataset)"))
        return {}, None
    try:
        meta = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        problems.append(Problem(where, f"unreadable ({str(err).splitlines()[0]})"))
        return {}, None
    if not isinstance(meta, dict):
        problems.append(Problem(where, f"expected a mapping at the top level, got {type(meta).__name__}"))
        return {}, None
    if meta.get("format") != FORMAT:
        problems.append(Problem(where, f"format must be {FORMAT!r}, got {meta.get('format')!r}"))
    if meta.get("source") not in SOURCES:
        problems.append(Problem(where, f"source must be one of {', '.join(SOURCES)}, got {meta.get('source')!r}"))
    size = meta.get("image_size")
    image_size = None
    if (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and not isinstance(v, bool) and v > 0
                                                          for v in size)):
        image_size = (size[0], size[1])
    else:
        problems.append(Problem(where, f"image_size must be [H, W] positive integers, got {size!r}"))
    if not isinstance(meta.get("skipped", []), list | None):
        problems.append(Problem(where, "skipped must be a list"))
    seqs = meta.get("sequences")
    if not isinstance(seqs, dict) or not seqs:
        problems.append(Problem(where, f"sequences must be a non-empty mapping, got {seqs!r}"))
        return {}, image_size
    good: dict[str, dict] = {}
    for name, info in seqs.items():
        if not isinstance(info, dict):
            problems.append(Problem(where, f"sequences.{name} must be a mapping with split and frames"))
            continue
        if info.get("split") not in SPLITS:
            problems.append(Problem(where, f"sequences.{name}.split must be one of {', '.join(SPLITS)}, "
                                           f"got {info.get('split')!r}"))
        frames = info.get("frames")
        if not isinstance(frames, int) or isinstance(frames, bool) or frames < 0:
            problems.append(Problem(where, f"sequences.{name}.frames must be a non-negative integer, got {frames!r}"))
        good[str(name)] = info
    return good, image_size


def _check_image(root: Path, path: Path, size: tuple[int, int] | None, problems: list[Problem]) -> None:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        problems.append(Problem(_rel(root, path), "cannot decode image"))
    elif size is not None and img.shape[:2] != size:
        problems.append(Problem(_rel(root, path), f"image is {img.shape[0]}x{img.shape[1]}, dataset.yaml image_size "
                                                  f"says {size[0]}x{size[1]}"))


def _check_submap(root: Path, path: Path, problems: list[Problem]) -> None:
    where = _rel(root, path)
    nbytes = path.stat().st_size
    if nbytes == 0:
        problems.append(Problem(where, "empty submap (no points)"))
        return
    if nbytes % 16:
        problems.append(Problem(where, f"size {nbytes} bytes is not a multiple of 16 (float32 x, y, z, intensity)"))
        return
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    if not np.isfinite(pts).all(axis=1).any():
        problems.append(Problem(where, f"no finite point (all {len(pts)} rows contain NaN or inf)"))


def _check_sequence(root: Path, name: str, info: dict, size: tuple[int, int] | None, problems: list[Problem]) -> None:
    path = root / name / "index.csv"
    where = _rel(root, path)
    if not path.is_file():
        problems.append(Problem(where, f"missing (dataset.yaml lists sequence {name!r})"))
        return
    try:
        with path.open(newline="") as fh:
            reader = csv.DictReader(fh)
            columns = tuple(reader.fieldnames or ())
            rows = [(reader.line_num, row) for row in reader]
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        problems.append(Problem(where, f"unreadable ({err})"))
        return
    missing = [c for c in INDEX_COLUMNS if c not in columns]
    if missing:
        problems.append(Problem(where, f"missing column(s) {', '.join(missing)}"))
        return
    frames: set[int] = set()
    roles = {"query": 0, "database": 0}
    for line, row in rows:
        at = f"{where}:{line}"
        if None in row or any(row[c] is None for c in INDEX_COLUMNS):
            problems.append(Problem(at, f"expected {len(columns)} fields"))
            continue
        try:
            frame = int(row["frame"])
            if frame in frames:
                problems.append(Problem(at, f"frame {frame} appears twice"))
            frames.add(frame)
        except ValueError:
            problems.append(Problem(at, f"frame {row['frame']!r} is not an integer"))
        for col in ("east", "north"):
            try:
                ok = math.isfinite(float(row[col]))
            except ValueError:
                ok = False
            if not ok:
                problems.append(Problem(at, f"{col} {row[col]!r} is not a finite number"))
        if row["role"] in ROLES:
            roles[row["role"]] += 1
        else:
            problems.append(Problem(at, f"unknown role {row['role']!r} (expected query or database)"))
        for col in ("image", "submap"):
            rel = row[col]
            if not rel or Path(rel).is_absolute() or ".." in Path(rel).parts:
                problems.append(Problem(at, f"{col} path {rel!r} must be relative to the dataset directory"))
                continue
            target = root / rel
            if not target.is_file():
                problems.append(Problem(rel, f"missing ({col} of line {line} of {where})"))
            elif col == "image":
                _check_image(root, target, size, problems)
            else:
                _check_submap(root, target, problems)
    if isinstance(info.get("frames"), int) and info["frames"] != len(rows):
        problems.append(Problem(where, f"has {len(rows)} frames, dataset.yaml says {info['frames']}"))
    if info.get("split") in ("val", "test") and rows and (roles["query"] == 0 or roles["database"] == 0):
        problems.append(Problem(where, f"{info['split']} sequence needs queries and database items, "
                                       f"has {roles['query']} and {roles['database']}"))


def check_dataset(root: Path) -> list[Problem]:
    """Every problem found in the prepared dataset at `root` (empty list: it is fine)."""
    root = Path(root)
    if not root.is_dir():
        return [Problem(".", "not a folder")]
    problems: list[Problem] = []
    sequences, size = _check_meta(root, problems)
    for name, info in sequences.items():
        _check_sequence(root, name, info, size, problems)
    return problems
