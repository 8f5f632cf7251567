"""Study files: schema, expansion into runs, plan.

A study file (YAML, `studies/<name>.yaml`) declares a base config, named ablation rows and/or
grid axes, seeds and (optionally) a `tune` block. Every row x seed expands into one RunConfig;
a run is identified by `config_hash` of its resolved config, so two rows that resolve to the
same config share one run, a finished run is never run again and an interrupted study only runs
what is missing. Executing the runs is `orchestrator.queue`'s job; turning results into tables is
`orchestrator.report`'s.
"""

from __future__ import annotations

import difflib
import itertools
import math
import statistics
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from orchestrator.config import RunConfig, config_hash, resolve_config
from orchestrator.errors import ConfigError

# Where `i2ploc study show NAME` looks: ./studies first (a user's own project), then the
# studies shipped beside this package.
PACKAGE_STUDIES = Path(__file__).resolve().parents[1] / "studies"
SEED_KEY = "train.seed"
# The metrics a paper-style table shows (test split, as the paper reports them).
DEFAULT_METRICS: tuple[str, ...] = ("test/recall@1", "test/recall@5", "test/recall@20", "test/max_f1")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# --------------------------------------------------------------------------- tune block
class ParamSpec(_Strict):
    """One dimension of a search space: float / int range (optionally log) or categorical choices."""

    type: Literal["float", "int", "categorical"] | None = None  # None: categorical if choices, else float
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: float | None = Field(None, gt=0)
    choices: list[Any] | None = None

    @model_validator(mode="after")
    def _check(self) -> ParamSpec:
        kind = self.kind
        if kind == "categorical":
            if not self.choices:
                raise ValueError("a categorical parameter needs a non-empty 'choices' list")
            if self.low is not None or self.high is not None or self.log or self.step is not None:
                raise ValueError("a categorical parameter takes only 'choices' (no low/high/log/step)")
            return self
        if self.choices is not None:
            raise ValueError(f"'choices' is only for categorical parameters, not type {kind!r}")
        if self.low is None or self.high is None:
            raise ValueError(f"a {kind} parameter needs 'low' and 'high'")
        if not self.low < self.high:
            raise ValueError(f"'low' must be below 'high', got low={self.low} high={self.high}")
        if self.log and self.low <= 0:
            raise ValueError(f"a log-scale range needs low > 0, got low={self.low}")
        if self.log and self.step is not None:
            raise ValueError("'step' and 'log' cannot be combined")
        if kind == "int" and any(v is not None and float(v) != int(v) for v in (self.low, self.high, self.step)):
            raise ValueError(f"an int parameter needs integer low/high/step, got low={self.low} high={self.high}")
        return self

    @property
    def kind(self) -> Literal["float", "int", "categorical"]:
        if self.type is not None:
            return self.type
        return "categorical" if self.choices is not None else "float"


class TuneSpec(_Strict):
    """What `i2ploc tune` searches (implemented in orchestrator.tune)."""

    objective: str = "val/recall@1"  # a metric of RunOutcome.metrics; select on val, never on test
    direction: Literal["maximize", "minimize"] = "maximize"
    second_objective: str | None = None  # e.g. "train/time_s": a two-objective (Pareto) search
    second_direction: Literal["maximize", "minimize"] = "minimize"
    n_trials: int | None = Field(None, ge=1)  # per row: every tuned row gets the same budget
    timeout_minutes: float | None = Field(None, gt=0)  # per row
    space: dict[str, ParamSpec] = Field(min_length=1)
    sampler: Literal["tpe", "random"] = "tpe"
    sampler_seed: int = 0  # seeds the sampler so a tuning session is reproducible
    pruner: Literal["median", "successive_halving", "hyperband", "none"] = "median"
    seeds: list[int] = Field(default_factory=lambda: [1000], min_length=1)  # training seeds while tuning
    rows: list[str] | None = None  # rows to tune (None: every row)

    @model_validator(mode="after")
    def _check(self) -> TuneSpec:
        if self.n_trials is None and self.timeout_minutes is None:
            raise ValueError("set 'n_trials' and/or 'timeout_minutes' (an unbounded search never ends)")
        if self.second_objective is not None and self.second_objective == self.objective:
            raise ValueError(f"'second_objective' repeats 'objective' ({self.objective!r})")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"'seeds' has repeats: {self.seeds}")
        return self


