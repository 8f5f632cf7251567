"""The study file: its schema, validation, reading it safely and editing it with its comments kept.

A study file (YAML, `studies/<name>.yaml`) declares a base config, named ablation rows and/or
grid axes, seeds and (optionally) a `tune` block. This module knows the file only; turning it
into runs is orchestrator.study.expand's job, its plan orchestrator.study.plan's. No dependency
on the queue, the tracking store or the report.

Reading goes through `read_raw` (UTF-8, PyYAML's safe loader: the file is untrusted); writing
(`add_row`, used by `tune best --write-row`) goes through ruamel.yaml's round-trip, which keeps
every comment and the layout of every other line.
"""

from __future__ import annotations

import difflib
import io
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, StrictInt, ValidationError, field_validator, model_validator

from orchestrator.errors import ConfigError
from orchestrator.schema import Strict, format_validation_error
from orchestrator.util import atomic_write

# Where `i2ploc study show NAME` looks: ./studies first (a user's own project), then the
# studies shipped beside this package.
PACKAGE_STUDIES = Path(__file__).resolve().parents[2] / "studies"
SEED_KEY = "train.seed"
# The metrics a paper-style table shows (test split, as the paper reports them).
DEFAULT_METRICS: tuple[str, ...] = ("test/recall@1", "test/recall@5", "test/recall@20", "test/max_f1")


# --------------------------------------------------------------------------- tune block
class ParamSpec(Strict):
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


class TuneSpec(Strict):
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
    seeds: list[StrictInt] = Field(default_factory=lambda: [1000], min_length=1)  # training seeds while tuning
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


# --------------------------------------------------------------------------- seeds until the answer is clear
class Until(Strict):
    """When a row has seeds enough: its Delta interval against the baseline is at most this wide."""

    halfwidth: float = Field(gt=0, allow_inf_nan=False)  # in the metric's printed unit: points for recall@N
    metric: str = "test/recall@1"  # the interval's metric (the report's compared metric by default)


class SeedRule(Strict):
    """`seeds: {start: 3, max: 16, until: {halfwidth: 3.0}}`: every row trains seeds first .. first+start-1,
    then rounds add `step` seeds to the rows whose Delta interval is wider than `until.halfwidth`, up to
    `max` (orchestrator.rounds). The rule looks at interval widths only, never at significance."""

    start: StrictInt = Field(ge=2)  # 2 seeds are the fewest with a seed variance
    max: StrictInt = Field(ge=2)
    step: StrictInt = Field(2, ge=1)
    first: StrictInt = Field(0, ge=0)  # the seed numbers are first, first + 1, ...
    until: Until

    @model_validator(mode="after")
    def _check(self) -> SeedRule:
        if self.max < self.start:
            raise ValueError(f"'max' ({self.max}) is below 'start' ({self.start})")
        return self

    @property
    def numbers(self) -> list[int]:
        """Every seed the rule may use, in the order rounds add them."""
        return list(range(self.first, self.first + self.max))


# --------------------------------------------------------------------------- study file
class Reference(Strict):
    """Published numbers shown beside ours: recall@N in percent, max_f1 in [0, 1], as papers print them."""

    source: str  # e.g. "paper Tab. 4 (KITTI-360 urban, 1/4 training data, single runs)"
    values: dict[str, dict[str, float]]  # row -> {"recall@1": 64.16, "max_f1": 0.78, ...}


class StudySpec(Strict):
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    description: str = ""
    base: dict[str, Any] = Field(default_factory=dict)  # preset + sections or dotted keys
    seeds: list[StrictInt] = Field(default_factory=lambda: [0], min_length=1)  # StrictInt: `true` is no seed
    # set from the form `seeds: {start, max, until}` (`seeds` then holds the start seeds, every row's first
    # round); never written by hand, and no part of any run's config (existing config hashes do not change)
    seed_rule: SeedRule | None = Field(None, exclude=True)
    baseline: str | None = None  # a row name; deltas and significance tests are against it
    rows: dict[str, dict[str, Any]] | None = None  # row name -> overrides (dotted keys or sections)
    grid: dict[str, list[Any]] | None = None  # dotted key -> values; crossed with the rows
    switches: dict[str, str] | None = None  # check-mark column -> "key" (truthy) or "key=value"
    reference: Reference | None = None
    tune: TuneSpec | None = None

    @model_validator(mode="before")
    @classmethod
    def _seed_rule(cls, data: Any) -> Any:
        if not isinstance(data, Mapping):
            return data
        if "seed_rule" in data:
            raise ValueError("'seed_rule' is not a study key: write seeds: {start: 3, max: 16, until: {halfwidth: 3.0}}")
        seeds = data.get("seeds")
        if not isinstance(seeds, Mapping):
            return data
        try:
            rule = SeedRule.model_validate(seeds)
        except ValidationError as err:  # named as the user wrote it: seeds.until.halfwidth, not seed_rule...
            first = err.errors()[0]
            where = ".".join(["seeds", *(str(p) for p in first["loc"])])
            raise ValueError(f"{where}: {first['msg']} (seeds: {{start: 3, max: 16, until: {{halfwidth: 3.0}}}})") from None
        return {**data, "seeds": rule.numbers[:rule.start], "seed_rule": rule}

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



