"""Checks made before any run or worker starts: what would otherwise fail seconds or minutes later.

The CLI calls these for `train`, `eval`, `study run / work` and `tune run` before a process is
spawned or an MLflow run is created. Each raises a UserError (one line, exit 2) naming the file,
key or value at fault; none writes anything. Every check is cheap: the dataset probe reads
dataset.yaml and the index files only (`data check` reads every image and submap), and the model
is built only to try a `model.pretrained` file.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from orchestrator.errors import ConfigError, DataError, UserError

if TYPE_CHECKING:
    from orchestrator.config import RunConfig
    from orchestrator.data.format import PreparedDataset
    from orchestrator.study import Study


def check_writable(folder: Path, *, what: str) -> None:
    """`folder` (named `what` in the message) is a writable folder, or could be created (its nearest existing parent takes a file)."""
    path = Path(folder).absolute()
    probe = path
    while not probe.exists() and probe.parent != probe:
        probe = probe.parent
    if not probe.is_dir():
        raise UserError(f"{what}: {probe} is not a folder")
    try:
        # A real file, removed at once: permission bits say nothing for root or on /proc-like mounts.
        with tempfile.TemporaryFile(dir=probe, prefix=".i2ploc-probe-"):
            pass
    except OSError as err:
        raise UserError(f"{what}: cannot write in {probe} ({err.strerror or type(err).__name__})") from None


def check_output_file(path: Path, *, what: str) -> None:
    """A file about to be written: not a folder, and its folder exists or can be made, and takes files."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{what} {path}: is a folder, not a file")
    check_writable(path.parent, what=f"{what} {path}")


def check_data(path: str | Path) -> PreparedDataset:
    """The prepared dataset at `path` exists and its dataset.yaml and index files parse (DataError otherwise)."""
    from orchestrator.data.format import open_dataset

    root = Path(path)
    if not root.is_dir():
        raise DataError(f"data.path {str(path)!r}: no such folder (create it with {synth_command(path)})")
    return open_dataset(root)


def synth_command(path: str | Path) -> str:
    """The command that makes a prepared dataset at `path` (quoted for the one-line hints)."""
    return f"`i2ploc data synth --out {path}`"


def missing_data(cfgs: Iterable[RunConfig]) -> list[str]:
    """One warning line per data folder the configs read that holds no prepared dataset yet (for
    `study plan`, which runs nothing and so checks nothing else); [] when every folder is there."""
    counts: dict[str, int] = {}
    for cfg in cfgs:
        counts[cfg.data.path] = counts.get(cfg.data.path, 0) + 1
    lines = []
    for path, n in counts.items():
        if not (Path(path) / "dataset.yaml").is_file():
            what = "no such folder" if not Path(path).exists() else "no dataset.yaml in it"
            lines.append(f"data.path {path!r} of {n} run(s): {what}; `study run` needs it (create it with "
                         f"{synth_command(path)})")
    return lines


def check_train_batches(cfg: RunConfig, *, dataset: PreparedDataset) -> None:
    """The train split holds at least one full batch (the loader drops a last short batch)."""
    from orchestrator.data.datasets import resolve_splits

    splits = resolve_splits(dataset=dataset, data=cfg.data)
    pairs = sum(len(dataset.sequences[name].frames) for name in splits["train"])
    if cfg.train.epochs > 0 and pairs < cfg.train.batch_size:
        raise ConfigError(f"train.batch_size={cfg.train.batch_size} is larger than the train split of "
                          f"{dataset.root} ({pairs} pairs in {', '.join(splits['train'])}): no batch to train on")
    if cfg.train.epochs > 0 and cfg.loss.kind == "triplet":
        check_triplets(cfg, dataset=dataset, sequences=splits["train"])


def check_triplets(cfg: RunConfig, *, dataset: PreparedDataset, sequences: Iterable[str]) -> None:
    """loss.kind=triplet: enough train frames have a positive and the negatives within the loss's radii."""
    import numpy as np

    from orchestrator.data.triplets import eligible_queries

    lc = cfg.loss
    frames = [r for name in sequences for r in dataset.sequences[name].frames
              if cfg.data.train_frames == "all" or r.role == "query"]
    positions = np.array([[r.east, r.north] for r in frames], dtype=np.float64).reshape(-1, 2)
    queries, _ = eligible_queries(positions, positive_radius=lc.triplet_positive_radius,
                                  negative_radius=lc.triplet_negative_radius, negatives=lc.triplet_negatives)
    if len(queries) < cfg.train.batch_size:
        raise ConfigError(f"loss.kind=triplet: {len(queries)} of {len(frames)} train frames have a positive within "
                          f"loss.triplet_positive_radius={lc.triplet_positive_radius} m and loss.triplet_negatives="
                          f"{lc.triplet_negatives} beyond loss.triplet_negative_radius={lc.triplet_negative_radius} m, "
                          f"fewer than train.batch_size={cfg.train.batch_size}")