# --------------------------------------------------------------------------- study file
class Reference(_Strict):
    """Published numbers shown beside ours: recall@N in percent, max_f1 in [0, 1], as papers print them."""

    source: str  # e.g. "paper Tab. 4 (KITTI-360 urban, 1/4 training data, single runs)"
    values: dict[str, dict[str, float]]  # row -> {"recall@1": 64.16, "max_f1": 0.78, ...}


class StudySpec(_Strict):
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    description: str = ""
    base: dict[str, Any] = Field(default_factory=dict)  # preset + sections or dotted keys
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1)
    baseline: str | None = None  # a row name; deltas and significance tests are against it
    rows: dict[str, dict[str, Any]] | None = None  # row name -> overrides (dotted keys or sections)
    grid: dict[str, list[Any]] | None = None  # dotted key -> values; crossed with the rows
    switches: dict[str, str] | None = None  # check-mark column -> "key" (truthy) or "key=value"
    reference: Reference | None = None
    tune: TuneSpec | None = None

    @field_validator("seeds")
    @classmethod
    def _unique_seeds(cls, seeds: list[int]) -> list[int]:
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"seeds must be distinct, got {seeds}")
        return seeds

    @field_validator("grid")
    @classmethod
    def _grid_axes(cls, grid: dict[str, list[Any]] | None) -> dict[str, list[Any]] | None:
        for key, values in (grid or {}).items():
            if not values:
                raise ValueError(f"grid axis {key!r} has no values")
        return grid

    @field_validator("rows")
    @classmethod
    def _some_rows(cls, rows: dict[str, dict[str, Any]] | None) -> dict[str, dict[str, Any]] | None:
        if rows is not None and not rows:
            raise ValueError("'rows' is empty (leave it out to use only the grid)")
        return rows


# --------------------------------------------------------------------------- expanded study
@dataclass(frozen=True)
class PlannedRun:
    row: str
    seed: int
    config: RunConfig
    config_hash: str


@dataclass(frozen=True)
class Study:
    spec: StudySpec
    path: Path
    rows: dict[str, dict[str, Any]]  # row -> its full override set (base + row + grid point), no seed
    runs: tuple[PlannedRun, ...]  # every row x seed, in file order (rows sharing a config share a hash)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def baseline(self) -> str | None:
        return self.spec.baseline

    def unique_runs(self) -> list[PlannedRun]:
        """One run per config hash: the first row that needs it owns it."""
        seen: set[str] = set()
        out = []
        for run in self.runs:
            if run.config_hash not in seen:
                seen.add(run.config_hash)
                out.append(run)
        return out

    def runs_of(self, row: str) -> list[PlannedRun]:
        return [r for r in self.runs if r.row == row]

    def switch_values(self) -> dict[str, dict[str, bool | str]]:
        """row -> {column: value} for the table's switch columns (check marks or values)."""
        cfgs = {row: self.runs_of(row)[0].config for row in self.rows}
        flat = {row: flatten_overrides(cfg.model_dump(mode="json")) for row, cfg in cfgs.items()}
        if self.spec.switches:
            out: dict[str, dict[str, bool | str]] = {row: {} for row in self.rows}
            for column, rule in self.spec.switches.items():
                key, sep, want = rule.partition("=")
                for row in self.rows:
                    value = flat[row][key.strip()]
                    out[row][column] = _same(value, yaml.safe_load(want)) if sep else _truthy(value)
            return out
        # No explicit switches: one column per key that differs between rows.
        keys = [k for k in next(iter(flat.values())) if len({_freeze(flat[r][k]) for r in flat}) > 1]
        return {
            row: {k.split(".")[-1]: (v if isinstance(v := flat[row][k], bool) else _fmt(v)) for k in keys}
            for row in self.rows
        }


