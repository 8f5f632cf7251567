"""One tracked run: config -> datasets -> train -> evaluate -> MLflow (the Run API of the contracts).

`execute_run` is what `i2ploc train`, studies and tuning all call. The training loop
(`orchestrator.train`) only trains and selects a checkpoint on validation; the runner then
evaluates the test split once from that checkpoint and draws the run's diagnostic plots
(`evaluate_test_split`). It owns the MLflow run's life cycle: creation (or reopening when
`run_dir/last.pt` names a run), provenance, the final
metrics and artifacts, and the terminal status:
FINISHED; FAILED with the error as a tag (NaN loss, any exception); KILLED on Ctrl-C (the
KeyboardInterrupt is re-raised afterwards so that a study loop stops too); KILLED and tagged
`i2ploc.preempted` when a stop signal made the loop checkpoint and stop (`Preempted` is re-raised:
the run is resumable, on this host from its folder, elsewhere from the artifact store, see
orchestrator.checkpoint_sync); or the status a StopRun from the epoch callback asks for, with its
reason as a tag.
"""

from __future__ import annotations

import logging
import os
import platform
import tempfile
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from orchestrator import tags as T
from orchestrator import tracking
from orchestrator.checkpoint_sync import CheckpointSync, fetch_if_missing
from orchestrator.config import (
    RunConfig,
    config_hash,
    config_to_yaml,
    flatten_config,
    set_dotted,
    validate_tree,
)
from orchestrator.data.datasets import build_datasets
from orchestrator.data.lineage import describe as describe_dataset
from orchestrator.errors import StopRun, UserError
from orchestrator.evaluate import EvalResult
from orchestrator.stop import Preempted
from orchestrator.train import (
    EVAL_PRECISION,
    TrainingDiverged,
    apply_threads,
    encode_normalised,
    evaluate_encoded,
    load_checkpoint,
    load_weights,
    numerics_tags,
    prefixed,
    read_run_id,
    resolve_device,
    resolve_precision,
    train,
)
from orchestrator.train.loop import StepCallback
from orchestrator.uri import portable_path, project_root, resolve_portable

log = logging.getLogger(__name__)

RUN_DIR_TAG = T.RUN_DIR
BEST_CHECKPOINT_ARTIFACT = "checkpoints/best.pt"
EVALUATED_RUN_TAG = T.EVALUATED_RUN  # on an evaluation run: the training run it evaluated
DIAGNOSTICS_ERROR_TAG = T.DIAGNOSTICS_ERROR  # why some diagnostic plots are missing
PLOTS_ARTIFACT_DIR = "plots"
DIAGNOSTIC_EXAMPLES = 3  # test queries shown with saliency, clusters and top-5 retrieval


@dataclass
class RunOutcome:
    run_id: str  # MLflow run id
    status: str  # "FINISHED" | "FAILED" | "KILLED"
    metrics: dict[str, float]  # final: "val/recall@1", ..., "test/recall@1", "test/max_f1", ...
    error: str | None
    duration_s: float


