"""RunConfig = data + model + loss + train + eval, built from a preset plus dotted overrides.

A run is identified by the hash of its resolved config (`config_hash`), which is what makes
studies resumable and free of duplicates.
"""

from __future__ import annotations

import copy
import hashlib
import json
import re
from collections.abc import Iterable, Mapping
from typing import Annotated, Any, Literal, get_args

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from models.config import (
    DEFAULT_FAMILY,
    LOSS_PRESETS,
    MODEL_PRESETS,
    AnyModelConfig,
    LossConfig,
    ModelConfig,
    ModelKeys,
    family_keys,
    hash_view,
)
from orchestrator.errors import ConfigError
from orchestrator.schema import Strict
from orchestrator.schema import format_validation_error as _format
from orchestrator.util import flatten, suggest

PresetName = Literal["paper", "small", "tiny"]
PRESETS: tuple[str, ...] = ("paper", "small", "tiny")


def _takes_bool(annotation: Any) -> bool:
    return annotation is bool or any(_takes_bool(arg) for arg in get_args(annotation))


class Section(Strict):
    """A section of RunConfig whose numbers are real values: finite (a YAML `.inf` / `.nan` from a
    study file or `--set` is an error, not a learning rate) and never true/false (pydantic would read
    `true` as 1 epoch, seed 1, ...). Ranges are the fields' own bounds."""

    model_config = ConfigDict(allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_for_numbers(cls, value: Any, info: ValidationInfo) -> Any:
        items = value if isinstance(value, list | tuple) else (value,)
        name = info.field_name
        if name is not None and any(isinstance(v, bool) for v in items) \
                and not _takes_bool(cls.model_fields[name].annotation):
            raise ValueError("expected a number, not true/false")
        return value


class DataConfig(Section):
    path: str = "data/synth"  # a prepared dataset (`i2ploc data prepare` / `i2ploc data synth`)
    num_points: int = Field(20480, ge=1)  # [code] points sampled per submap before grouping
    augment_yaw: bool = False  # same random yaw for panorama (roll) and points (rotation about z)
    color_jitter: float = Field(0.5, ge=0, le=1)  # [code] probability of colour jitter + small affine
    workers: int = Field(2, ge=0)  # DataLoader worker processes
    cache: bool = True  # on-disk grouping cache keyed by (file, N, G, k)
    train_sequences: tuple[str, ...] | None = None  # None: as listed in the dataset's own split file
    val_sequences: tuple[str, ...] | None = None
    test_sequences: tuple[str, ...] | None = None
    # Training pairs: every frame of the train sequences, only their 3 m query frames (about 1/4 of a
    # densely recorded drive; the paper's ablations, Tab. 4 and 5, trained so), or every 4th frame
    # (quarter: 1/4 of the pairs at any spacing, e.g. the synthetic world's 4.5 m).
    train_frames: Literal["all", "queries", "quarter"] = "all"
    # Stored images whose aspect ratio differs from model.image_size by more than 1% are an error
    # unless this says how to fit them: stretch (resize both axes), pad (fit inside, pad with the
    # normalisation mean, i.e. zeros after normalising), crop (fill, cut the centre).
    resize: Literal["error", "stretch", "pad", "crop"] = "error"
    # A training pair whose image does not decode or whose submap has no finite point: fail the run
    # naming the file, or skip it (replaced by the next readable pair of the split, so batches keep
    # their size; each file is logged once and the count is the metric train/skipped_samples).
    # Evaluation splits always fail: a skipped query would change what the numbers mean.
    on_bad_sample: Literal["fail", "skip"] = "fail"


class TrainConfig(Section):
    epochs: int = Field(100, ge=0)
    batch_size: int = Field(4, ge=2)  # InfoNCE negatives stay within one micro-batch
    grad_accum: int = Field(64, ge=1)
    optimizer: Literal["sgd", "adam", "adamw"] = "sgd"  # the image side's (everything's while point_optimizer=shared)
    momentum: float = Field(0.9, ge=0, lt=1)  # [code] 0.999; SGD only, as dampening
    dampening: float = Field(0.0, ge=0, le=1)  # SGD: AE-Spherical's 0.8
    lr_image: float = Field(1e-4, gt=0)  # a side that must not learn is frozen in the model, not by lr 0
    lr_point: float = Field(1e-5, gt=0)
    lr_aggregator: float = Field(5e-4, gt=0)
    weight_decay: float = Field(1e-3, ge=0)
    weight_decay_aggregator: float = Field(1e-3, ge=0)  # [code] 5e-4 by accident
    warmup_epochs: int = Field(3, ge=0)
    warmup_start_lr: float = Field(5e-6, ge=0)
    min_lr: float = Field(1e-7, ge=0)
    # Learning-rate schedule after the warm-up: cosine to min_lr over the run, or step (PyTorch's
    # StepLR by epoch: the rate times gamma every step_size epochs; min_lr is not read).
    schedule: Literal["cosine", "step"] = "cosine"
    step_size: int | None = Field(None, ge=1)  # epochs; needed by schedule=step
    gamma: float = Field(0.1, gt=0, le=1)
    # The point side (point tower and its aggregator, one group at lr_point) as its own optimiser,
    # as AE-Spherical trains it; "shared": in the one optimiser with the image side (the default).
    # The *_point keys below are read by the point side (its optimiser, its schedule); None = the key above.
    point_optimizer: Literal["shared", "sgd", "adam", "adamw"] = "shared"
    momentum_point: float | None = Field(None, ge=0, lt=1)
    dampening_point: float | None = Field(None, ge=0, le=1)
    weight_decay_point: float | None = Field(None, ge=0)
    step_size_point: int | None = Field(None, ge=1)
    gamma_point: float | None = Field(None, gt=0, le=1)
    # A family's published optimisation (TRAIN_RECIPES below), applied by resolve_config over the
    # preset and under every explicit key; None: the preset's own.
    recipe: Literal["ae_spherical", "saliencyi2ploc", "cattaneo", "vxp"] | None = None
    precision: Literal["auto", "fp32", "bf16"] = "auto"  # auto: bf16 where it was measured faster
    seed: int = 0
    max_minutes: float | None = Field(None, gt=0)  # wall-clock budget: no epoch starts that would end past it
    log_every: int = Field(10, ge=1)  # optimiser steps between step-metric batches
    # torch + BLAS/OpenMP threads of the run; results differ across thread counts (float sums are
    # reordered), so setting it pins them. None: whatever the process has (its workers' setting).
    threads: int | None = Field(None, ge=1)
    # torch.compile the model's training forward (inductor). Off by default: on this project's CPU
    # it was measured not to pay (BENCHMARKS.md, training step). Enters config hashes only when on.
    compile: bool = False

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        if self.schedule == "step" and self.step_size is None:
            raise ValueError("schedule=step needs step_size (epochs between two decays of the rate)")
        return self


class EvalConfig(Section):
    positive_radius: float = Field(20.0, gt=0)  # metres, planar, inclusive
    recall_at: tuple[Annotated[int, Field(ge=1)], ...] = (1, 5, 10, 15, 20)
    # Queries without a positive within the radius: failures (the paper's Recall@N divides by every
    # query, DATA_AND_PROTOCOL.md) or left out of the denominator. The default moved from exclude to
    # fail, which moved every default config's hash; a config that says `exclude` keeps its old one.
    no_positive: Literal["exclude", "fail"] = "fail"
    # max F1: the paper's definition (top-1 judged alone, accept when similarity > threshold) or the
    # place-recognition convention (a rejected query with any positive is a miss); orchestrator/evaluate.py
    f1: Literal["paper", "place_recognition"] = "paper"
    batch_size: int = Field(16, ge=1)
    select_metric: str = "recall@1"  # validation metric that picks the best checkpoint
    # All per-run diagnostic PNGs (saliency, clusters, retrieval examples, t-SNE) at the end of a run;
    # false keeps only those drawn from the descriptors (PR, Recall@N, similarity matrix).
    diagnostics: bool = True

    @field_validator("recall_at")
    @classmethod
    def _some_recall(cls, ns: tuple[int, ...]) -> tuple[int, ...]:
        if not ns:
            raise ValueError("needs at least one N (Recall@N is the protocol's metric)")
        return ns

    @model_validator(mode="after")
    def _selectable(self) -> EvalConfig:
        # Checked here, not when the first validation runs (after the MLflow run exists): the loop
        # keeps the checkpoint with the highest value, so only higher-is-better metrics of the val
        # split qualify, optionally of one direction (3d2d/...) or one sequence (<sequence>/...).
        names = [f"recall@{n}" for n in self.recall_at] + ["max_f1", "ap"]
        if self.select_metric.rsplit("/", 1)[-1] not in names:
            raise ValueError(f"select_metric {self.select_metric!r} is not a validation metric that picks a "
                             f"checkpoint (one of {', '.join(names)}, optionally after 3d2d/ or <sequence>/)")
        return self


class RunConfig(Strict):
    preset: PresetName = "tiny"
    data: DataConfig = DataConfig()
    model: AnyModelConfig = ModelConfig()  # one config class per model.family (models/config.py)
    loss: LossConfig = LossConfig()
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()

    @model_validator(mode="after")
    def _staged_recipe_fits_the_family(self) -> RunConfig:
        # the staged recipes train a teacher and a student: only their own family has those towers
        staged = {"cattaneo", "vxp"}
        if self.train.recipe in staged and self.model.family != self.train.recipe:
            raise ValueError(f"train.recipe={self.train.recipe} trains model.family={self.train.recipe}'s teacher "
                             f"and student, not model.family={self.model.family}")
        return self


# Training / data defaults per preset (model sizes: models.config.MODEL_PRESETS).
_RUN_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {},
    "small": {
        "data": {"num_points": 8192},
        "train": {"epochs": 20, "batch_size": 16, "grad_accum": 1, "optimizer": "adamw", "lr_image": 3e-4,
                  "lr_point": 3e-4, "lr_aggregator": 1e-3, "weight_decay": 0.05, "weight_decay_aggregator": 0.05,
                  "warmup_epochs": 1, "warmup_start_lr": 1e-5, "min_lr": 1e-6},
        "eval": {"batch_size": 32},
    },
    "tiny": {
        # No yaw augmentation and no colour jitter on the zoned synthetic world (BENCHMARKS.md, learning
        # check): the evaluation never needs rotation invariance (queries and database share the
        # driving direction), and hue jitter would erase the zone colours that go with geometry.
        # Measured on 8 short train worlds: val R@20 after 1 epoch 0.867 without vs 0.648 with yaw.
        "data": {"num_points": 2048, "workers": 0, "augment_yaw": False, "color_jitter": 0.0},
        "train": {"epochs": 10, "batch_size": 16, "grad_accum": 1, "optimizer": "adamw", "lr_image": 1e-3,
                  "lr_point": 1e-3, "lr_aggregator": 2e-3, "weight_decay": 0.01, "weight_decay_aggregator": 0.01,
                  "warmup_epochs": 1, "warmup_start_lr": 1e-4, "min_lr": 1e-5, "log_every": 5,
                  # fp32 on every machine: `auto` trains in bf16 on a CPU with AMX and gives another table
                  # there (issue 21: the demo's best row R@1 48.4 in bf16 vs 51.7 in fp32 on an AMD CPU)
                  "precision": "fp32"},
        "eval": {"batch_size": 64},
    },
}