# --------------------------------------------------------------------------- loading
def study_path(name_or_path: str, *, search: Sequence[Path] | None = None) -> Path:
    """A study NAME (looked up in ./studies, then the shipped studies) or a path to a YAML file."""
    candidate = Path(name_or_path)
    if candidate.suffix in (".yaml", ".yml"):
        if not candidate.is_file():
            raise ConfigError(f"study file {candidate} not found")
        return candidate
    dirs = list(search) if search is not None else _search_dirs()
    for d in dirs:
        for suffix in (".yaml", ".yml"):
            p = d / f"{name_or_path}{suffix}"
            if p.is_file():
                return p
    names = sorted({p.stem for d in dirs if d.is_dir() for p in d.glob("*.y*ml")})
    hint = difflib.get_close_matches(name_or_path, names, n=1, cutoff=0.5)
    raise ConfigError(
        f"no study named {name_or_path!r}"
        + (f"; did you mean {hint[0]!r}?" if hint else "")
        + (f" (known: {', '.join(names)})" if names else f" (looked in {', '.join(str(d) for d in dirs)})")
    )


def list_studies(*, search: Sequence[Path] | None = None) -> list[Path]:
    dirs = list(search) if search is not None else _search_dirs()
    found: dict[str, Path] = {}
    for d in dirs:
        if d.is_dir():
            for p in sorted(d.glob("*.y*ml")):
                found.setdefault(p.stem, p)
    return [found[k] for k in sorted(found)]


def load_study(name_or_path: str | Path, *, search: Sequence[Path] | None = None) -> Study:
    path = study_path(str(name_or_path), search=search)
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}:{where} not valid YAML ({getattr(err, 'problem', err)})") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read ({err.strerror})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping of study keys (name, base, rows, ...), got {type(raw).__name__}")
    return parse_study(raw, path=path)


def parse_study(raw: Mapping[str, Any], *, path: Path) -> Study:
    try:
        spec = StudySpec.model_validate(raw)
    except ValidationError as err:
        raise ConfigError(_format_errors(err, source=str(path))) from None
    return expand(spec, path=path)


def expand(spec: StudySpec, *, path: Path) -> Study:
    """Rows x grid points x seeds -> RunConfigs; every key is checked against the config schema."""
    src = str(path)
    base = dict(flatten_overrides(spec.base, source=f"{src}: base"))
    preset = base.pop("preset", "tiny")
    if SEED_KEY in base:
        raise ConfigError(f"{src}: base.{SEED_KEY}: seeds are set by the study's 'seeds' list, not in base")

    named = spec.rows if spec.rows is not None else ({} if spec.grid else {"base": {}})
    row_sets: list[tuple[str, dict[str, Any]]] = []
    for row, overrides in (named or {"": {}}).items():
        flat = flatten_overrides(overrides, source=f"{src}: rows.{row}")
        if SEED_KEY in flat:
            raise ConfigError(f"{src}: rows.{row}.{SEED_KEY}: seeds come from the study's 'seeds' list")
        for axis in spec.grid or {}:
            if axis in flat:
                raise ConfigError(f"{src}: rows.{row}.{axis}: also a grid axis; set it in one place only")
        row_sets.append((row, flat))

    grid_points = _grid_points(spec.grid or {})
    rows: dict[str, dict[str, Any]] = {}
    for (row, flat), (label, point) in itertools.product(row_sets, grid_points):
        name = "/".join(p for p in (row, label) if p)
        rows[name] = {**base, **flat, **point}

    runs: list[PlannedRun] = []
    for name, overrides in rows.items():
        where = f"{src}: rows.{name}" if spec.rows is not None else f"{src}: grid point {name}"
        if name == "base":
            where = f"{src}: base"
        for seed in spec.seeds:
            cfg = resolve_config(preset=preset, overrides={**overrides, SEED_KEY: seed}, source=where)
            runs.append(PlannedRun(row=name, seed=seed, config=cfg, config_hash=config_hash(cfg)))

    _check_row_refs(spec, rows=list(rows), src=src)
    if spec.tune is not None:
        for key in spec.tune.space:
            # A dotted key that does not exist would be a dead search dimension: fail now.
            _check_key(key, src=f"{src}: tune.space")
            if key == SEED_KEY:
                raise ConfigError(f"{src}: tune.space.{key}: the seed is not a hyperparameter")
    return Study(spec=spec, path=path, rows=rows, runs=tuple(runs))


