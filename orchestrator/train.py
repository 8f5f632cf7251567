"""The training loop of one run (METHOD.md section 7), independent of how the run is tracked.

`train(...)` takes the resolved config, the datasets, a run folder and a tracker (MLflow or a
null tracker) and returns the final metrics. It validates before training (epoch 0 = the
untrained model) and after every epoch, keeps the best checkpoint by a validation metric, and
evaluates the test split once, from the best checkpoint, drawing the diagnostic plots of that
evaluation into `run_dir/plots` (the runner logs them). Checkpoints are written atomically
every epoch; when `run_dir/last.pt` exists the loop continues from it and, at an epoch
boundary, reproduces the uninterrupted run exactly (same batches, same RNG draws).
"""

from __future__ import annotations

import logging
import math
import os
import random
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from torch.utils.data import DataLoader, Dataset

from models.i2ploc import SaliencyI2PLoc, build_model
from models.losses import I2PLoss, build_loss
from orchestrator import evaluate
from orchestrator.config import RunConfig, TrainConfig, config_hash
from orchestrator.log import console
from orchestrator.tracking import NullTracker, RunTracker

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "i2ploc-checkpoint/1"
LOSS_TERMS = ("total", "infonce", "euc", "hyp", "angle")
DIAGNOSTIC_EXAMPLES = 3  # test queries shown with saliency, clusters and top-5 retrieval

EpochCallback = Callable[[int, Mapping[str, float]], None]


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite; the message names the step and every loss term."""


# ------------------------------------------------------------------ precision


def bf16_pays_on_cpu() -> bool:
    """Whether CPU bf16 autocast is the measured-faster choice on this CPU.

    Rule (benchmarks/bench_precision.py): bf16 pays only where the CPU has native bf16 matrix
    units (AMX-BF16 or AVX512-BF16); without them PyTorch emulates bf16 and a step is slower.
    """
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return " amx_bf16" in flags or " avx512_bf16" in flags


def resolve_precision(precision: str, *, device: torch.device) -> str:
    """"auto" -> "bf16" on a GPU with bf16 support and on a CPU with native bf16 units, else "fp32"."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if bf16_pays_on_cpu() else "fp32"


def autocast(device: torch.device, precision: str) -> Any:
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return nullcontext()


# ------------------------------------------------------------------ schedule


def lr_at(*, step: int, base_lr: float, warmup_steps: int, total_steps: int, warmup_start_lr: float,
          min_lr: float) -> float:
    """Learning rate at optimiser step `step` (0-based): linear warm-up, then cosine to min_lr.

    Warm-up starts at min(warmup_start_lr, base_lr) so a group whose own rate is below the
    warm-up start (the paper's point tower, 1e-5 vs 5e-6 is fine, but e.g. 1e-6) never overshoots.
    """
    if step < warmup_steps:
        start = min(warmup_start_lr, base_lr)
        return start + (base_lr - start) * step / warmup_steps
    span = max(1, total_steps - warmup_steps)
    t = min(1.0, (step - warmup_steps) / span)
    floor = min(min_lr, base_lr)
    return floor + 0.5 * (base_lr - floor) * (1 + math.cos(math.pi * t))


@dataclass(frozen=True)
class GroupSpec:
    name: str
    lr: float
    weight_decay: float


def build_optimizer(*, model: SaliencyI2PLoc, loss: I2PLoss, train: TrainConfig
                    ) -> tuple[torch.optim.Optimizer, list[GroupSpec]]:
    """One parameter group per tower and one for the aggregators (+ the learnable temperature)."""
    groups = model.parameter_groups()
    specs = {
        "image": GroupSpec("image", train.lr_image, train.weight_decay),
        "point": GroupSpec("point", train.lr_point, train.weight_decay),
        "aggregator": GroupSpec("aggregator", train.lr_aggregator, train.weight_decay_aggregator),
        # The temperature is a scalar of the loss; decaying it towards 0 would sharpen the softmax
        # for no reason, so no weight decay. It learns at the aggregator rate.
        "temperature": GroupSpec("temperature", train.lr_aggregator, 0.0),
    }
    temp = [p for p in loss.parameters() if p.requires_grad]
    if temp:
        groups = {**groups, "temperature": temp}
    param_groups, used = [], []
    for name, params in groups.items():
        if not params:
            continue  # e.g. a fully frozen image tower
        spec = specs[name]
        param_groups.append({"params": params, "lr": spec.lr, "weight_decay": spec.weight_decay, "name": name})
        used.append(spec)
    if not param_groups:
        raise ValueError("the model has no trainable parameters")
    if train.optimizer == "sgd":
        opt: torch.optim.Optimizer = torch.optim.SGD(param_groups, lr=used[0].lr, momentum=train.momentum)
    else:
        opt = torch.optim.AdamW(param_groups, lr=used[0].lr)
    return opt, used


