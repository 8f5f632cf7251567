"""A study file expanded into runs: every row x grid point x seed becomes one resolved RunConfig.

A run is identified by `config_hash` of its resolved config, so two rows that resolve to the same
config share one run, a finished run is never run again and an interrupted study only runs what
is missing. Pure: reads the file once, writes nothing, knows no queue, tracking store or report.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from orchestrator.config import RunConfig, config_hash, resolve_config, set_dotted, validate_tree
from orchestrator.errors import ConfigError
from orchestrator.study.spec import SEED_KEY, StudySpec, read_raw, study_path, validate_spec
from orchestrator.util import flatten, suggest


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
    overrides: dict[str, Any] = field(default_factory=dict)  # a launch's --set, on top of every row (with_overrides)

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


def with_seeds(study: Study, counts: Mapping[str, int]) -> Study:
    """The study with each row trained on the first `counts[row]` seeds of its seed rule (orchestrator.rounds).

    A row's runs are its first run's config with only `train.seed` changed: the same configs (and config
    hashes) that a list of these seeds in the study file gives."""
    rule = study.spec.seed_rule
    if rule is None:
        raise ConfigError(f"{study.path}: 'seeds' is a list, not a rule with start/max/until")
    runs: list[PlannedRun] = []
    for row in study.rows:
        first = study.runs_of(row)[0]
        n = counts.get(row, rule.start)
        if not 1 <= n <= rule.max:
            raise ValueError(f"row {row!r}: {n} seeds is outside 1..{rule.max}")
        for seed in rule.numbers[:n]:
            cfg = first.config.model_copy(update={"train": first.config.train.model_copy(update={"seed": seed})})
            runs.append(PlannedRun(row=row, seed=seed, config=cfg, config_hash=config_hash(cfg)))
    return Study(spec=study.spec, path=study.path, rows=study.rows, runs=tuple(runs), overrides=study.overrides)


# --------------------------------------------------------------------------- loading
def load_study(name_or_path: str | Path, *, search: Sequence[Path] | None = None) -> Study:
    path = study_path(str(name_or_path), search=search)
    return parse_study(read_raw(path), path=path)


def with_overrides(study: Study, overrides: Mapping[str, Any], *, source: str = "--set") -> Study:
    """The study with dotted overrides (a command's --set) applied on top of every row's resolved
    config, after the row's own overrides: new configs, so new config hashes. Checked in full (keys
    against the schema, every resulting config validated) before anything uses it."""
    if not overrides:
        return study
    for key in overrides:
        if key == SEED_KEY:
            raise ConfigError(f"{source} {key}: seeds come from the study's 'seeds' list ({study.path})")
        if key == "preset":
            raise ConfigError(f"{source} preset: a study's preset is its base.preset ({study.path}); "
                              "set it in the study file")
    runs = []
    for run in study.runs:
        tree = run.config.model_dump(mode="json")
        for key, value in overrides.items():
            set_dotted(tree, key, value, source=source)
        cfg = validate_tree(tree, source=f"{source} (row {run.row})")
        runs.append(PlannedRun(row=run.row, seed=run.seed, config=cfg, config_hash=config_hash(cfg)))
    rows = {row: {**flat, **overrides} for row, flat in study.rows.items()}
    return Study(spec=study.spec, path=study.path, rows=rows, runs=tuple(runs),
                 overrides={**study.overrides, **overrides})


def parse_study(raw: Mapping[str, Any], *, path: Path) -> Study:
    return expand(validate_spec(raw, source=str(path)), path=path)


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
            raise ConfigError(f"{src}: {where}: no row named {name!r}{suggest(name, rows)} (rows: {', '.join(rows)})")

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
                raise ConfigError(f"{src}: switches.{column}: unknown config key {key!r}{suggest(key, flat)}")


def _check_key(key: str, *, src: str) -> None:
    flat = flatten_overrides(RunConfig().model_dump(mode="json"))
    if key not in flat:
        raise ConfigError(f"{src}: unknown config key {key!r}{suggest(key, flat)}")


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



# --------------------------------------------------------------------------- helpers
def flatten_overrides(tree: Mapping[str, Any], *, source: str = "") -> dict[str, Any]:
    """{"model": {"saliency": True}, "loss.euc_weight": 0} -> {"model.saliency": True, "loss.euc_weight": 0}."""
    try:
        return flatten(tree)
    except TypeError as err:
        raise ConfigError(f"{source}: {err} (a config key like model.saliency)") from None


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