# --------------------------------------------------------------------------- finding and reading
def study_path(name_or_path: str, *, search: Sequence[Path] | None = None) -> Path:
    """A study NAME (looked up in ./studies, then the shipped studies) or a path to a YAML file."""
    candidate = Path(name_or_path)
    if candidate.suffix in (".yaml", ".yml"):
        if not os.path.lexists(candidate):
            raise ConfigError(f"study file {candidate} not found")
        return candidate
    dirs = list(search) if search is not None else _search_dirs()
    for d in dirs:
        for suffix in (".yaml", ".yml"):
            p = d / f"{name_or_path}{suffix}"
            if p.is_file() or os.path.lexists(p):  # a FIFO, folder or symlink loop: the reader names it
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


def _search_dirs() -> list[Path]:
    here = Path.cwd() / "studies"
    return [here] if here.resolve() == PACKAGE_STUDIES else [here, PACKAGE_STUDIES]


def read_raw(path: Path) -> dict[str, Any]:
    """The file's YAML as plain data (UTF-8, safe loader, no duplicate keys); one-line ConfigError."""
    raw = _load_yaml_text(path)
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping of study keys (name, base, rows, ...), got {type(raw).__name__}")
    return raw


def _load_yaml_text(path: Path) -> Any:
    # The project's one strict reader: UTF-8, the safe loader, and a key written twice is an error
    # naming its line (a plain safe_load keeps the last value silently).
    from orchestrator.yamlio import load_yaml

    return load_yaml(path)


def validate_spec(raw: Mapping[str, Any], *, source: str) -> StudySpec:
    try:
        return StudySpec.model_validate(raw)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source=source, root=StudySpec)) from None


# --------------------------------------------------------------------------- editing (round-trip)
def _round_trip() -> Any:
    from ruamel.yaml import YAML

    rt = YAML(typ="rt")  # round-trip: comments, key order and flow style survive a load + dump
    rt.preserve_quotes = True
    rt.width = 10**6  # never re-wrap a long line of the user's file
    return rt


def add_row(path: Path, *, row: str, overrides: Mapping[str, Any], comment: str | None = None,
            check: Any = None) -> str:
    """Append `row: {overrides}` (one flow-style line) to the file's `rows` mapping, every other
    line and comment kept; `check(new_text)` may raise to refuse the result; atomic. Returns the text.

    The parsed content is read with the safe loader first (the file is untrusted); the round-trip
    parser only re-reads what the safe loader accepted.
    """
    raw = read_raw(path)
    if not isinstance(raw.get("rows"), dict):
        raise ConfigError(f"{path}: has no 'rows' mapping (grid-only study); add the tuned values by hand")
    if row in raw["rows"]:
        raise ConfigError(f"{path}: row {row!r} exists already; choose another --write-row name")
    from ruamel.yaml.comments import CommentedMap

    rt = _round_trip()
    original = path.read_text(encoding="utf-8")
    doc = rt.load(original)
    rows = doc["rows"]
    entry = CommentedMap((k, _plain(v)) for k, v in overrides.items())
    entry.fa.set_flow_style()
    text = _insert_row_text(original, rows=rows, row=row, entry=entry, comment=comment, rt=rt)
    if text is None:  # a layout the text insertion cannot place: ruamel's own dump (re-formats the rows)
        rows[row] = entry
        if comment:
            rows.yaml_set_comment_before_after_key(row, before=comment, indent=_indent(rows))
        buf = io.StringIO()
        rt.dump(doc, buf)
        text = buf.getvalue()
    if check is not None:
        check(text)  # raises: nothing is written
    atomic_write(path, text)
    return text


def _insert_row_text(original: str, *, rows: Any, row: str, entry: Any, comment: str | None, rt: Any) -> str | None:
    """The file with one line `  row: {...}` added after the last line of its `rows` block, every
    existing byte kept (a dump would re-space the user's hand-aligned rows). None when the layout
    is not a block mapping of rows (then the caller dumps), or the result does not read back."""
    import yaml

    keys = list(rows)
    if not keys or rows.fa.flow_style():
        return None
    indent = _indent(rows)
    lines = original.splitlines(keepends=True)
    last = int(rows.lc.key(keys[-1])[0])  # 0-based line of the last row's key
    end = last + 1
    while end < len(lines):  # the last row's value may go on over more indented lines
        stripped = lines[end].strip()
        width = len(lines[end]) - len(lines[end].lstrip(" "))
        if stripped and width <= indent:
            break
        end += 1
    while end > last + 1 and not lines[end - 1].strip():  # blank lines stay after the new row
        end -= 1
    one = io.StringIO()
    rt.dump({row: entry}, one)
    body = "".join(" " * indent + ln + "\n" for ln in one.getvalue().splitlines())
    note = "".join(" " * indent + "# " + c + "\n" for c in (comment or "").splitlines()) if comment else ""
    if end > 0 and not lines[end - 1].endswith("\n"):
        lines[end - 1] += "\n"
    text = "".join(lines[:end]) + note + body + "".join(lines[end:])
    try:
        new_rows = yaml.safe_load(text)["rows"]
        old_rows = yaml.safe_load(original)["rows"]
    except Exception:
        return None
    if list(new_rows) != [*old_rows, row] or any(new_rows[k] != old_rows[k] for k in old_rows):
        return None
    return text


def _indent(rows: Any) -> int:
    try:
        first = next(iter(rows))
        return int(rows.lc.key(first)[1])
    except Exception:  # no position information: the usual two spaces
        return 2


def _plain(value: Any) -> Any:
    # numpy / Optuna values as YAML scalars (ruamel refuses unknown types)
    if isinstance(value, bool | int | float | str) or value is None:
        return value
    if hasattr(value, "item"):
        return value.item()
    return value