def execute_run(
    cfg: RunConfig,
    *,
    run_dir: Path,
    experiment: str,
    run_name: str,
    tags: Mapping[str, str] | None = None,
    parent_run_id: str | None = None,
    epoch_callback: Callable[[int, Mapping[str, float]], None] | None = None,
    quiet: bool = True,
    tracking_enabled: bool = True,
    device: str | None = None,
    step_callback: StepCallback | None = None,
    checkpoint_every_s: float | None = None,
) -> RunOutcome:
    """Train and evaluate one run inside one MLflow run; resumes from run_dir/last.pt when present.

    A run of a study or a tuning trial (its `tags` name a config hash) whose folder holds no
    checkpoint resumes from the one its unfinished MLflow run uploaded, if any (another host's run
    folder). `checkpoint_every_s`: upload the resumable checkpoint that often (it is always
    uploaded when a stop signal ends training early). `tracking_enabled=False` runs the same loop
    with a null tracker (the overhead benchmark). User errors in the data or config (DataError,
    ConfigError) are raised before any run is created.
    """
    t0 = time.monotonic()
    run_dir = Path(run_dir)
    apply_threads(cfg.train.threads)  # before the provenance tags record them
    datasets = build_datasets(data=cfg.data, model=cfg.model, seed=cfg.train.seed)
    identity = {k: str(v) for k, v in (tags or {}).items() if k in (T.CONFIG_HASH, T.TRIAL_KEY, T.SEED)}
    if tracking_enabled and T.CONFIG_HASH in identity:
        fetch_if_missing(run_dir, experiment=experiment, identity=identity,
                         data_digest=describe_dataset(cfg.data).digest)
    tracker = _open_tracker(cfg, run_dir=run_dir, experiment=experiment, run_name=run_name,
                            tags={**protocol_tags(cfg), **(tags or {})}, parent_run_id=parent_run_id,
                            enabled=tracking_enabled, device=device)
    sync = CheckpointSync(tracker, every_s=checkpoint_every_s)
    try:
        result = train(cfg, datasets=datasets, run_dir=run_dir, tracker=tracker, epoch_callback=epoch_callback,
                       quiet=quiet, device=device, step_callback=step_callback, checkpoint_hook=sync)
        final = evaluate_test_split(cfg, datasets=datasets, checkpoint=result.best_checkpoint,
                                    plots_dir=run_dir / "plots", device=device)
        # Metric names (the report reads them): pooled "test/recall@{1,5,10,15,20}", "test/max_f1",
        # "test/max_f1_threshold", "test/ap", "test/queries", "test/no_positive_queries" and the same
        # under "test/3d2d/"; with two or more test sequences also each sequence alone,
        # "test/<sequence>/recall@1", ..., "test/<sequence>/3d2d/recall@1", ... (<sequence> as
        # evaluate.group_key writes it); "val/..." and "best/val/..." likewise. The max F1
        # definition is the tag T.MAX_F1_DEFINITION (protocol_tags).
        metrics = {**{k: v for k, v in result.metrics.items() if k != "best_epoch"}, **final.metrics,
                   "best_epoch": result.metrics["best_epoch"]}
        # Per-epoch "val/..." stays the history; the selected checkpoint's values go under "best/", at the
        # step of the epoch they were measured in (so a chart puts them on the curve); the rest at the end.
        tracker.log_metrics({f"best/{k}": v for k, v in metrics.items() if k.startswith("val/")},
                            step=result.best_epoch)
        tracker.log_metrics({k: v for k, v in metrics.items() if not k.startswith("val/")},
                            step=result.epochs_done)
        if result.stop_reason:
            tracker.set_tags({tracking.STOP_REASON_TAG: result.stop_reason})
        log_eval_artifacts(tracker, final.result, split="test")
        log_diagnostics(tracker, final.diagnostics)
        tracker.log_artifact(run_dir / "best.pt", artifact_path="checkpoints")
        tracker.terminate(status="FINISHED")
        return RunOutcome(run_id=tracker.run_id, status="FINISHED", metrics=metrics, error=None,
                          duration_s=time.monotonic() - t0)
    except StopRun as stop:
        tracker.set_tags({tracking.STOP_REASON_TAG: stop.reason})
        tracker.terminate(status=stop.status)
        return RunOutcome(run_id=tracker.run_id, status=stop.status, metrics={}, error=None,
                          duration_s=time.monotonic() - t0)
    except Preempted as stopped:
        _mark_preempted(tracker, reason=stopped.reason, sync=sync, last=run_dir / "last.pt")
        raise
    except KeyboardInterrupt:
        tracker.terminate(status="KILLED", error="interrupted (Ctrl-C)")
        raise
    except TrainingDiverged as err:
        log.error("run %s failed: %s", run_name, err)
        tracker.terminate(status="FAILED", error=str(err))
        return RunOutcome(run_id=tracker.run_id, status="FAILED", metrics={}, error=str(err),
                          duration_s=time.monotonic() - t0)
    except Exception as err:  # a bug or an environment problem: keep the traceback in the log and the tag
        log.exception("run %s failed", run_name)
        message = f"{type(err).__name__}: {err}"
        tracker.terminate(status="FAILED", error=message + "\n" + traceback.format_exc(limit=8))
        return RunOutcome(run_id=tracker.run_id, status="FAILED", metrics={}, error=message,
                          duration_s=time.monotonic() - t0)


