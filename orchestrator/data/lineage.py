"""Which prepared dataset produced a run: name, folder and a content digest, for MLflow's Dataset column.

The digest covers what decides a run's data: the split file (`dataset.yaml`: sequences and their
roles) and every listed sequence's frame index (`<sequence>/index.csv`: frames, positions, roles,
file names). Images and submaps are not hashed: they are large, and `data prepare` / `data synth`
write them together with the index, so a changed index is what a changed dataset looks like.
A run's own split overrides (`data.train_sequences`, ...) are not data content; they go into the
profile next to the digest.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from orchestrator.config import DataConfig

SPLIT_FILE = "dataset.yaml"
INDEX_FILE = "index.csv"
DIGEST_CHARS = 16  # shown in the UI next to the name; 64 bits keep accidental collisions away


@dataclass(frozen=True)
class DatasetLineage:
    name: str  # the dataset folder's name
    path: Path  # the folder, absolute
    digest: str  # sha256 over dataset.yaml and the index files, hex, DIGEST_CHARS long
    profile: dict[str, Any]  # source, sequences per split (after the run's overrides), frames


def lineage_files(root: Path) -> list[Path]:
    """dataset.yaml first, then each listed sequence's index.csv in sequence-name order."""
    meta = yaml.safe_load((root / SPLIT_FILE).read_text()) or {}
    sequences = sorted(str(name) for name in (meta.get("sequences") or {}))
    return [root / SPLIT_FILE, *(root / name / INDEX_FILE for name in sequences)]


def dataset_digest(root: Path) -> str:
    """Content digest of the prepared dataset at `root` (file names relative to it, then bytes)."""
    h = hashlib.sha256()
    for path in lineage_files(root):
        rel = path.relative_to(root).as_posix().encode()
        data = path.read_bytes()
        # length-prefixed, so moving bytes from one file to the next changes the digest
        h.update(len(rel).to_bytes(8, "little") + rel + len(data).to_bytes(8, "little") + data)
    return h.hexdigest()[:DIGEST_CHARS]


def describe(data: DataConfig) -> DatasetLineage:
    """Lineage of the dataset a run reads (call after build_datasets has validated the folder)."""
    root = Path(data.path).resolve()
    meta = yaml.safe_load((root / SPLIT_FILE).read_text()) or {}
    sequences = meta.get("sequences") or {}
    splits: dict[str, list[str]] = {}
    for split in ("train", "val", "test"):
        override = getattr(data, f"{split}_sequences")
        names = list(override) if override is not None else [str(n) for n, e in sequences.items()
                                                             if isinstance(e, dict) and e.get("split") == split]
        splits[split] = names
    frames = {str(n): e.get("frames") for n, e in sequences.items() if isinstance(e, dict)}
    profile = {"source": meta.get("source"), "splits": splits, "frames": frames}
    return DatasetLineage(name=root.name, path=root, digest=dataset_digest(root), profile=profile)