# ------------------------------------------------------------------ RNG state (weights_only-safe)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _worker_init(worker_id: int) -> None:
    # torch gives each worker a distinct seed derived from the loader's generator; python and
    # numpy in the worker would otherwise start from the same forked state in every worker.
    seed = torch.initial_seed() % 2**32
    random.seed(seed)
    np.random.seed(seed)


def rng_state() -> dict[str, Any]:
    """Every global RNG's state as tensors and plain types (loadable with weights_only=True)."""
    version, internal, gauss = random.getstate()
    np_state = np.random.get_state(legacy=False)
    out: dict[str, Any] = {
        "python_version": int(version),
        "python_state": torch.tensor(internal, dtype=torch.int64),
        "python_gauss": gauss,
        "numpy_key": torch.from_numpy(np_state["state"]["key"].astype(np.int64)),
        "numpy_pos": int(np_state["state"]["pos"]),
        "numpy_has_gauss": int(np_state["has_gauss"]),
        "numpy_gauss": float(np_state["gauss"]),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def set_rng_state(state: Mapping[str, Any]) -> None:
    random.setstate((state["python_version"], tuple(int(x) for x in state["python_state"].tolist()),
                     state["python_gauss"]))
    np.random.set_state({
        "bit_generator": "MT19937",
        "state": {"key": state["numpy_key"].numpy().astype(np.uint32), "pos": state["numpy_pos"]},
        "has_gauss": state["numpy_has_gauss"], "gauss": state["numpy_gauss"],
    })
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# ------------------------------------------------------------------ checkpoints


def save_atomic(obj: Mapping[str, Any], path: Path) -> None:
    """torch.save to a temp file in the same folder, then rename: a crash never leaves half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(dict(obj), tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_checkpoint(path: Path) -> dict[str, Any]:
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not an i2ploc checkpoint (format {ckpt.get('format') if isinstance(ckpt, dict) else None!r})")
    return ckpt


def read_run_id(run_dir: Path) -> str | None:
    """The MLflow run id stored in run_dir/last.pt (None when there is no checkpoint yet)."""
    path = run_dir / "last.pt"
    if not path.is_file():
        return None
    return load_checkpoint(path).get("mlflow_run_id") or None


# ------------------------------------------------------------------ evaluation


@torch.no_grad()
def encode_split(*, model: SaliencyI2PLoc, split: Any, batch_size: int, device: torch.device, precision: str,
                 workers: int = 0) -> dict[str, np.ndarray]:
    """Descriptors and positions of an EvalSplit's queries (images) and database (point clouds)."""
    was_training = model.training
    model.eval()
    out: dict[str, list[np.ndarray]] = {"img": [], "img_pos": [], "pc": [], "pc_pos": []}
    try:
        for batch in _loader(split.queries, batch_size=batch_size, shuffle=False, seed=0, workers=workers):
            with autocast(device, precision):
                d = model.encode_image(batch["image"].to(device)).descriptor
            out["img"].append(d.float().cpu().numpy())
            out["img_pos"].append(batch["position"].double().numpy())
        for batch in _loader(split.database, batch_size=batch_size, shuffle=False, seed=0, workers=workers):
            with autocast(device, precision):
                d = model.encode_points(batch["neighborhoods"].to(device), batch["centers"].to(device)).descriptor
            out["pc"].append(d.float().cpu().numpy())
            out["pc_pos"].append(batch["position"].double().numpy())
    finally:
        model.train(was_training)
    return {k: np.concatenate(v) if v else np.zeros((0, 2)) for k, v in out.items()}


def encode_normalised(*, model: SaliencyI2PLoc, split: Any, cfg: RunConfig, device: torch.device, precision: str
                      ) -> dict[str, np.ndarray]:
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
                                   no_positive=cfg.eval.no_positive)


def evaluate_model(*, model: SaliencyI2PLoc, split: Any, cfg: RunConfig, device: torch.device, precision: str
                   ) -> evaluate.EvalResult:
    return evaluate_encoded(enc=encode_normalised(model=model, split=split, cfg=cfg, device=device,
                                                  precision=precision), cfg=cfg)


@dataclass(frozen=True)
class Diagnostics:
    plots: dict[str, Path]  # {plot name: PNG}, e.g. "pr_curve", "retrieval_0"
    seconds: float  # rendering time (the overhead benchmark reads it)
    error: str | None = None  # why rendering stopped early (the plots written until then are kept)


