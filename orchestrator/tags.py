"""Every MLflow tag and metric name the project writes or searches for, defined once.

Readers (reports, `runs compare`, the tests) and writers (runner, queue, tuner, launcher) import
the names from here, so a renamed tag cannot leave one side behind. Pure constants: no imports.
"""

from __future__ import annotations

# ---------------------------------------------------------------- MLflow's own tags
PARENT = "mlflow.parentRunId"  # a child run's parent (study launch / tune session)
GIT_SOURCE_COMMIT = "mlflow.source.git.commit"

# ---------------------------------------------------------------- what a run is
KIND = "i2ploc.kind"  # one of the *_KIND values below
TRAIN_KIND = "train"  # a training run (`i2ploc train`, a study's child run)
EVAL_KIND = "eval"  # `i2ploc eval` of a checkpoint
LAUNCH_KIND = "study-launch"  # the parent run of one `study run` / `study work`
TUNE_KIND = "tune"  # the parent run of one tuned row
TRIAL_KIND = "tune-trial"  # one trial x tuning seed

CONFIG_HASH = "i2ploc.config_hash"
PRESET = "i2ploc.preset"
STUDY = "i2ploc.study"
ROW = "i2ploc.row"
SEED = "i2ploc.seed"
RUN_DIR = "i2ploc.run_dir"  # where the run's checkpoints live, relative to the project folder when inside it
SET = "i2ploc.set"  # a launch / tune parent: the --set overrides applied on top of every row (JSON)
CHECKPOINT = "i2ploc.checkpoint"  # on an eval run: the checkpoint it evaluated
EVALUATED_RUN = "i2ploc.evaluated_run"  # on an eval run: the training run it evaluated
SPLIT = "i2ploc.split"
DATA = "i2ploc.data"

# ---------------------------------------------------------------- where and how it ran
HOST = "i2ploc.host"
DEVICE = "i2ploc.device"
STORAGE = "i2ploc.storage"  # the queue storage kind of a launch: journal / rdb
WORKERS = "i2ploc.workers"
LAUNCH_PID = "i2ploc.launch_pid"  # a study launch's process: a launch whose process is gone is a ghost
HEARTBEAT = "i2ploc.heartbeat"  # epoch seconds, refreshed by a live launch (judged from other hosts)
# Numerics provenance: seeds of one report row that differ in these are marked (results differ).
TORCH_THREADS = "i2ploc.torch_threads"
TORCH_INTEROP_THREADS = "i2ploc.torch_interop_threads"
BLAS_THREADS = "i2ploc.blas_threads"  # threadpoolctl: "<api>:<library>=<threads>" per loaded pool, ";"-joined
THREAD_ENV = "i2ploc.thread_env"  # OMP/MKL/OPENBLAS_NUM_THREADS as the process saw them ("-" = unset)
PRECISION = "i2ploc.precision"
PRETRAINED = "i2ploc.pretrained"  # "none" when a preset that expects pretrained weights ran without
MAX_F1_DEFINITION = "i2ploc.max_f1_definition"  # "paper" | "place_recognition" (evaluate.F1_DEFINITIONS)
# The model as trained (runner, at the start of a run): the report reads its parameter counts and pairs two
# rows' seeds only when their trainable parameter shapes agree (a digest of names and shapes).
PARAMS_TRAINABLE = "i2ploc.params_trainable"
PARAMS_TOTAL = "i2ploc.params_total"
PARAM_SHAPES = "i2ploc.param_shapes"
GIT_COMMIT = "git.commit"
GIT_DIRTY = "git.dirty"
VERSION_PREFIX = "version."  # version.<package>

# ---------------------------------------------------------------- how it ended
ERROR = "i2ploc.error"  # one line: why the run failed or was killed
STOP_REASON = "i2ploc.stop_reason"  # StopRun's reason (e.g. pruned)
PREEMPTED = "i2ploc.preempted"  # how many times a stop signal (scheduler, Ctrl-C) checkpointed and stopped the run
PREEMPT_REASON = "i2ploc.preempt_reason"  # the latest such stop: signal, host, where in training
# The resumable checkpoint in the artifact store (checkpoints/last.pt): "sha256=<hex> size=<bytes> epoch=<e>"
LAST_CHECKPOINT = "i2ploc.last_checkpoint"
BEST_CHECKPOINT = "i2ploc.best_checkpoint"  # the same for checkpoints/best.pt, the selected model so far
CUDA_VISIBLE = "i2ploc.cuda_visible_devices"  # the GPU mask the run's process was given ("-" = unset)
DIAGNOSTICS_ERROR = "i2ploc.diagnostics_error"  # why some diagnostic plots are missing

# ---------------------------------------------------------------- tuning
TRIAL = "i2ploc.trial"  # the Optuna trial number
TRIAL_STATE = "i2ploc.trial_state"  # COMPLETE / PRUNED / FAIL
TRIAL_KEY = "i2ploc.trial_key"  # survives a retry: the checkpoint folder of the trial
TUNE_STUDY = "i2ploc.tune_study"  # tune:<study>:<row>
PARAM_PREFIX = "param."  # child runs: one tag per tuned parameter
BEST_PREFIX = "best."  # tune parent: best.<param>, best.trial, best.value, best.run_id

# ---------------------------------------------------------------- metric names
# Stored in MLflow with "@" written "_at_" (tracking.mlflow_key); these are our names.
VAL_RECALL_1 = "val/recall@1"
TEST_RECALL_1 = "test/recall@1"
RUN_DURATION = "run/duration_s"
RUN_ACTIVE = "run/active_s"  # a study run's working time summed over its attempts (no downtime between them)
STUDY_WALL = "study/wall_s"
STUDY_RUNS_TIME = "study/runs_s"
STUDY_EXECUTED = "study/executed"
STUDY_FINISHED = "study/finished"
STUDY_TOTAL = "study/total"
STUDY_OVERHEAD = "study/overhead_per_run_s"
TUNE_COMPLETE = "tune/complete"
TUNE_PRUNED = "tune/pruned"
TUNE_FAILED = "tune/failed"
TUNE_EPOCHS_RUN = "tune/epochs_run"
TUNE_EPOCHS_SAVED = "tune/epochs_saved"
TUNE_WALL = "tune/wall_s"
TUNE_BEST_VALUE = "tune/best_value"
TUNE_DEFAULT_VALUE = "tune/default_value"