# The families' published optimisation (METHOD.md sections 7 and 8) as override bundles that a study
# row or `--set` names with train.recipe=NAME. Optimisation only: batch size, accumulation, epochs and
# input sizes belong to the scale (the preset and the row); README, "Baselines", gives the paper's.
TRAIN_RECIPES: dict[str, dict[str, Any]] = {
    # AE-Spherical, and SCNN-Contrast (its encoders with InfoNCE): the image side (SphereResNet, SE and
    # its NetVLAD) by SGD lr 0.005, momentum 0.999, dampening 0.8, weight decay 1e-3, StepLR 5 / 0.5;
    # the point side (PointNetVLAD and its Loupe) by its own Adam lr 1e-4 (no weight decay is given:
    # Adam's default, 0), StepLR 2 / 0.8; no warm-up.
    "ae_spherical": {
        "train.optimizer": "sgd", "train.lr_image": 0.005, "train.lr_aggregator": 0.005, "train.momentum": 0.999,
        "train.dampening": 0.8, "train.weight_decay": 1e-3, "train.weight_decay_aggregator": 1e-3,
        "train.schedule": "step", "train.step_size": 5, "train.gamma": 0.5, "train.warmup_epochs": 0,
        "train.point_optimizer": "adam", "train.lr_point": 1e-4, "train.weight_decay_point": 0.0,
        "train.step_size_point": 2, "train.gamma_point": 0.8,
    },
    # Cattaneo et al. and VXP (METHOD.md section 9): staged, teacher then student (orchestrator/train/stages.py
    # sets each stage's frozen tower, loss and Adam rate per epoch); here the optimiser they share.
    "cattaneo": {"train.optimizer": "adam", "train.weight_decay": 1e-6, "train.weight_decay_aggregator": 1e-6,
                 "train.warmup_epochs": 0, "train.point_optimizer": "shared"},
    "vxp": {"train.optimizer": "adam", "train.weight_decay": 1e-6, "train.weight_decay_aggregator": 1e-6,
            "train.warmup_epochs": 0, "train.point_optimizer": "shared"},
    # SaliencyI2PLoc [paper] (section 7): the paper preset's optimisation, for a row at another preset.
    "saliencyi2ploc": {f"train.{key}": TrainConfig.model_fields[key].default for key in (
        "optimizer", "momentum", "dampening", "lr_image", "lr_point", "lr_aggregator", "weight_decay",
        "weight_decay_aggregator", "warmup_epochs", "warmup_start_lr", "min_lr", "schedule", "point_optimizer")},
}


