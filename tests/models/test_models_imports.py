"""models/ is self-contained: it imports nothing of the orchestrator and has no import cycle.

Every import statement counts, lazy ones inside functions included (a lazy import is still an
arrow between modules). The checker reads the files with ast, so it sees imports that never run;
it is tested on a copy of models/ with a planted import, so a checker that finds nothing fails.
"""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
OTHER_PROJECT_PACKAGES = ("orchestrator", "tests", "scripts")


def _imports(path: Path, *, package: str) -> set[str]:
    """Every module named by an import anywhere in the file (functions, classes, branches)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolved against the importing module's package
                base = ".".join([package, base] if base else [package])
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)  # `from models import losses`
    return found


def check_models(root: Path) -> list[str]:
    """Problems of the package at root/models: imports into other project packages, import cycles."""
    modules = {("models." + p.stem if p.stem != "__init__" else "models"): p
               for p in sorted((root / "models").glob("*.py"))}
    problems, edges = [], {}
    for name, path in modules.items():
        imported = _imports(path, package="models")
        for target in sorted(imported):
            if target.split(".")[0] in OTHER_PROJECT_PACKAGES:
                problems.append(f"{name} imports {target}")
        edges[name] = sorted(t for t in imported if t in modules and t != name and t != "models")
    # depth-first search for a back edge; the cycle is reported as the path that closes it
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in edges[node]:
            if state.get(nxt) == 1:
                cycle = path[path.index(nxt):] + [nxt]
                problems.append("import cycle: " + " -> ".join(cycle))
            elif nxt not in state:
                visit(nxt, [*path, nxt])
        state[node] = 2

    for node in edges:
        if node not in state:
            visit(node, [node])
    return problems


def test_models_import_nothing_of_the_orchestrator_and_have_no_cycle() -> None:
    assert check_models(REPO) == []


def _copy(tmp_path: Path) -> Path:
    shutil.copytree(REPO / "models", tmp_path / "models", ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def test_checker_finds_a_planted_lazy_orchestrator_import(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    target = root / "models" / "netvlad.py"
    target.write_text(target.read_text() + "\n\ndef _planted():\n    from orchestrator.config import RunConfig\n"
                      "    return RunConfig\n")
    assert check_models(root) == ["models.netvlad imports orchestrator.config",
                                  "models.netvlad imports orchestrator.config.RunConfig"]


def test_checker_finds_a_planted_lazy_cycle(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    # saliency imports netvlad at module level; netvlad importing saliency inside a function closes it
    target = root / "models" / "netvlad.py"
    target.write_text(target.read_text() + "\n\ndef _planted():\n    from models.saliency import SaliencyHead\n"
                      "    return SaliencyHead\n")
    problems = check_models(root)
    assert len(problems) == 1 and problems[0].startswith("import cycle: ")
    assert {"models.netvlad", "models.saliency"} <= set(problems[0].removeprefix("import cycle: ").split(" -> "))


def test_checker_finds_a_relative_import_cycle(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    target = root / "models" / "transformer.py"
    target.write_text(target.read_text() + "\n\nif False:\n    from . import saliency\n")
    assert any(p.startswith("import cycle: ") and "models.transformer" in p for p in check_models(root))