def write_diagnostics(*, model: SaliencyI2PLoc, split: Any, enc: Mapping[str, np.ndarray],
                      result: evaluate.EvalResult, cfg: RunConfig, out_dir: Path) -> Diagnostics:
    """The per-run PNGs of an evaluated split from its descriptors and retrieval (nothing is encoded again).

    A figure that fails to draw must not cost the run its trained model and metrics: the error is
    logged with its traceback and returned, and the run carries on.
    """
    from orchestrator.diagnostics import write_run_diagnostics  # matplotlib only where figures are made

    t0 = time.monotonic()
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.glob("*.png"):  # an earlier attempt's (resume): only this model's plots get logged
        stale.unlink()
    full = cfg.eval.diagnostics
    try:
        written = write_run_diagnostics(
            model=model, split=split, query_descriptors=enc["img"], database_descriptors=enc["pc"],
            query_positions=enc["img_pos"], database_positions=enc["pc_pos"], out_dir=out_dir,
            positive_radius=cfg.eval.positive_radius, no_positive=cfg.eval.no_positive,
            num_examples=DIAGNOSTIC_EXAMPLES if full else 0, embedding=full, seed=cfg.train.seed, evaluated=result.image_to_points)
        error = None
    except Exception as err:
        log.exception("diagnostic plots of the %s split failed", getattr(split, "name", "?"))
        error = f"{type(err).__name__}: {err}"
        # what was written before the failure is still worth keeping
        written = {p.stem: p for p in sorted(out_dir.glob("*.png"))}
    return Diagnostics(plots=written, seconds=time.monotonic() - t0, error=error)


def prefixed(metrics: Mapping[str, float], prefix: str) -> dict[str, float]:
    return {f"{prefix}/{k}": float(v) for k, v in metrics.items()}


# ------------------------------------------------------------------ the loop


@dataclass
class TrainResult:
    metrics: dict[str, float]  # best-epoch "val/..." and final "test/..." (absent when stopped early)
    best_epoch: int
    epochs_done: int
    stop_reason: str | None = None  # "max_minutes" when the budget ended training
    test: evaluate.EvalResult | None = None
    history: list[dict[str, float]] = field(default_factory=list)  # val metrics per epoch, epoch 0 first
    diagnostics: Diagnostics | None = None  # the test split's PNGs (under run_dir/plots)


def _loader(ds: Dataset, *, batch_size: int, shuffle: bool, seed: int, workers: int, drop_last: bool = False
            ) -> DataLoader:
    # An explicit generator: shuffling and worker seeds never draw from (and so never shift) the
    # global torch RNG, and the order of epoch e is a function of (seed, e) alone.
    gen = torch.Generator()
    gen.manual_seed(seed)
    return DataLoader(ds, batch_size=batch_size, shuffle=shuffle, num_workers=workers, drop_last=drop_last,
                      generator=gen, worker_init_fn=_worker_init if workers else None,
                      persistent_workers=False)


def _device(name: str | None) -> torch.device:
    if name:
        return torch.device(name)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


@contextmanager
def _progress(quiet: bool) -> Iterator[Progress]:
    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=console,
        disable=quiet,
        transient=False,
    )
    with progress:
        yield progress