def preset_dict(preset: str, *, family: str = DEFAULT_FAMILY) -> dict[str, Any]:
    """The nested dict of a preset's values (only what differs from the field defaults); its model
    keys are those the family reads (a preset sizes every family)."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}{suggest(preset, PRESETS)}; choose one of {', '.join(PRESETS)}")
    out = copy.deepcopy(_RUN_PRESETS[preset])
    out["preset"] = preset
    keys = set(family_keys(family))
    model = {k: v for k, v in MODEL_PRESETS[preset].items() if k in keys}
    out["model"] = {**copy.deepcopy(model), **out.get("model", {})}
    out["loss"] = {**copy.deepcopy(LOSS_PRESETS[preset]), **out.get("loss", {})}
    return out


def resolve_config(
    *, preset: str = "tiny", overrides: Mapping[str, Any] | None = None, source: str = "--set"
) -> RunConfig:
    """Build a RunConfig from a preset and dotted overrides {"loss.euc_weight": 0, ...}.

    `source` names where the overrides came from (a study file row, `--set`) in error messages.
    """
    family = (overrides or {}).get("model.family", DEFAULT_FAMILY)
    family = family if isinstance(family, str) else DEFAULT_FAMILY  # a wrong type: the validation names it
    tree = _with_overrides(preset_dict(preset, family=family), overrides, source=source)
    train = tree.get("train")
    recipe = train.get("recipe") if isinstance(train, dict) else None
    if isinstance(recipe, str) and recipe in TRAIN_RECIPES:  # an unknown name: the validation names it
        # preset, then the recipe, then every explicit key (a row's own values win over the recipe's)
        tree = _with_overrides(_with_overrides(preset_dict(preset, family=family), TRAIN_RECIPES[recipe],
                                               source=source),
                               overrides, source=source)
    return validate_tree(tree, source=source)


def _with_overrides(tree: dict[str, Any], overrides: Mapping[str, Any] | None, *, source: str) -> dict[str, Any]:
    for dotted, value in (overrides or {}).items():
        set_dotted(tree, dotted, value, source=source)
    return tree


def validate_tree(tree: Mapping[str, Any], *, source: str) -> RunConfig:
    try:
        return RunConfig.model_validate(tree)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source=source)) from None


def set_dotted(tree: dict[str, Any], dotted: str, value: Any, *, source: str) -> None:
    """Set tree[a][b] = value for "a.b", checking each key against the schema first."""
    parts = dotted.split(".")
    model: type[BaseModel] | None = RunConfig
    node = tree
    for depth, key in enumerate(parts):
        fields = model.model_fields if model is not None else {}
        if key not in fields:
            where = ".".join(parts[:depth]) or "the config"
            raise ConfigError(
                f"{source}: unknown key {dotted!r} ({key!r} is not a field of {where}"
                f"{suggest(key, fields)})"
            )
        if depth == len(parts) - 1:
            node[key] = value
            return
        # the model section is a union by family: its keys are checked against every family's here,
        # against the chosen family's when the tree is validated
        annotation = ModelKeys if (model is RunConfig and key == "model") else fields[key].annotation
        if not (isinstance(annotation, type) and issubclass(annotation, BaseModel)):
            raise ConfigError(f"{source}: {'.'.join(parts[: depth + 1])!r} is a value, not a section (in {dotted!r})")
        model = annotation
        node = node.setdefault(key, {})


def parse_set_options(items: Iterable[str]) -> dict[str, Any]:
    """Parse `--set a.b=value` strings; values are YAML scalars or flow collections."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected key=value, e.g. --set loss.euc_weight=0.5")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError as err:
            raise ConfigError(f"--set {item!r}: value is not valid YAML ({err.problem})") from None
        out[key.strip()] = value
    return out


