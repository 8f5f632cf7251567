"""Descriptors of an evaluation split (queries: images; database: point clouds) and their retrieval metrics.

The same encoding serves the validation of every epoch, the final test evaluation (runner) and
`i2ploc eval`; the loaders here are also what the training loop iterates.
"""

from __future__ import annotations

import random
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from models.i2ploc import SaliencyI2PLoc
from orchestrator import evaluate
from orchestrator.config import RunConfig
from orchestrator.train.precision import autocast

# Validation, the test split and `i2ploc eval` encode in fp32 whatever the training precision, so
# that reported numbers do not depend on whether the machine has bf16 units (issue 15 item 2).
EVAL_PRECISION = "fp32"


def make_loader(ds: Dataset, *, batch_size: int, shuffle: bool, seed: int, workers: int, drop_last: bool = False,
                skip: int = 0) -> DataLoader:
    """A loader whose order is a function of `seed` alone; `skip` leaves out the first `skip` items of
    that order without reading them (a run resumed in the middle of an epoch)."""
    # An explicit generator: shuffling and worker seeds never draw from (and so never shift) the
    # global torch RNG, and the order of epoch e is a function of (seed, e) alone.
    gen = torch.Generator()
    gen.manual_seed(seed)
    if skip == 0:
        return DataLoader(ds, batch_size=batch_size, shuffle=shuffle, num_workers=workers, drop_last=drop_last,
                          generator=gen, worker_init_fn=_worker_init if workers else None,
                          persistent_workers=False)
    order = shuffled_order(len(ds), seed=seed) if shuffle else list(range(len(ds)))
    return DataLoader(ds, batch_size=batch_size, sampler=order[skip:], num_workers=workers, drop_last=drop_last,
                      generator=gen, worker_init_fn=_worker_init if workers else None, persistent_workers=False)


def shuffled_order(n: int, *, seed: int) -> list[int]:
    """The item order of `make_loader(shuffle=True, seed=seed)`: the loader first draws its workers'
    base seed from the generator, then the sampler's permutation (a test keeps the two equal)."""
    gen = torch.Generator()
    gen.manual_seed(seed)
    torch.empty((), dtype=torch.int64).random_(generator=gen)
    return torch.randperm(n, generator=gen).tolist()


def _worker_init(worker_id: int) -> None:
    # torch gives each worker a distinct seed derived from the loader's generator; python and
    # numpy in the worker would otherwise start from the same forked state in every worker.
    seed = torch.initial_seed() % 2**32
    random.seed(seed)
    np.random.seed(seed)


@torch.no_grad()
def encode_split(*, model: SaliencyI2PLoc, split: Any, batch_size: int, device: torch.device, precision: str,
                 workers: int = 0) -> dict[str, np.ndarray]:
    """Descriptors and positions of an EvalSplit's queries (images) and database (point clouds)."""
    was_training = model.training
    model.eval()
    out: dict[str, list[np.ndarray]] = {"img": [], "img_pos": [], "pc": [], "pc_pos": []}
    try:
        for batch in make_loader(split.queries, batch_size=batch_size, shuffle=False, seed=0, workers=workers):
            with autocast(device, precision):
                d = model.encode_image(batch["image"].to(device)).descriptor
            out["img"].append(d.float().cpu().numpy())
            out["img_pos"].append(batch["position"].double().numpy())
        for batch in make_loader(split.database, batch_size=batch_size, shuffle=False, seed=0, workers=workers):
            with autocast(device, precision):
                d = model.encode_points(batch["neighborhoods"].to(device), batch["centers"].to(device)).descriptor
            out["pc"].append(d.float().cpu().numpy())
            out["pc_pos"].append(batch["position"].double().numpy())
    finally:
        model.train(was_training)
    enc = {k: np.concatenate(v) if v else np.zeros((0, 2)) for k, v in out.items()}
    # Sequence of each item (loaders keep the dataset order): evaluation matches within a sequence.
    for key, items in (("img_seq", split.queries), ("pc_seq", split.database)):
        if getattr(items, "sequences", None) is not None:
            enc[key] = np.asarray(items.sequences)
    return enc


def encode_normalised(*, model: SaliencyI2PLoc, split: Any, cfg: RunConfig, device: torch.device,
                      precision: str = EVAL_PRECISION) -> dict[str, np.ndarray]:
    """`encode_split` with unit-length descriptors: what evaluation and the diagnostics both take."""
    enc = encode_split(model=model, split=split, batch_size=cfg.eval.batch_size, device=device, precision=precision,
                       workers=cfg.data.workers)
    # Descriptors computed under bf16 are renormalised in fp32 so that cosine = dot product holds.
    for key in ("img", "pc"):
        enc[key] = enc[key] / np.maximum(np.linalg.norm(enc[key], axis=1, keepdims=True), 1e-12)
    return enc


def evaluate_encoded(*, enc: Mapping[str, np.ndarray], cfg: RunConfig) -> evaluate.EvalResult:
    return evaluate.evaluate_split(image_descriptors=enc["img"], image_positions=enc["img_pos"],
                                   point_descriptors=enc["pc"], point_positions=enc["pc_pos"],
                                   radius=cfg.eval.positive_radius, recall_ns=cfg.eval.recall_at,
                                   no_positive=cfg.eval.no_positive, f1=cfg.eval.f1,
                                   image_groups=enc.get("img_seq"), point_groups=enc.get("pc_seq"))


def evaluate_model(*, model: SaliencyI2PLoc, split: Any, cfg: RunConfig, device: torch.device,
                   precision: str = EVAL_PRECISION) -> evaluate.EvalResult:
    return evaluate_encoded(enc=encode_normalised(model=model, split=split, cfg=cfg, device=device,
                                                  precision=precision), cfg=cfg)


def prefixed(metrics: Mapping[str, float], prefix: str) -> dict[str, float]:
    return {f"{prefix}/{k}": float(v) for k, v in metrics.items()}
