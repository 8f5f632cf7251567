"""Reading the project's YAML files strictly: UTF-8, the safe loader, no key written twice.

PyYAML's safe loader keeps the last of two equal keys silently; in a study file that means a
row (or an override) replaced without a word. `load_yaml` refuses it and names both lines.

Aliases (`*name`) share a node instead of copying it, so a few hundred bytes of aliases of aliases
expand to billions of values once anything walks the result (validation, hashing, printing): the
expanded size is counted on the node graph before anything is built, and a document above
MAX_EXPANDED_NODES (or one that refers to itself) is refused, naming the file. Only regular files
are read: a FIFO would block the reader forever, a folder or a symlink loop is named as such.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import Any

import yaml

from orchestrator.errors import ConfigError

# Values (scalars, lists, mappings) a document may hold once its aliases are expanded: a study file
# holds a few hundred; ten thousand leaves room for big grids, and walking that many is instant.
MAX_EXPANDED_NODES = 10_000


class AliasBombError(yaml.YAMLError):
    """A document whose aliases expand beyond MAX_EXPANDED_NODES values, or that contains itself."""


class StrictSafeLoader(yaml.SafeLoader):
    """yaml.SafeLoader that raises on a mapping key given twice and on aliases that expand too far."""

    def get_single_node(self) -> yaml.Node | None:
        node = super().get_single_node()
        if node is not None:
            _check_expansion(node)
        return node


def _check_expansion(root: yaml.Node, *, limit: int = MAX_EXPANDED_NODES) -> None:
    """AliasBombError when the tree `root` stands for (every alias expanded) exceeds `limit` nodes or is
    infinite. Memoised per node, so the count costs one visit per node however far it expands."""
    sizes: dict[int, int] = {}
    active: set[int] = set()

    def size(node: yaml.Node) -> int:
        key = id(node)
        if key in sizes:
            return sizes[key]
        if key in active:
            raise AliasBombError(f"an alias refers to a value that contains it (line {node.start_mark.line + 1}): "
                                 "the document would be infinite")
        active.add(key)
        total = 1
        if isinstance(node, yaml.SequenceNode):
            children = node.value
        elif isinstance(node, yaml.MappingNode):
            children = [n for pair in node.value for n in pair]
        else:
            children = []
        for child in children:
            total += size(child)
            if total > limit:
                raise AliasBombError(f"its aliases expand to more than {limit} values (from line "
                                     f"{node.start_mark.line + 1}); refusing to expand them (write the values out)")
        active.discard(key)
        sizes[key] = total
        return total

    size(root)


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
    if isinstance(err, AliasBombError):
        return f"{source}: {err}"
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
    problem = not_a_regular_file(path)
    if problem:
        raise ConfigError(f"{path}: {problem}")
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start}: {err.reason})") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read ({err.strerror or err})") from None
    return loads_yaml(text, source=str(path))


def not_a_regular_file(path: Path) -> str | None:
    """Why `path` cannot be read as a file (a folder, a FIFO, a symlink loop, ...), or None when it can
    (None too when it does not exist: the reader says "no such file")."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return None if not os.path.islink(path) else "a symlink to nothing"
    except OSError as err:  # ELOOP: a symlink loop; EACCES; ENAMETOOLONG ...
        return f"cannot be read ({err.strerror or type(err).__name__})"
    if stat.S_ISREG(mode):
        return None
    kind = ("a folder" if stat.S_ISDIR(mode) else "a FIFO (named pipe)" if stat.S_ISFIFO(mode)
            else "a socket" if stat.S_ISSOCK(mode) else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
            else "not a regular file")
    return f"is {kind}, not a file" if kind != "not a regular file" else kind
