"""The training loop of one run (METHOD.md section 7), independent of how the run is tracked.

`train(...)` takes the resolved config, the datasets, a run folder and a tracker (MLflow or a
null tracker) and returns the selected checkpoint's validation metrics. It validates before
training (epoch 0 = the untrained model) and after every epoch and keeps the best checkpoint by
a validation metric; the test split is not touched here (the runner evaluates it once, from
best.pt). Checkpoints are written atomically every epoch; when `run_dir/last.pt` exists the loop
continues from it and reproduces the uninterrupted run exactly (same batches, same RNG draws).

A stop requested by a signal (orchestrator.train.stop) is honoured after the current optimiser
step: the loop writes a checkpoint of that exact point (the epoch in progress, how many of its
batches are done, the epoch's running loss sums, every RNG state) and raises `Preempted`. Resuming
from it skips the batches already trained (without reading them) and continues the same epoch:
with `data.workers: 0` the result is bit-identical to the uninterrupted run; with loader worker
processes the training items' random draws (subsample pool, augmentation) come from the workers'
own streams, which restart, so the order is identical and the draws are not.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from models.i2ploc import SaliencyI2PLoc
from models.losses import I2PLoss, build_loss
from orchestrator import stop
from orchestrator.config import RunConfig, config_hash
from orchestrator.log import console
from orchestrator.tracking import NullTracker, RunTracker
from orchestrator.train.checkpoint import (
    CHECKPOINT_FORMAT,
    load_resumable,
    load_weights,
    rng_state,
    save_atomic,
    save_resumable,
    seed_everything,
    set_rng_state,
)
from orchestrator.train.encode import evaluate_model, make_loader, prefixed
from orchestrator.train.numerics import apply_threads
from orchestrator.train.optim import GroupSpec, Optimizers, build_optimizer, scheduled_lr
from orchestrator.train.precision import TrainForward, resolve_device, resolve_precision
from orchestrator.train.stages import StagePlan, check_resumed, stage_plan
from orchestrator.weights import build_model

log = logging.getLogger(__name__)

LOSS_TERMS = ("total", "infonce", "euc", "hyp", "angle")

EpochCallback = Callable[[int, Mapping[str, float]], None]
# After every optimiser step: (epoch, micro-batches done in it, micro-batches per epoch).
StepCallback = Callable[[int, int, int], None]
# After every resumable checkpoint written: (its path, True when it is written because of a stop).
CheckpointHook = Callable[[Path, bool], None]


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite; the message names the step and every loss term."""


# ------------------------------------------------------------------ the loop