def _check_row_refs(spec: StudySpec, *, rows: list[str], src: str) -> None:
    def check(name: str, where: str) -> None:
        if name not in rows:
            raise ConfigError(f"{src}: {where}: no row named {name!r}{_suggest(name, rows)} (rows: {', '.join(rows)})")

    if spec.baseline is not None:
        check(spec.baseline, "baseline")
    if spec.reference is not None:
        for row in spec.reference.values:
            check(row, f"reference.values.{row}")
    if spec.tune is not None and spec.tune.rows:
        for row in spec.tune.rows:
            check(row, "tune.rows")
    if spec.switches:
        flat = flatten_overrides(RunConfig().model_dump(mode="json"))
        for column, rule in spec.switches.items():
            key = rule.partition("=")[0].strip()
            if key not in flat:
                raise ConfigError(f"{src}: switches.{column}: unknown config key {key!r}{_suggest(key, flat)}")


def _check_key(key: str, *, src: str) -> None:
    flat = flatten_overrides(RunConfig().model_dump(mode="json"))
    if key not in flat:
        raise ConfigError(f"{src}: unknown config key {key!r}{_suggest(key, flat)}")


def _grid_points(grid: Mapping[str, list[Any]]) -> list[tuple[str, dict[str, Any]]]:
    if not grid:
        return [("", {})]
    keys = list(grid)
    leaves = [k.split(".")[-1] for k in keys]
    # Short labels ("point_tokens=512") unless two axes share a leaf name.
    labels = leaves if len(set(leaves)) == len(leaves) else keys
    out = []
    for values in itertools.product(*(grid[k] for k in keys)):
        label = ",".join(f"{lab}={_fmt(v)}" for lab, v in zip(labels, values, strict=True))
        out.append((label, dict(zip(keys, values, strict=True))))
    return out


# --------------------------------------------------------------------------- plan
RunState = Literal["done", "running", "failed", "pending"]


@dataclass(frozen=True)
class RunRecord:
    """What the tracking store says about one run of a config hash (see tracking.find_runs)."""

    run_id: str
    config_hash: str
    status: str  # MLflow status: RUNNING, FINISHED, FAILED, KILLED, SCHEDULED
    duration_s: float | None  # finished runs: wall time of the run
    metrics: Mapping[str, float] = field(default_factory=dict)
    tags: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class PlanEntry:
    run: PlannedRun
    state: RunState
    also_rows: tuple[str, ...]  # other rows sharing this config (same hash)
    duration_s: float | None  # measured (done) or estimated (others); None when nothing is known
    estimated: bool
    run_id: str | None


def run_state(records: Iterable[RunRecord]) -> tuple[RunState, RunRecord | None]:
    """A FINISHED record wins; else the latest record's status decides."""
    recs = list(records)
    for r in recs:
        if r.status == "FINISHED":
            return "done", r
    if not recs:
        return "pending", None
    last = recs[-1]
    if last.status in ("RUNNING", "SCHEDULED"):
        return "running", last
    return "failed", last


def make_plan(study: Study, *, records: Iterable[RunRecord]) -> list[PlanEntry]:
    """Every unique run with its state and a duration (measured, or estimated from finished runs).

    The estimate for a run is the mean duration of finished runs of its row, else of the whole
    study; None when nothing has finished yet.
    """
    by_hash: dict[str, list[RunRecord]] = {}
    for rec in records:
        by_hash.setdefault(rec.config_hash, []).append(rec)
    owners: dict[str, list[str]] = {}
    for run in study.runs:
        owners.setdefault(run.config_hash, []).append(run.row)

    finished: dict[str, list[float]] = {}
    states = {}
    for run in study.unique_runs():
        state, rec = run_state(by_hash.get(run.config_hash, []))
        states[run.config_hash] = (state, rec)
        if state == "done" and rec is not None and rec.duration_s is not None:
            finished.setdefault(run.row, []).append(rec.duration_s)
    all_finished = [d for ds in finished.values() for d in ds]

    out = []
    for run in study.unique_runs():
        state, rec = states[run.config_hash]
        if state == "done" and rec is not None and rec.duration_s is not None:
            duration, estimated = rec.duration_s, False
        else:
            pool = finished.get(run.row) or all_finished
            duration, estimated = (statistics.fmean(pool) if pool else None), True
        others = tuple(r for r in dict.fromkeys(owners[run.config_hash]) if r != run.row)
        out.append(PlanEntry(run=run, state=state, also_rows=others, duration_s=duration, estimated=estimated,
                             run_id=rec.run_id if rec else None))
    return out