def train(
    cfg: RunConfig,
    *,
    datasets: Any,
    run_dir: Path,
    tracker: RunTracker | None = None,
    epoch_callback: EpochCallback | None = None,
    quiet: bool = True,
    device: str | None = None,
) -> TrainResult:
    """Train one run; resumes from run_dir/last.pt when it exists. Raises TrainingDiverged on NaN/inf."""
    tracker = tracker or NullTracker()
    dev = _device(device)
    precision = resolve_precision(cfg.train.precision, device=dev)
    tc = cfg.train
    run_dir.mkdir(parents=True, exist_ok=True)
    last_path, best_path = run_dir / "last.pt", run_dir / "best.pt"
    select_key = f"val/{cfg.eval.select_metric}"

    seed_everything(tc.seed)
    model = build_model(cfg.model).to(dev)  # initial weights are a function of the seed
    loss_fn = build_loss(cfg.loss).to(dev)
    optimizer, specs = build_optimizer(model=model, loss=loss_fn, train=tc)
    n_batches = len(datasets.train) // tc.batch_size  # drop_last: InfoNCE needs >= 2 pairs per batch
    if n_batches == 0:
        raise ValueError(f"train split has {len(datasets.train)} pairs, fewer than train.batch_size={tc.batch_size}")
    steps_per_epoch = math.ceil(n_batches / tc.grad_accum)
    total_steps, warmup_steps = tc.epochs * steps_per_epoch, tc.warmup_epochs * steps_per_epoch

    start_epoch, step = 0, 0
    best_metric, best_epoch = -math.inf, 0
    history: list[dict[str, float]] = []
    elapsed_before = 0.0
    if last_path.is_file():
        ckpt = load_checkpoint(last_path)
        model.load_state_dict(ckpt["model"])
        loss_fn.load_state_dict(ckpt["loss"])
        optimizer.load_state_dict(ckpt["optimizer"])
        start_epoch, step = int(ckpt["epoch"]), int(ckpt["schedule"]["step"])
        best_metric, best_epoch = float(ckpt["best_metric"]), int(ckpt["best_epoch"])
        history = [dict(h) for h in ckpt["history"]]
        elapsed_before = float(ckpt.get("elapsed_s", 0.0))
        set_rng_state(ckpt["rng"])
        log.info("resuming from %s at epoch %d (step %d)", last_path, start_epoch, step)

    def checkpoint(epoch: int) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT, "config": cfg.model_dump(mode="json"), "config_hash": config_hash(cfg),
            "model": model.state_dict(), "loss": loss_fn.state_dict(), "optimizer": optimizer.state_dict(),
            "schedule": {"step": step, "steps_per_epoch": steps_per_epoch, "total_steps": total_steps},
            "epoch": epoch, "rng": rng_state(), "best_metric": best_metric, "best_epoch": best_epoch,
            "history": history, "mlflow_run_id": tracker.run_id, "elapsed_s": elapsed_before + time.monotonic() - t0,
        }

    def validate(epoch: int) -> dict[str, float]:
        nonlocal best_metric, best_epoch
        res = evaluate_model(model=model, split=datasets.val, cfg=cfg, device=dev, precision=precision)
        metrics = prefixed(res.metrics, "val")
        history.append(metrics)
        value = metrics.get(select_key)
        if value is None:
            raise ValueError(f"eval.select_metric={cfg.eval.select_metric!r} is not a validation metric "
                             f"(have {', '.join(sorted(k[4:] for k in metrics))})")
        if epoch == 0 or value > best_metric:  # strict: the earliest epoch wins ties
            best_metric, best_epoch = value, epoch
            save_atomic({"format": CHECKPOINT_FORMAT, "config": cfg.model_dump(mode="json"), "epoch": epoch,
                         "model": model.state_dict(), "metrics": metrics, "mlflow_run_id": tracker.run_id}, best_path)
        return metrics

    t0 = time.monotonic()
    stop_reason = None
    with _progress(quiet) as progress:
        epoch_task = progress.add_task("epochs", total=tc.epochs, completed=start_epoch, info="")
        if start_epoch == 0 and not history:
            metrics = validate(0)
            tracker.log_metrics(metrics, step=0)
            tracker.flush()
            _epoch_line(0, metrics, quiet=quiet)
            if epoch_callback:
                epoch_callback(0, metrics)
            save_atomic(checkpoint(0), last_path)
        last_epoch_s = 0.0
        for epoch in range(start_epoch + 1, tc.epochs + 1):
            # The budget is kept, not just noticed: an epoch that would end past it (judged by the
            # previous epoch's duration) is not started.
            if tc.max_minutes is not None and (elapsed_before + time.monotonic() - t0 + last_epoch_s
                                               > tc.max_minutes * 60):
                stop_reason = "max_minutes"
                log.info("time budget of %.1f min reached: stopping after epoch %d", tc.max_minutes, epoch - 1)
                break
            t_epoch = time.monotonic()
            step = _train_epoch(
                model=model, loss_fn=loss_fn, optimizer=optimizer, specs=specs, cfg=cfg, datasets=datasets,
                epoch=epoch, step=step, n_batches=n_batches, warmup_steps=warmup_steps, total_steps=total_steps,
                device=dev, precision=precision, tracker=tracker, progress=progress,
            )
            train_time = time.monotonic() - t_epoch
            metrics = validate(epoch)
            tracker.log_metrics({**metrics, "train/epoch_time_s": train_time,
                                 "train/eval_time_s": time.monotonic() - t_epoch - train_time}, step=epoch)
            tracker.flush()
            progress.update(epoch_task, completed=epoch, info=f"{select_key} {metrics[select_key]:.3f}")
            _epoch_line(epoch, metrics, quiet=quiet)
            save_atomic(checkpoint(epoch), last_path)
            last_epoch_s = time.monotonic() - t_epoch
            if epoch_callback:
                epoch_callback(epoch, metrics)

    epochs_done = int(load_checkpoint(last_path)["epoch"])
    best = torch.load(best_path, map_location="cpu", weights_only=True)
    model.load_state_dict(best["model"])
    enc = encode_normalised(model=model, split=datasets.test, cfg=cfg, device=dev, precision=precision)
    test = evaluate_encoded(enc=enc, cfg=cfg)
    diag = write_diagnostics(model=model, split=datasets.test, enc=enc, result=test, cfg=cfg, out_dir=run_dir / "plots")
    final = {**dict(best["metrics"]), **prefixed(test.metrics, "test"), "best_epoch": float(best_epoch)}
    return TrainResult(metrics=final, best_epoch=best_epoch, epochs_done=epochs_done, stop_reason=stop_reason,
                       test=test, history=history, diagnostics=diag)


