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
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from orchestrator import tags as T
from orchestrator.config import DataConfig
from orchestrator.machine import device_kind, resolved_precision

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


class CurrentDigests:
    """What a finished run must match to count as done here: its data as it is now, and the
    precision its config trains in on this machine. Each folder is read once (per instance).

    Data: the digest a run recorded (`RunSummary.data_digest`) equals the folder's current one.
    Unknown on either side (a run that logged no dataset, a folder without dataset.yaml, a hash not
    in `paths`) counts as the same data, so only a digest that changed - data regenerated or
    re-prepared in place - marks a run as trained on other data, and it runs again.

    Precision: the precision a run recorded (tag `i2ploc.precision`) equals what its config's
    `train.precision` resolves to here on the kind of device the run recorded (orchestrator.machine:
    `auto` is bf16 on a CPU with native bf16 units or a bf16 GPU, fp32 elsewhere), so a bf16 run
    never counts as done for a config that trains in fp32 here, and a report never pools the two
    under one hash. A run without the tag (recorded before it existed), a hash not in `precisions`,
    or a machine that cannot tell (a GPU run judged on a machine without GPUs), counts as what it
    was tagged: it passes.
    """

    def __init__(self, paths: Mapping[str, str | Path] | None = None, *,
                 precisions: Mapping[str, str] | None = None) -> None:
        self.paths = dict(paths or {})  # config hash -> the data folder its config names
        self.precisions = dict(precisions or {})  # config hash -> its config's train.precision
        self._by_path: dict[Path, str | None] = {}
        self._resolved: dict[tuple[str, str | None], str | None] = {}

    @classmethod
    def for_runs(cls, runs: Iterable[Any]) -> CurrentDigests:
        """For planned runs or queued jobs (`config_hash`, `config.data.path`, `config.train.precision`)."""
        runs = list(runs)
        return cls({r.config_hash: r.config.data.path for r in runs},
                   precisions={r.config_hash: r.config.train.precision for r in runs})

    def of(self, path: str | Path) -> str | None:
        root = Path(path).resolve()
        if root not in self._by_path:
            try:
                self._by_path[root] = dataset_digest(root) if (root / SPLIT_FILE).is_file() else None
            except (OSError, yaml.YAMLError):  # an index went missing: the run itself will say what
                self._by_path[root] = None
        return self._by_path[root]

    def expected_precision(self, config_hash: str, *, device: str | None = None) -> str | None:
        """What the config of `config_hash` trains in here on a `device` kind ("cpu" / "cuda", None:
        this machine's default); None when unknown."""
        setting = self.precisions.get(config_hash)
        if setting is None:
            return None
        key = (setting, device)
        if key not in self._resolved:
            self._resolved[key] = resolved_precision(setting, device=device)
        return self._resolved[key]

    def same_data(self, run: Any) -> bool:
        """Whether a tracked run (its config-hash tag, `data_digest`) trained on its folder's data as it is now."""
        path = self.paths.get(run.tags.get(T.CONFIG_HASH, ""))
        now = None if path is None else self.of(path)
        return run.data_digest is None or now is None or run.data_digest == now

    def same_precision(self, run: Any) -> bool:
        """Whether a tracked run trained in the precision its config resolves to here (untagged: yes)."""
        recorded = run.tags.get(T.PRECISION)
        expected = self.expected_precision(run.tags.get(T.CONFIG_HASH, ""), device=device_kind(run.tags.get(T.DEVICE)))
        return not recorded or expected is None or recorded == expected

    def current_run(self, run: Any) -> bool:
        """Whether a tracked run counts as done here: same data as now and the precision its config trains in here."""
        return self.same_data(run) and self.same_precision(run)