def remaining_seconds(plan: Sequence[PlanEntry], *, workers: int = 1) -> float | None:
    """Estimated wall time of what is left with `workers` parallel workers (None: unknown)."""
    todo = [e for e in plan if e.state != "done"]
    if not todo:
        return 0.0
    if any(e.duration_s is None for e in todo):
        return None
    return math.fsum(e.duration_s for e in todo if e.duration_s is not None) / max(1, workers)


# --------------------------------------------------------------------------- helpers
def _search_dirs() -> list[Path]:
    here = Path.cwd() / "studies"
    return [here] if here.resolve() == PACKAGE_STUDIES else [here, PACKAGE_STUDIES]


def flatten_overrides(tree: Mapping[str, Any], *, source: str = "", prefix: str = "") -> dict[str, Any]:
    """{"model": {"saliency": True}, "loss.euc_weight": 0} -> {"model.saliency": True, "loss.euc_weight": 0}.

    Config values are never mappings, so a nested mapping is always a section.
    """
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if not isinstance(key, str):
            raise ConfigError(f"{source}: key {key!r} must be a string (a config key like model.saliency)")
        dotted = f"{prefix}.{key}" if prefix else key
        if isinstance(value, Mapping):
            out.update(flatten_overrides(value, source=source, prefix=dotted))
        else:
            out[dotted] = value
    return out


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, list | tuple):
        return "x".join(_fmt(v) for v in value)
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _truthy(value: Any) -> bool:
    if isinstance(value, str):
        return value.lower() not in ("", "off", "false", "none", "0")
    return bool(value)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, int | float) and isinstance(b, int | float) and not isinstance(a, bool):
        return float(a) == float(b)
    return _freeze(a) == _freeze(b)


def _freeze(value: Any) -> Any:
    return tuple(_freeze(v) for v in value) if isinstance(value, list | tuple) else value


def _suggest(word: str, choices: Iterable[str]) -> str:
    # case-insensitive: "attn" should find the row "Attn"
    by_lower = {c.lower(): c for c in choices}
    close = difflib.get_close_matches(word.lower(), list(by_lower), n=1, cutoff=0.6)
    return f"; did you mean {by_lower[close[0]]!r}?" if close else ""


def _format_errors(err: ValidationError, *, source: str) -> str:
    """`file: key.path: what was expected, got what` (one clause per problem, '; '-joined)."""
    parts = []
    for e in err.errors():
        loc = [str(p) for p in e["loc"]]
        path = ".".join(loc) or "study"
        if e["type"] == "extra_forbidden":
            parent = _schema_at(loc[:-1])
            hint = _suggest(loc[-1], parent.model_fields) if parent else ""
            expected = f" (expected one of: {', '.join(parent.model_fields)})" if parent and not hint else ""
            parts.append(f"{source}: unknown key {path!r}{hint}{expected}")
            continue
        if e["type"] == "missing":
            parts.append(f"{source}: {path}: required key missing")
            continue
        msg = e["msg"].removeprefix("Value error, ")
        parts.append(f"{source}: {path}: {msg}, got {e.get('input')!r}")
    return "; ".join(parts)


def _schema_at(loc: list[str]) -> type[BaseModel] | None:
    model: type[BaseModel] = StudySpec
    i = 0
    while i < len(loc):
        f = model.model_fields.get(loc[i])
        if f is None:
            return None
        ann = f.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            model, i = ann, i + 1
            continue
        # dict[str, ParamSpec] / Optional[...]: look through to the model inside
        inner = [a for a in getattr(ann, "__args__", ()) if isinstance(a, type) and issubclass(a, BaseModel)]
        inner += [b for a in getattr(ann, "__args__", ()) for b in getattr(a, "__args__", ())
                  if isinstance(b, type) and issubclass(b, BaseModel)]
        if not inner:
            return None
        model = inner[0]
        # dict-valued fields put the user's key (e.g. the parameter name) in the path: skip it
        i += 2 if "dict" in str(ann) else 1
    return model