def _epoch_line(epoch: int, metrics: Mapping[str, float], *, quiet: bool) -> None:
    parts = [f"{k[4:]} {metrics[k]:.3f}" for k in ("val/recall@1", "val/recall@5", "val/recall@20", "val/max_f1")
             if k in metrics]
    (log.debug if quiet else log.info)("epoch %d: %s", epoch, ", ".join(parts))


def _train_epoch(
    *, model: SaliencyI2PLoc, loss_fn: I2PLoss, optimizer: torch.optim.Optimizer, specs: list[GroupSpec],
    cfg: RunConfig, datasets: Any, epoch: int, step: int, n_batches: int, warmup_steps: int, total_steps: int,
    device: torch.device, precision: str, tracker: RunTracker, progress: Progress,
) -> int:
    tc = cfg.train
    model.train()
    # The order of epoch e depends only on (seed, e): resuming at an epoch boundary sees the same batches.
    loader = _loader(datasets.train, batch_size=tc.batch_size, shuffle=True, seed=tc.seed * 100_003 + epoch,
                     workers=cfg.data.workers, drop_last=True)
    task = progress.add_task(f"epoch {epoch}", total=n_batches, info="")
    sums = dict.fromkeys(LOSS_TERMS, 0.0)
    seen = 0
    t_log = t_start = time.monotonic()
    samples_since = 0
    optimizer.zero_grad(set_to_none=True)
    for i, batch in enumerate(loader):
        in_step = i % tc.grad_accum
        if in_step == 0:
            for group, spec in zip(optimizer.param_groups, specs, strict=True):
                group["lr"] = lr_at(step=step, base_lr=spec.lr, warmup_steps=warmup_steps, total_steps=total_steps,
                                    warmup_start_lr=tc.warmup_start_lr, min_lr=tc.min_lr)
        with autocast(device, precision):
            img, pc = model(batch["image"].to(device), batch["neighborhoods"].to(device), batch["centers"].to(device))
        # The loss in fp32: the relation terms and the softmax are sensitive to bf16 rounding.
        terms = loss_fn(img.descriptor.float(), pc.descriptor.float())
        total = terms["total"]
        if not torch.isfinite(total):
            values = ", ".join(f"{k}={float(v.detach()):.4g}" for k, v in terms.items())
            raise TrainingDiverged(f"non-finite loss at epoch {epoch}, optimiser step {step} "
                                   f"(micro-batch {i}): {values}")
        (total / tc.grad_accum).backward()
        bs = batch["image"].shape[0]
        for k in LOSS_TERMS:
            sums[k] += float(terms[k].detach()) * bs
        seen += bs
        samples_since += bs
        last_in_epoch = i == n_batches - 1
        if in_step == tc.grad_accum - 1 or last_in_epoch:
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            step += 1
            if step % tc.log_every == 0 or last_in_epoch:
                now = time.monotonic()
                rate = samples_since / max(now - t_log, 1e-9)
                metrics = {f"train/{'loss' if k == 'total' else k}": float(terms[k].detach()) for k in LOSS_TERMS}
                metrics.update({f"train/lr_{g['name']}": g["lr"] for g in optimizer.param_groups})
                metrics["train/samples_per_s"] = rate
                if loss_fn.log_temperature is not None:
                    metrics["train/temperature"] = float(loss_fn.temperature)
                tracker.log_metrics(metrics, step=step)
                t_log, samples_since = now, 0
        rate_now = seen / max(time.monotonic() - t_start, 1e-9)
        progress.update(task, advance=1, info=f"loss {sums['total'] / max(seen, 1):.4f}  {rate_now:.1f} samples/s")
        if last_in_epoch:
            break
    progress.remove_task(task)
    tracker.log_metrics({"train/epoch_loss": sums["total"] / max(seen, 1)}, step=step)
    return step