def _mark_preempted(tracker: tracking.RunTracker, *, reason: str, sync: CheckpointSync, last: Path) -> None:
    """A run stopped by a signal stays resumable: KILLED (never FAILED or FINISHED), tagged with how
    often and why, its checkpoint in the artifact store (sync's hook uploaded it; again if that failed)."""
    if sync.uploads == 0 or not _uploaded_current(tracker, last):
        sync.upload(last)
    count = 1
    info = tracking.get_run(tracker.run_id) if not isinstance(tracker, tracking.NullTracker) else None
    if info is not None:
        try:
            count = int(info.tags.get(T.PREEMPTED, "0")) + 1
        except ValueError:
            count = 1
    tracker.set_tags({T.PREEMPTED: str(count), T.PREEMPT_REASON: f"{reason} on {platform.node()}"})
    tracker.terminate(status="KILLED", error=f"preempted: {reason}; resumes from its checkpoint")
    log.info("run %s: %s; checkpoint saved, the run resumes where it stopped", tracker.run_id, reason)


def _uploaded_current(tracker: tracking.RunTracker, last: Path) -> bool:
    from orchestrator.checkpoint_sync import file_digest

    info = tracking.get_run(tracker.run_id) if not isinstance(tracker, tracking.NullTracker) else None
    tag = info.tags.get(T.LAST_CHECKPOINT, "") if info else ""
    return last.is_file() and f"sha256={file_digest(last)} " in tag


def _open_tracker(cfg: RunConfig, *, run_dir: Path, experiment: str, run_name: str,
                  tags: Mapping[str, str] | None, parent_run_id: str | None, enabled: bool,
                  device: str | None) -> tracking.RunTracker:
    if not enabled:
        return tracking.NullTracker()
    previous = read_run_id(run_dir)
    if previous and tracking.get_run(previous) is not None:
        log.info("continuing MLflow run %s", previous)
        tracker = tracking.reopen_run(run_id=previous)
        # the folder it goes on in (another host's, after a move): where best.pt is from now on
        tracker.set_tags({RUN_DIR_TAG: portable_path(run_dir, root=project_root())})
        return tracker
    dev = resolve_device(device)
    precision = resolve_precision(cfg.train.precision, device=dev)
    all_tags = {T.CONFIG_HASH: config_hash(cfg), T.PRESET: cfg.preset,
                RUN_DIR_TAG: portable_path(run_dir, root=project_root()),
                T.KIND: T.TRAIN_KIND, **(tags or {})}
    tracker = tracking.start_run(experiment=experiment, run_name=run_name, tags=all_tags, parent_run_id=parent_run_id)
    log_dataset(tracker, cfg, context="train")
    numerics = numerics_tags(device=dev, precision=precision)
    tracking.log_provenance(tracker, params=flatten_config(cfg), config_yaml=config_to_yaml(cfg),
                            config_hash=config_hash(cfg), device=numerics[T.DEVICE])
    tracker.set_tags(numerics)  # threads, BLAS pools, device, precision: what the numbers depend on
    tracker.set_tags({T.CUDA_VISIBLE: os.environ.get("CUDA_VISIBLE_DEVICES", "-") or "-"})
    from orchestrator.model_record import model_tags

    tracker.set_tags(model_tags(cfg))  # parameter counts and shapes: the report reads them, never builds a model
    return tracker


def protocol_tags(cfg: RunConfig) -> dict[str, str]:
    """What a reader needs beside the metrics: which max F1 they are, and a paper-preset run
    without pretrained weights (not comparable with the paper's values; warned about)."""
    out = {T.MAX_F1_DEFINITION: cfg.eval.f1}
    if cfg.preset == "paper" and cfg.model.pretrained is None:
        log.warning("preset 'paper' without model.pretrained: the image tower starts from random weights "
                    "(the paper fine-tunes ImageNet ViT-S/16 weights); the run is tagged %s=none", T.PRETRAINED)
        out[T.PRETRAINED] = "none"
    return out


def log_dataset(tracker: tracking.RunTracker, cfg: RunConfig, *, context: str) -> None:
    """The prepared dataset (name, folder, content digest) as the run's MLflow dataset input."""
    lin = describe_dataset(cfg.data)
    tracking.log_dataset(tracker, name=lin.name, path=lin.path, digest=lin.digest, context=context,
                         profile=lin.profile)


@dataclass(frozen=True)
class Diagnostics:
    plots: dict[str, Path]  # {plot name: PNG}, e.g. "pr_curve", "retrieval_0"
    seconds: float  # rendering time (the overhead benchmark reads it)
    error: str | None = None  # why rendering stopped early (the plots written until then are kept)