# --------------------------------------------------------------------------- run / resume
TAG_KIND = "i2ploc.kind"
LAUNCH_KIND = "study-launch"


@dataclass
class WorkerView:
    device: str
    row: str = ""
    seed: int = 0
    config_hash: str = ""
    epoch: int = 0
    epochs: int = 0
    started: float = 0.0
    state: str = "starting"  # starting | running | idle | exited


@dataclass
class Snapshot:
    """What the live view shows: study counts and each local worker's current run."""

    study: str
    total: int
    done: int = 0
    running: int = 0
    pending: int = 0
    failed: int = 0
    workers: dict[int, WorkerView] = field(default_factory=dict)
    started: float = 0.0
    last_events: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class LaunchResult:
    study: str
    total: int  # unique runs in the study
    finished: int  # FINISHED in MLflow after this launch
    executed: int  # runs this launch executed to the end (FINISHED or FAILED)
    failed: tuple[tuple[str, int, str, str], ...]  # (row, seed, config_hash, reason) of unfinished runs
    wall_s: float
    runs_s: float  # the runs' own time (sum of RunOutcome.duration_s)
    parent_run_id: str | None
    workers: int

    @property
    def complete(self) -> bool:
        return self.finished == self.total

    @property
    def overhead_per_run_s(self) -> float | None:
        """(wall time x workers - runs' own time) / runs executed: what orchestration costs per run."""
        if not self.executed:
            return None
        return (self.wall_s * self.workers - self.runs_s) / self.executed


def finished_hashes(study: Study) -> set[str]:
    from orchestrator import tracking

    return {r.tags.get("i2ploc.config_hash", "") for r in tracking.find_runs(experiment=study.name)
            if r.status == "FINISHED"}


def run_records(study: Study) -> list[RunRecord]:
    """The tracking store's child runs of the study (oldest first) as RunRecords."""
    from orchestrator import tracking

    out = []
    for r in tracking.find_runs(experiment=study.name):
        h = r.tags.get("i2ploc.config_hash")
        if not h or r.tags.get(TAG_KIND) == LAUNCH_KIND:
            continue
        duration = r.end_s - r.start_s if r.status == "FINISHED" and r.end_s and r.start_s else None
        out.append(RunRecord(run_id=r.run_id, config_hash=h, status=r.status, duration_s=duration,
                             metrics=r.metrics, tags=r.tags))
    return out


def plan_study(study: Study, *, storage: str | None = None, queue_dir: Path | None = None) -> list[PlanEntry]:
    """The plan, with MLflow's view corrected by the queue's: a RUNNING MLflow run whose worker is
    gone (kill -9) is pending (it resumes from its checkpoint on the next `study run`)."""
    plan = make_plan(study, records=run_records(study))
    live = _live_hashes(study, storage=storage, queue_dir=queue_dir)
    if live is None:
        return plan
    return [PlanEntry(run=e.run, state="pending", also_rows=e.also_rows, duration_s=e.duration_s,
                      estimated=e.estimated, run_id=e.run_id)
            if e.state == "running" and e.run.config_hash not in live else e for e in plan]


def _live_hashes(study: Study, *, storage: str | None, queue_dir: Path | None) -> set[str] | None:
    from optuna.trial import TrialState

    from orchestrator import queue as q
    from orchestrator.storage import default_journal_path, open_storage

    if storage is None and not default_journal_path(study.name, root=queue_dir).exists():
        return None  # never queued here: nothing to correct (and plan creates no files)
    queue = q.Queue(open_storage(storage, study=study.name, queue_dir=queue_dir), study=study.name)
    return {t.user_attrs.get(q.A_HASH, "") for t in queue.trials(states=(TrialState.RUNNING,))
            if not queue.is_stale(t)}