@dataclass
class TrainResult:
    metrics: dict[str, float]  # the selected epoch's "val/..." and "best_epoch"
    best_epoch: int
    epochs_done: int
    best_checkpoint: Path  # run_dir/best.pt: the model the runner evaluates on the test split
    stop_reason: str | None = None  # "max_minutes" when the budget ended training
    history: list[dict[str, float]] = field(default_factory=list)  # val metrics per epoch, epoch 0 first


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
    step_callback: StepCallback | None = None,
    checkpoint_hook: CheckpointHook | None = None,
) -> TrainResult:
    """Train one run; resumes from run_dir/last.pt when it exists. Raises TrainingDiverged on NaN/inf,
    and `stop.Preempted` after checkpointing when a stop was requested (see the module docstring)."""
    tracker = tracker or NullTracker()
    apply_threads(cfg.train.threads)
    dev = resolve_device(device)
    precision = resolve_precision(cfg.train.precision, device=dev)
    tc = cfg.train
    run_dir.mkdir(parents=True, exist_ok=True)
    best_path = run_dir / "best.pt"
    select_key = f"val/{cfg.eval.select_metric}"

    seed_everything(tc.seed)
    model = build_model(cfg.model).to(dev)  # initial weights are a function of the seed
    loss_fn = build_loss(cfg.loss).to(dev)
    optimizer, specs = build_optimizer(model=model, loss=loss_fn, train=tc)
    plan = stage_plan(recipe=tc.recipe, epochs=tc.epochs)  # staged recipes: per epoch a tower, a loss, a rate
    train_set = train_items(datasets.train, cfg=cfg)
    n_batches = len(train_set) // tc.batch_size  # drop_last: InfoNCE needs >= 2 pairs per batch
    if n_batches == 0:
        raise ValueError(f"train split has {len(train_set)} training items, fewer than train.batch_size={tc.batch_size}")
    steps_per_epoch = math.ceil(n_batches / tc.grad_accum)
    total_steps, warmup_steps = tc.epochs * steps_per_epoch, tc.warmup_epochs * steps_per_epoch

    start_epoch, step = 0, 0
    best_metric, best_epoch = -math.inf, 0
    history: list[dict[str, float]] = []
    elapsed_before = 0.0
    partial: dict[str, Any] | None = None  # the epoch a stop interrupted: where in it to go on
    ckpt = load_resumable(run_dir)
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        loss_fn.load_state_dict(ckpt["loss"])
        optimizer.load_state_dict(ckpt["optimizer"])
        start_epoch, step = int(ckpt["epoch"]), int(ckpt["schedule"]["step"])
        best_metric, best_epoch = float(ckpt["best_metric"]), int(ckpt["best_epoch"])
        history = [dict(h) for h in ckpt["history"]]
        elapsed_before = float(ckpt.get("elapsed_s", 0.0))
        set_rng_state(ckpt["rng"])
        partial = dict(ckpt["partial"]) if ckpt.get("partial") else None
        if plan is not None:  # the same stage split, else the config changed under the checkpoint
            check_resumed(plan, ckpt.get("stages"), epoch=start_epoch + 1)
        where = f" inside epoch {partial['epoch']} after {partial['batches']} batches" if partial else ""
        log.info("resuming from %s at epoch %d%s (step %d)", run_dir / "last.pt", start_epoch, where, step)
    stop_hook = checkpoint_hook or (lambda path, stopping: None)

    def checkpoint(epoch: int, *, in_epoch: dict[str, Any] | None = None) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT, "config": cfg.model_dump(mode="json"), "config_hash": config_hash(cfg),
            "model": model.state_dict(), "loss": loss_fn.state_dict(), "optimizer": optimizer.state_dict(),
            "schedule": {"step": step, "steps_per_epoch": steps_per_epoch, "total_steps": total_steps},
            "epoch": epoch, "rng": rng_state(), "best_metric": best_metric, "best_epoch": best_epoch,
            "history": history, "mlflow_run_id": tracker.run_id, "elapsed_s": elapsed_before + time.monotonic() - t0,
            "partial": in_epoch,
            "stages": plan.state(epoch + 1) if plan is not None else None,  # the stage the run goes on in
        }

    def save_resumable_checkpoint(epoch: int, *, in_epoch: dict[str, Any] | None = None) -> None:
        """last.pt (its predecessor kept), then the hook (uploads it when due, or at once when stopping)."""
        path = save_resumable(checkpoint(epoch, in_epoch=in_epoch), run_dir)
        stop_hook(path, stop.requested() is not None)

    def save_and_maybe_stop(epoch: int, *, in_epoch: dict[str, Any] | None = None, where: str) -> None:
        """The resumable checkpoint; then, if a stop was requested, Preempted."""
        save_resumable_checkpoint(epoch, in_epoch=in_epoch)
        stop.check(where)

    def validate(epoch: int) -> dict[str, float]:
        nonlocal best_metric, best_epoch
        res = evaluate_model(model=model, split=datasets.val, cfg=cfg, device=dev)  # fp32 (EVAL_PRECISION)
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

    # autocast + bf16 copies of the frozen weights (+ torch.compile when train.compile)
    forward = TrainForward(model, device=dev, precision=precision, compile=tc.compile)
    t0 = time.monotonic()
    stop_reason = None
    with _progress(quiet) as progress:
        epoch_task = progress.add_task("epochs", total=tc.epochs, completed=start_epoch, info="")
        if start_epoch == 0 and not history:
            metrics = validate(0)
            tracker.log_metrics(metrics, step=0)
            tracker.flush()
            _epoch_line(0, metrics, quiet=quiet)
            save_resumable_checkpoint(0)
            if epoch_callback:
                epoch_callback(0, metrics)
            stop.check("after validating the untrained model")
        elif partial is None:
            stop.check("before the next epoch")  # a stop that came while a resumed run was loading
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
            carry = partial if partial is not None and int(partial["epoch"]) == epoch else None
            partial = None

            def on_stop(state: dict[str, Any], epoch: int = epoch, t_epoch: float = t_epoch) -> None:
                # after an optimiser step of this epoch, with a stop requested: checkpoint here, then stop
                nonlocal step
                step = int(state.pop("step"))  # the schedule's position inside the epoch
                state = {**state, "train_s": float(state.get("train_s", 0.0)) + time.monotonic() - t_epoch}
                save_and_maybe_stop(epoch - 1, in_epoch=state, where=f"epoch {epoch}, batch {state['batches']}")

            step, epoch_loss = _train_epoch(
                model=model, loss_fn=loss_fn, optimizer=optimizer, specs=specs, cfg=cfg, train_set=train_set,
                epoch=epoch, step=step, n_batches=n_batches, warmup_steps=warmup_steps, total_steps=total_steps,
                device=dev, forward=forward, tracker=tracker, progress=progress, carry=carry, on_stop=on_stop,
                step_callback=step_callback, plan=plan,
            )
            train_time = time.monotonic() - t_epoch + (float(carry.get("train_s", 0.0)) if carry else 0.0)
            metrics = validate(epoch)
            tracker.log_metrics({**metrics, "train/epoch_time_s": train_time,
                                 "train/eval_time_s": time.monotonic() - t_epoch - train_time}, step=epoch)
            tracker.flush()
            progress.update(epoch_task, completed=epoch, info=f"{select_key} {metrics[select_key]:.3f}")
            _epoch_line(epoch, metrics, quiet=quiet)
            last_epoch_s = time.monotonic() - t_epoch
            save_resumable_checkpoint(epoch)
            if epoch_callback:  # after the checkpoint: a callback that interrupts loses nothing of this epoch
                epoch_callback(epoch, {**metrics, "train/epoch_loss": epoch_loss})
            stop.check(f"after epoch {epoch}")

    final_ckpt = load_resumable(run_dir)
    epochs_done = int(final_ckpt["epoch"]) if final_ckpt else tc.epochs
    best = load_weights(best_path)
    final = {**dict(best["metrics"]), "best_epoch": float(best_epoch)}
    return TrainResult(metrics=final, best_epoch=best_epoch, epochs_done=epochs_done, best_checkpoint=best_path,
                       stop_reason=stop_reason, history=history)