# What a config hash looks like; every name read back from a shared storage that becomes a path
# (a queued run's hash, a tuning trial's key) must match it before it is used.
HASH_PATTERN = re.compile(r"[0-9a-f]{12}")


# Keys added after config hashes were in use, per section: left out of the hash while at their
# defaults, so the configs of earlier runs keep their hashes (and their finished runs stay done).
_LATE_KEYS: dict[str, tuple[str, ...]] = {
    "train": ("threads", "compile",  # thread pinning, torch.compile
              # per-side optimisers, StepLR, recipes
              "dampening", "schedule", "step_size", "gamma", "point_optimizer", "momentum_point",
              "dampening_point", "weight_decay_point", "step_size_point", "gamma_point", "recipe"),
    "model": ("attention",),
    "loss": ("triplet_anchors",),
}
_SECTION_MODELS: dict[str, type[BaseModel]] = {"train": TrainConfig, "model": ModelConfig, "loss": LossConfig}


def config_hash(cfg: RunConfig) -> str:
    """Stable 12-hex-digit identity of a resolved config (canonical JSON, sorted keys)."""
    dumped = cfg.model_dump(mode="json")
    dumped["model"] = hash_view(cfg.model, preset=cfg.preset)  # the split by family moves no hash
    for section, keys in _LATE_KEYS.items():
        fields = _SECTION_MODELS[section].model_fields
        for key in keys:
            if key in dumped[section] and dumped[section][key] == fields[key].default:
                del dumped[section][key]
    blob = json.dumps(dumped, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def flatten_config(cfg: RunConfig) -> dict[str, str]:
    """{"model.saliency": "True", ...}: the form MLflow params and report columns use."""
    return {k: json.dumps(v) if isinstance(v, list | tuple) else str(v)
            for k, v in flatten(cfg.model_dump(mode="json")).items()}


def config_to_yaml(cfg: RunConfig) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)


def format_validation_error(err: ValidationError, *, source: str) -> str:
    """One clause per problem: `source: key.path: what was expected, got what` (see orchestrator.schema)."""
    return _format(err, source=source, root=RunConfig)