def run_study(
    study: Study,
    *,
    workers: int | None = None,
    devices: str | None = None,
    storage: str | None = None,
    queue_dir: Path | None = None,
    checkpoints: Path | None = None,
    run_fn: str | None = None,
    on_update: Any = None,
    poll_s: float = 0.5,
    grace_s: int | None = None,
    launch: Literal["run", "work"] = "run",
    log_report: bool = True,
) -> LaunchResult:
    """Run what is missing: sync the queue, start one worker per device slot, watch, report.

    `launch="run"` re-queues runs that failed before (retry); `"work"` joins an existing queue
    and only adds what nobody queued. A parent MLflow run records the launch (study file as
    artifact, the report table as Markdown and CSV); none is made when nothing is left to run.
    """
    import platform

    from orchestrator import queue as q
    from orchestrator import tracking
    from orchestrator.storage import open_storage

    t0 = time.time()
    slots = q.parse_devices(devices, workers=workers)
    qs = open_storage(storage, study=study.name, queue_dir=queue_dir, **({"grace_s": grace_s} if grace_s else {}))
    queue = q.Queue(qs, study=study.name)
    done_before = finished_hashes(study)
    runs = study.unique_runs()
    todo = [r for r in runs if r.config_hash not in done_before]
    if not todo:
        return LaunchResult(study=study.name, total=len(runs), finished=len(runs), executed=0, failed=(),
                            wall_s=time.time() - t0, runs_s=0.0, parent_run_id=None, workers=len(slots))

    parent = tracking.start_run(experiment=study.name, run_name=f"{launch} {time.strftime('%Y-%m-%d %H:%M:%S')}",
                                tags={TAG_KIND: LAUNCH_KIND, "i2ploc.study": study.name,
                                      "i2ploc.host": platform.node(), "i2ploc.storage": qs.kind,
                                      "i2ploc.workers": str(len(slots))},
                                description=tracking.study_description(study.spec.description, path=study.path))
    parent.log_artifact(study.path)
    parent.log_params({"study.runs": len(runs), "study.todo": len(todo), "study.workers": len(slots),
                       "study.devices": ",".join(slots)})
    queue.sync(todo, finished=done_before, retry_failed=launch == "run")

    threads = q.cpu_threads(len(slots))  # the cores split between the workers (GPU workers still use CPU threads)
    specs = [q.WorkerSpec(index=i, device=d, threads=threads, study=study.name, storage_url=storage,
                          queue_dir=str(queue_dir) if queue_dir else None, experiment=study.name,
                          parent_run_id=parent.run_id, checkpoints=str(checkpoints or q.CHECKPOINTS),
                          run_fn=run_fn or q.DEFAULT_RUN_FN, tracking_uri=tracking.tracking_uri(),
                          grace_s=grace_s)
             for i, d in enumerate(slots)]
    snap = Snapshot(study=study.name, total=len(runs), started=t0,
                    workers={s.index: WorkerView(device=s.device) for s in specs})
    events = q.event_queue()
    procs = q.start_workers(specs, events=events)
    runs_s, executed, status = 0.0, 0, "FINISHED"
    last_count = 0.0
    try:
        while True:
            alive = [p.is_alive() for p in procs]  # also reaps exited workers (no zombies)
            while True:
                try:
                    ev = events.get_nowait()
                except Exception:  # queue.Empty; the exact class lives in the stdlib `queue` module
                    break
                runs_s, executed = _apply_event(snap, ev, runs_s=runs_s, executed=executed)
            for i, (p, up) in enumerate(zip(procs, alive, strict=True)):
                if not up and snap.workers[i].state != "exited":
                    snap.workers[i].state = "exited"
                    if p.exitcode not in (0, None):
                        snap.last_events.append(f"worker {i} died (exit code {p.exitcode}); its run is re-queued")
            if time.time() - last_count > 1.0 or not any(alive):
                snap.__dict__.update(queue.counts(finished_hashes=done_before))
                last_count = time.time()
            if on_update is not None:
                on_update(snap)
            if not any(alive):
                break
            time.sleep(poll_s)
    except KeyboardInterrupt:
        status = "KILLED"
        for p in procs:
            if p.is_alive():
                p.terminate()  # SIGTERM -> KeyboardInterrupt in the worker: the run is marked KILLED
        for p in procs:
            p.join(timeout=30)
        parent.terminate(status="KILLED", error="interrupted")
        raise
    finally:
        events.close()

    done_after = finished_hashes(study)
    trials = {t.user_attrs.get(q.A_HASH): t for t in queue.trials()}
    failed = tuple((r.row, r.seed, r.config_hash, _reason(trials.get(r.config_hash)))
                   for r in runs if r.config_hash not in done_after)
    result = LaunchResult(study=study.name, total=len(runs), finished=sum(r.config_hash in done_after for r in runs),
                          executed=executed, failed=failed, wall_s=time.time() - t0, runs_s=runs_s,
                          parent_run_id=parent.run_id, workers=len(slots))
    metrics = {"study/wall_s": result.wall_s, "study/runs_s": runs_s, "study/executed": float(executed),
               "study/finished": float(result.finished), "study/total": float(result.total)}
    if result.overhead_per_run_s is not None:
        metrics["study/overhead_per_run_s"] = result.overhead_per_run_s
    parent.log_metrics(metrics, step=0)
    if log_report:
        _log_report(study, parent)
    parent.terminate(status=status if result.complete else "FAILED",
                     error=None if result.complete else f"{len(failed)} of {len(runs)} runs not finished")
    return result


