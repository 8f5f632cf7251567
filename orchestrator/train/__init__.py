"""Training of one run, by concern: the loop (`loop`), checkpoint I/O (`checkpoint`), the encoding of
evaluation splits (`encode`), the optimiser and schedule (`optim`) and the arithmetic (`precision`).

The names below are the package's public API; the runner (`orchestrator.runner`) draws the
diagnostics and evaluates the test split from the checkpoint the loop selected.
"""

from orchestrator.train.checkpoint import (
    CHECKPOINT_FORMAT,
    load_checkpoint,
    load_weights,
    read_run_id,
    rng_state,
    save_atomic,
    seed_everything,
    set_rng_state,
)
from orchestrator.train.encode import (
    EVAL_PRECISION,
    encode_normalised,
    encode_split,
    evaluate_encoded,
    evaluate_model,
    prefixed,
)
from orchestrator.train.loop import TrainingDiverged, TrainResult, train
from orchestrator.train.numerics import apply_threads, numerics_tags
from orchestrator.train.optim import GroupSpec, build_optimizer, lr_at
from orchestrator.train.precision import autocast, bf16_pays_on_cpu, resolve_device, resolve_precision

__all__ = [
    "CHECKPOINT_FORMAT", "EVAL_PRECISION", "GroupSpec", "TrainResult", "TrainingDiverged", "apply_threads", "autocast", "bf16_pays_on_cpu",
    "build_optimizer", "encode_normalised", "encode_split", "evaluate_encoded", "evaluate_model", "load_checkpoint",
    "load_weights", "lr_at", "numerics_tags", "prefixed", "read_run_id", "resolve_device", "resolve_precision", "rng_state", "save_atomic",
    "seed_everything", "set_rng_state", "train",
]