@dataclass(frozen=True)
class FinalTest:
    metrics: dict[str, float]  # "test/recall@1", ...
    result: EvalResult
    diagnostics: Diagnostics  # the test split's PNGs


def evaluate_test_split(cfg: RunConfig, *, datasets: Any, checkpoint: Path, plots_dir: Path, device: str | None = None
              ) -> FinalTest:
    """The test split evaluated once, from the selected checkpoint (best.pt), and its diagnostic plots."""
    from orchestrator.weights import build_model  # torch: loaded by train anyway

    dev = resolve_device(device)
    best = load_weights(checkpoint)
    model = build_model(cfg.model).to(dev)
    model.load_state_dict(best["model"])
    enc = encode_normalised(model=model, split=datasets.test, cfg=cfg, device=dev)  # fp32 (EVAL_PRECISION)
    result = evaluate_encoded(enc=enc, cfg=cfg)
    diagnostics = write_diagnostics(model=model, split=datasets.test, enc=enc, result=result, cfg=cfg,
                                    out_dir=plots_dir)
    return FinalTest(metrics=prefixed(result.metrics, "test"), result=result, diagnostics=diagnostics)


def write_diagnostics(*, model: Any, split: Any, enc: Mapping[str, Any], result: EvalResult, cfg: RunConfig,
                      out_dir: Path) -> Diagnostics:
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
            num_examples=DIAGNOSTIC_EXAMPLES if full else 0, embedding=full, seed=cfg.train.seed,
            evaluated=result.image_to_points)
        error = None
    except Exception as err:
        log.exception("diagnostic plots of the %s split failed", getattr(split, "name", "?"))
        error = f"{type(err).__name__}: {err}"
        # what was written before the failure is still worth keeping
        written = {p.stem: p for p in sorted(out_dir.glob("*.png"))}
    return Diagnostics(plots=written, seconds=time.monotonic() - t0, error=error)


def log_eval_artifacts(tracker: tracking.RunTracker, result: EvalResult, *, split: str) -> None:
    """Per-query CSVs of both directions (the plots come from `log_diagnostics`)."""
    tracking.log_file_text(tracker, text=result.image_to_points.records.to_csv(), name=f"{split}_queries_2d3d.csv")
    tracking.log_file_text(tracker, text=result.points_to_image.records.to_csv(), name=f"{split}_queries_3d2d.csv")


def log_diagnostics(tracker: tracking.RunTracker, diagnostics: Diagnostics) -> None:
    """The diagnostic PNGs (PR, Recall@N, similarity, saliency, clusters, retrieval, t-SNE) under plots/."""
    for path in diagnostics.plots.values():
        tracker.log_artifact(path, artifact_path=PLOTS_ARTIFACT_DIR)
    if diagnostics.error:
        tracker.set_tags({DIAGNOSTICS_ERROR_TAG: diagnostics.error})


# ---------------------------------------------------------------- `i2ploc train --resume`, `i2ploc eval`


@dataclass(frozen=True)
class ResumeTarget:
    cfg: RunConfig
    run_dir: Path
    experiment: str
    run_name: str


def resume_target(run_id: str) -> ResumeTarget:
    """Where and how to continue an MLflow training run: its run folder and the config in last.pt."""
    info = tracking.get_run(run_id)
    if info is None:
        raise UserError(f"--resume {run_id}: no such run in the tracking store {tracking.tracking_uri()}")
    tag = info.tags.get(RUN_DIR_TAG)
    run_dir = resolve_portable(tag, root=project_root()) if tag else Path("?")
    if not tag or not (run_dir / "last.pt").is_file():
        raise UserError(f"--resume {run_id}: its checkpoint {run_dir / 'last.pt'} does not exist")
    ckpt = load_checkpoint(run_dir / "last.pt")
    cfg = RunConfig.model_validate(ckpt["config"])
    return ResumeTarget(cfg=cfg, run_dir=run_dir, experiment=tracking.experiment_name(info.experiment_id),
                        run_name=info.run_name)


@dataclass(frozen=True)
class EvalOutcome:
    run_id: str  # the evaluation run
    metrics: dict[str, float]  # "<split>/recall@1", ...
    checkpoint: Path
    train_run_id: str | None