def train_items(pairs: Any, *, cfg: RunConfig) -> Any:
    """What the loop trains on: the pairs themselves, or (loss.kind=triplet) tuples drawn from them."""
    if cfg.loss.kind != "triplet":
        return pairs
    from orchestrator.data.triplets import TripletTuples

    lc = cfg.loss
    return TripletTuples(pairs=pairs, seed=cfg.train.seed, positive_radius=lc.triplet_positive_radius,
                         negative_radius=lc.triplet_negative_radius, negatives=lc.triplet_negatives,
                         anchors=lc.triplet_anchors)


def _epoch_line(epoch: int, metrics: Mapping[str, float], *, quiet: bool) -> None:
    parts = [f"{k[4:]} {metrics[k]:.3f}" for k in ("val/recall@1", "val/recall@5", "val/recall@20", "val/max_f1")
             if k in metrics]
    (log.debug if quiet else log.info)("epoch %d: %s", epoch, ", ".join(parts))


def _train_epoch(
    *, model: SaliencyI2PLoc, loss_fn: I2PLoss, optimizer: Optimizers, specs: list[GroupSpec],
    cfg: RunConfig, train_set: Any, epoch: int, step: int, n_batches: int, warmup_steps: int, total_steps: int,
    device: torch.device, forward: TrainForward, tracker: RunTracker, progress: Progress,
    carry: Mapping[str, Any] | None = None, on_stop: Callable[[dict[str, Any]], None] | None = None,
    step_callback: StepCallback | None = None, plan: StagePlan | None = None,
) -> tuple[int, float]:
    """One epoch; returns (optimiser steps so far, the epoch's mean loss). `carry`: the state a stop
    saved in this epoch (batches done, loss sums): those batches are skipped, the sums go on."""
    tc = cfg.train
    model.train()
    if plan is not None:  # a staged recipe: freeze the tower this epoch's stage does not train
        plan.enter(model, epoch)
    # The order of epoch e depends only on (seed, e): resuming at an epoch boundary sees the same batches.
    if hasattr(train_set, "set_epoch"):
        train_set.set_epoch(epoch)  # triplet tuples: drawn afresh each epoch, as a function of (seed, epoch)
    loss_terms = plan.terms(epoch) if plan is not None else getattr(loss_fn, "terms", LOSS_TERMS)
    done = int(carry["batches"]) if carry else 0
    loader = make_loader(train_set, batch_size=tc.batch_size, shuffle=True, seed=tc.seed * 100_003 + epoch,
                         workers=cfg.data.workers, drop_last=True, skip=done * tc.batch_size)
    task = progress.add_task(f"epoch {epoch}", total=n_batches, info="", completed=done)
    sums = dict.fromkeys(loss_terms, 0.0)
    seen = skipped = 0
    if carry:
        sums.update({k: float(v) for k, v in carry["sums"].items()})
        seen, skipped = int(carry["seen"]), int(carry["skipped"])
    t_log = t_start = time.monotonic()
    samples_since = 0
    optimizer.zero_grad(set_to_none=True)
    for i, batch in enumerate(loader, start=done):
        in_step = i % tc.grad_accum
        if in_step == 0:
            for group, spec in zip(optimizer.param_groups, specs, strict=True):
                group["lr"] = plan.lr(epoch) if plan is not None else scheduled_lr(spec, train=tc, step=step, steps_per_epoch=math.ceil(n_batches / tc.grad_accum),
                                           warmup_steps=warmup_steps, total_steps=total_steps)
        # Triplet tuples (B, 2 + negatives, ...) go through the model as one flat batch; the loss regroups them.
        inputs = [batch[k].flatten(0, 1) if batch["image"].ndim == 5 else batch[k]
                  for k in ("image", "neighborhoods", "centers")]
        img, pc = forward(*(x.to(device) for x in inputs))  # the run's precision
        # The loss in fp32: the relation terms and the softmax are sensitive to bf16 rounding.
        if plan is not None:
            terms = plan.loss(img=img, pc=pc, positions=batch["position"].to(device), epoch=epoch)
        else:
            terms = loss_fn(img.descriptor.float(), pc.descriptor.float())
        total = terms["total"]
        if not torch.isfinite(total):
            values = ", ".join(f"{k}={float(v.detach()):.4g}" for k, v in terms.items())
            raise TrainingDiverged(f"non-finite loss at epoch {epoch}, optimiser step {step} "
                                   f"(micro-batch {i}): {values}")
        (total / tc.grad_accum).backward()
        bs = batch["image"].shape[0]
        if "skipped" in batch:  # bad pairs replaced under data.on_bad_sample=skip
            skipped += int(batch["skipped"].sum())
        for k in loss_terms:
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
                metrics = {f"train/{'loss' if k == 'total' else k}": float(terms[k].detach()) for k in loss_terms}
                metrics.update({f"train/lr_{g['name']}": g["lr"] for g in optimizer.param_groups})
                metrics["train/samples_per_s"] = rate
                if plan is not None:
                    metrics["train/stage"] = plan.index_at(epoch)
                if loss_fn.log_temperature is not None:
                    metrics["train/temperature"] = float(loss_fn.temperature)
                tracker.log_metrics(metrics, step=step)
                t_log, samples_since = now, 0
            if step_callback is not None:
                step_callback(epoch, i + 1, n_batches)
            if on_stop is not None and stop.requested() is not None and not last_in_epoch:
                # A stop between two optimiser steps: nothing is half-done (no accumulated gradient).
                progress.remove_task(task)
                on_stop({"epoch": epoch, "batches": i + 1, "sums": dict(sums), "seen": seen, "skipped": skipped,
                         "step": step, "train_s": float(carry.get("train_s", 0.0)) if carry else 0.0})
        rate_now = seen / max(time.monotonic() - t_start, 1e-9)
        progress.update(task, advance=1, info=f"loss {sums['total'] / max(seen, 1):.4f}  {rate_now:.1f} samples/s")
        if last_in_epoch:
            break
    progress.remove_task(task)
    epoch_metrics = {"train/epoch_loss": sums["total"] / max(seen, 1)}
    if cfg.data.on_bad_sample == "skip":
        epoch_metrics["train/skipped_samples"] = float(skipped)
        if skipped:
            log.warning("epoch %d: %d bad training sample(s) skipped (data.on_bad_sample=skip)", epoch, skipped)
    tracker.log_metrics(epoch_metrics, step=step)
    return step, epoch_metrics["train/epoch_loss"]