def _reason(trial: Any) -> str:
    """Why a run is not finished, from its latest queue trial."""
    from optuna.trial import TrialState

    from orchestrator import queue as q

    if trial is None:
        return "not run"
    if trial.state == TrialState.RUNNING:
        return "interrupted (its worker is gone; resumes from its checkpoint next time)"
    if trial.state == TrialState.WAITING:
        return "not run (still queued)"
    return str(trial.user_attrs.get(q.A_ERROR) or trial.user_attrs.get(q.A_OUTCOME) or "not run")


def _apply_event(snap: Snapshot, ev: Any, *, runs_s: float, executed: int) -> tuple[float, int]:
    w = snap.workers.setdefault(ev.worker, WorkerView(device="?"))
    if ev.kind == "start":
        w.row, w.seed, w.config_hash, w.epoch, w.epochs = ev.row, ev.seed, ev.config_hash, 0, ev.epochs
        w.started, w.state = ev.time, "running"
    elif ev.kind == "epoch":
        w.epoch = ev.epoch
    elif ev.kind == "end":
        w.state = "idle"
        snap.last_events.append(f"{ev.row} seed {ev.seed} ({ev.config_hash}): {ev.status}"
                                + (f" - {ev.error.splitlines()[0]}" if ev.error else ""))
        if ev.status in ("FINISHED", "FAILED"):
            runs_s += ev.duration_s
            executed += 1
    elif ev.kind == "exit":
        w.state = "exited"
    del snap.last_events[:-5]
    return runs_s, executed


def _log_report(study: Study, parent: Any) -> None:
    """The study's table on the parent run, as Markdown and CSV (best effort: a report bug must not
    hide the runs' results)."""
    import logging

    try:
        from orchestrator import report, tracking

        results = report.load_results(study)
        table = report.compute_report(study, results=results, params=report.row_parameters(study))
        parent.log_text(report.render(table, fmt="md"), artifact_file="report.md")
        tracking.log_file_text(parent, text=report.render(table, fmt="csv"), name="report.csv")
    except Exception:
        logging.getLogger(__name__).exception("could not build the report for the parent run")
        return
    try:  # the per-study plots: metrics per row with intervals, Recall@N of every row
        import tempfile

        from orchestrator import diagnostics

        values, low, high, curves = report.study_plot_inputs(table, results=results)
        with tempfile.TemporaryDirectory() as tmp:
            written = diagnostics.write_study_plots(
                out_dir=Path(tmp), rows=[r.name for r in table.rows], metrics=list(table.metrics),
                values=values, low=low, high=high, curves=curves, baseline=table.baseline, study=study.name)
            for path in written.values():
                parent.log_artifact(path, artifact_path="plots")
    except Exception:
        logging.getLogger(__name__).exception("could not draw the study plots for the parent run")