def evaluate_checkpoint(
    *, checkpoint: Path | None = None, train_run_id: str | None = None, data: str | None = None,
    split: str = "test", device: str | None = None, work_dir: Path | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> EvalOutcome:
    """Evaluate a best/last checkpoint on a split and log it as an evaluation run.

    The evaluation run goes to the training run's experiment (or "eval") with the tag
    `i2ploc.evaluated_run` = the training run's id, so the two stay linked.
    """

    from orchestrator.weights import build_model

    if (checkpoint is None) == (train_run_id is None):
        raise UserError("give exactly one of --run-id and --checkpoint")
    if split not in ("val", "test"):
        raise UserError(f"--split {split!r}: choose val or test")
    experiment = "eval"
    if train_run_id is not None:
        info = tracking.get_run(train_run_id)
        if info is None:
            raise UserError(f"--run-id {train_run_id}: no such run in the tracking store {tracking.tracking_uri()}")
        experiment = tracking.experiment_name(info.experiment_id)
        local = resolve_portable(info.tags.get(RUN_DIR_TAG, ""), root=project_root()) / "best.pt"
        if info.tags.get(RUN_DIR_TAG) and local.is_file():
            checkpoint = local
        elif "checkpoints" in tracking.list_artifacts(train_run_id):
            dst = work_dir or Path(tempfile.mkdtemp(prefix="i2ploc-eval-"))
            checkpoint = tracking.download_artifact(train_run_id, BEST_CHECKPOINT_ARTIFACT, dst=dst)
        else:
            raise UserError(f"--run-id {train_run_id}: the run has no best checkpoint (not at {local}, no artifact)")
    assert checkpoint is not None
    if not Path(checkpoint).is_file():
        raise UserError(f"--checkpoint {checkpoint}: no such file")
    try:
        ckpt = load_checkpoint(Path(checkpoint))
    except Exception as err:  # a wrong file: pickle / zip / format errors
        raise UserError(f"--checkpoint {checkpoint}: not an i2ploc checkpoint ({type(err).__name__})") from None
    cfg = RunConfig.model_validate(ckpt["config"])
    if data is not None:
        cfg = cfg.model_copy(update={"data": cfg.data.model_copy(update={"path": data})})
    if overrides:  # `eval --set` (eval.* / data.* keys: the checkpoint fixes the model)
        tree = cfg.model_dump(mode="json")
        for key, value in overrides.items():
            set_dotted(tree, key, value, source="--set")
        cfg = validate_tree(tree, source="--set")
    train_run_id = train_run_id or ckpt.get("mlflow_run_id") or None
    datasets = build_datasets(data=cfg.data, model=cfg.model, seed=cfg.train.seed)
    dev = resolve_device(device)
    model = build_model(cfg.model).to(dev)
    model.load_state_dict(ckpt["model"])
    eval_split = getattr(datasets, split)
    enc = encode_normalised(model=model, split=eval_split, cfg=cfg, device=dev)  # fp32 (EVAL_PRECISION)
    result = evaluate_encoded(enc=enc, cfg=cfg)
    metrics = {f"{split}/{k}": float(v) for k, v in result.metrics.items()}
    tags = {T.KIND: T.EVAL_KIND, T.CHECKPOINT: str(Path(checkpoint).resolve()), T.SPLIT: split,
            T.CONFIG_HASH: config_hash(cfg), T.DATA: cfg.data.path, **protocol_tags(cfg),
            **numerics_tags(device=dev, precision=EVAL_PRECISION)}
    if train_run_id:
        tags[EVALUATED_RUN_TAG] = train_run_id
    tracker = tracking.start_run(experiment=experiment, run_name=f"eval-{split}-{Path(checkpoint).stem}", tags=tags)
    log_dataset(tracker, cfg, context=split)
    try:
        tracker.log_params({"checkpoint_epoch": ckpt.get("epoch"), "data.path": cfg.data.path, "split": split})
        tracker.log_metrics(metrics, step=int(ckpt.get("epoch", 0)))
        log_eval_artifacts(tracker, result, split=split)
        with tempfile.TemporaryDirectory(prefix="i2ploc-eval-plots-") as plot_dir:
            log_diagnostics(tracker, write_diagnostics(model=model, split=eval_split, enc=enc, result=result, cfg=cfg,
                                                       out_dir=Path(plot_dir)))
    except BaseException as err:
        tracker.terminate(status="FAILED", error=f"{type(err).__name__}: {err}")
        raise
    tracker.terminate(status="FINISHED")
    return EvalOutcome(run_id=tracker.run_id, metrics=metrics, checkpoint=Path(checkpoint), train_run_id=train_run_id)
