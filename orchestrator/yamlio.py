"""Reading the project's YAML files strictly: UTF-8, the safe loader, no key written twice.

PyYAML's safe loader keeps the last of two equal keys silently; in a study file that means a
row (or an override) replaced without a word. `load_yaml` refuses it and names both lines.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from orchestrator.errors import ConfigError


class StrictSafeLoader(yaml.SafeLoader):
    """yaml.SafeLoader that raises on a mapping key given twice."""


def _mapping_without_duplicates(loader: StrictSafeLoader, node: yaml.MappingNode) -> dict[Any, Any]:
    # The keys written in this mapping only: a key merged in with `<<` may be overridden on purpose.
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":
            continue
        key = loader.construct_object(key_node, deep=True)
        line = key_node.start_mark.line + 1
        try:
            first = seen.get(key)
        except TypeError:  # an unhashable key: construct_mapping below reports it
            continue
        if first is not None:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r} (first given on line {first})", key_node.start_mark)
        seen[key] = line
    loader.flatten_mapping(node)
    return loader.construct_mapping(node, deep=True)


StrictSafeLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _mapping_without_duplicates)


def _message(err: yaml.YAMLError, *, source: str) -> str:
    problem = getattr(err, "problem", None) or str(err).splitlines()[0]
    mark = getattr(err, "problem_mark", None)
    if mark is None:
        return f"{source}: not valid YAML ({problem})"
    return f"{source}: line {mark.line + 1} not valid YAML ({problem}, column {mark.column + 1})"


def loads_yaml(text: str, *, source: str) -> Any:
    """Parse YAML text with StrictSafeLoader; ConfigError naming `source` and the line on failure."""
    try:
        return yaml.load(text, Loader=StrictSafeLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as err:
        raise ConfigError(_message(err, source=source)) from None


def load_yaml(path: Path) -> Any:
    """A YAML file as UTF-8 through StrictSafeLoader; ConfigError (one line) when unreadable."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start}: {err.reason})") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read ({err.strerror or err})") from None
    return loads_yaml(text, source=str(path))