def check_pretrained(cfg: RunConfig) -> None:
    """`model.pretrained`, when set, loads (weights_only) and fits the model's image tower."""
    if not cfg.model.pretrained:
        return
    from models.image_tower import CheckpointError
    from orchestrator.weights import build_model

    try:
        build_model(cfg.model)
    except CheckpointError as err:
        raise ConfigError(f"model.pretrained: {err}") from None


def check_run(cfg: RunConfig, *, outputs: Iterable[Path] = ()) -> None:
    """Everything a training run needs before it starts: data, a batch, pretrained weights, outputs."""
    check_runs([cfg], outputs=outputs)


def check_runs(cfgs: Iterable[RunConfig], *, outputs: Iterable[Path] = ()) -> None:
    """check_run for many configs (a study), each dataset and pretrained file checked once."""
    for folder in outputs:
        check_writable(folder, what=f"output folder {folder}")
    datasets: dict[str, PreparedDataset] = {}
    seen_batches: set[tuple] = set()
    seen_models: set[str] = set()
    for cfg in cfgs:
        if cfg.data.path not in datasets:
            datasets[cfg.data.path] = check_data(cfg.data.path)
        key = (cfg.data.path, cfg.data.train_sequences, cfg.data.val_sequences, cfg.data.test_sequences,
               cfg.train.batch_size, cfg.train.epochs > 0, cfg.data.train_frames, cfg.loss.kind,
               cfg.loss.triplet_positive_radius, cfg.loss.triplet_negative_radius, cfg.loss.triplet_negatives)
        if key not in seen_batches:
            seen_batches.add(key)
            check_train_batches(cfg, dataset=datasets[cfg.data.path])
        model_key = cfg.model.model_dump_json()
        if cfg.model.pretrained and model_key not in seen_models:
            seen_models.add(model_key)
            check_pretrained(cfg)


def check_study_file(path: Path) -> None:
    """The study file is UTF-8 YAML with no key given twice (ConfigError naming the line)."""
    from orchestrator.yamlio import load_yaml

    load_yaml(path)


def check_checkpoint(path: Path) -> None:
    """`path` is a complete i2ploc checkpoint: it loads (weights_only), its config validates and its
    weights fit the model that config builds. UserError (one line) otherwise."""
    from pydantic import ValidationError

    from models.i2ploc import build_model
    from orchestrator.config import RunConfig, format_validation_error
    from orchestrator.train import load_checkpoint

    path = Path(path)
    if not path.is_file():
        raise UserError(f"--checkpoint {path}: no such file")
    try:
        ckpt = load_checkpoint(path)
    except Exception as err:  # pickle / zip / format errors all mean "not a checkpoint of ours"
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise UserError(f"--checkpoint {path}: not an i2ploc checkpoint ({first[:160]})") from None
    missing = [k for k in ("config", "model") if k not in ckpt]
    if missing:
        raise UserError(f"--checkpoint {path}: incomplete i2ploc checkpoint (no {' and no '.join(missing)})")
    try:
        cfg = RunConfig.model_validate(ckpt["config"])
    except ValidationError as err:
        raise UserError(f"--checkpoint {path}: its config does not validate: "
                        f"{format_validation_error(err, source='config')}") from None
    if not isinstance(ckpt["model"], dict):
        raise UserError(f"--checkpoint {path}: 'model' is not a state dict")
    model = build_model(cfg.model.model_copy(update={"pretrained": None}))
    try:
        model.load_state_dict(ckpt["model"], strict=True)
    except (RuntimeError, TypeError, ValueError) as err:
        first = " ".join(str(err).split())
        raise UserError(f"--checkpoint {path}: its weights do not fit its config's model ({first[:200]})") from None


def _outputs() -> list[Path]:
    """What a run writes: mlruns/ and a local tracking store's folder."""
    from orchestrator.uri import sqlite_path, tracking_uri

    store = sqlite_path(tracking_uri())
    return [Path("mlruns"), *([store.parent] if store else [])]


def preflight_study(s: Study) -> None:
    """Before any worker of `study run / work` starts: every unfinished run's data, batch and
    pretrained weights; the output folders."""
    from orchestrator.launch import finished_hashes

    done = finished_hashes(s)  # a store that does not exist yet is not created by reading it
    check_runs([r.config for r in s.unique_runs() if r.config_hash not in done], outputs=_outputs())


def preflight_tune(s: Study, *, row: str | None) -> None:
    """Before a tuning worker starts: the tuned rows' data, batch and pretrained weights; the outputs."""
    if s.spec.tune is None:
        return  # the tuner says so, with the file's name
    rows = [row] if row else (s.spec.tune.rows or list(s.rows))
    check_runs([s.runs_of(r)[0].config for r in rows if s.runs_of(r)], outputs=_outputs())
