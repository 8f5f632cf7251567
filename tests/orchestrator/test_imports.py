"""No import cycles: arrows between the project's modules go one way (ARCHITECTURE.md, by level).

Three checks. The static ones read every module's imports and fail naming the cycle: the
import-time imports (module level, outside functions and `if TYPE_CHECKING:`) of every project
module, and within the orchestrator also the imports inside functions (a lazy import that
points up a level is a cycle by design even when it never fails at run time). The dynamic one imports every
module on its own in a fresh interpreter, with no project module loaded before it, so an order
that only works because something else was imported first fails too. Third-party packages
(torch, mlflow) stay loaded between modules: they are not ours and importing them once keeps the
test fast.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("orchestrator", "models")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _import_time_imports(path: Path, *, module: str, known: set[str], lazy: bool = False) -> set[str]:
    """The project modules `module` imports when it is imported (with `lazy`: also inside functions)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()

    def visit(nodes: list[ast.stmt]) -> None:
        for node in nodes:
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                continue
            if isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
                found.add(base)
                found.update(f"{base}.{a.name}" for a in node.names)  # `from pkg import submodule`
            elif isinstance(node, ast.ClassDef) or (lazy and isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)):
                visit(node.body)  # a class body runs at import time; a function body when called
            elif isinstance(node, ast.If | ast.Try | ast.With | ast.For | ast.While) or (
                    lazy and isinstance(node, ast.stmt) and hasattr(node, "body")):
                for block in ("body", "orelse", "finalbody", "handlers"):
                    for sub in getattr(node, block, []):
                        visit(sub.body if isinstance(sub, ast.ExceptHandler) else [sub])

    visit(tree.body)
    out = set()
    for name in found:
        # `import a.b.c` also imports a and a.b
        parts = name.split(".")
        out.update(".".join(parts[:i]) for i in range(1, len(parts) + 1))
    return {m for m in out if m in known and m != module}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := dfs(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := dfs(node)):
            return found
    return None


def _graph(*, lazy: bool, only: str | None = None) -> dict[str, set[str]]:
    modules = {k: v for k, v in _modules().items() if only is None or k.split(".")[0] == only}
    known = set(modules)
    graph = {}
    for name, path in modules.items():
        deps = _import_time_imports(path, module=name, known=known, lazy=lazy)
        # a package's __init__ is imported before its submodules: importing a submodule means its parents too
        graph[name] = {d for d in deps if not name.startswith(d + ".")}
    return graph


def test_no_import_cycle_between_project_modules() -> None:
    cycle = _cycle(_graph(lazy=False))
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_orchestrator_imports_point_down_even_inside_functions() -> None:
    cycle = _cycle(_graph(lazy=True, only="orchestrator"))
    assert cycle is None, "import cycle (counting imports inside functions): " + " -> ".join(cycle or [])


def test_the_cycle_check_finds_a_cycle() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


@pytest.mark.slow  # imports torch, mlflow, optuna, open3d once (~10-60 s); the static check above runs by default
def test_every_module_imports_alone() -> None:
    code = (
        "import importlib, sys\n"
        "failed = []\n"
        "for name in sys.argv[1:]:\n"
        "    for loaded in [m for m in sys.modules if m.split('.')[0] in ('orchestrator', 'models')]:\n"
        "        del sys.modules[loaded]\n"
        "    try:\n"
        "        importlib.import_module(name)\n"
        "    except Exception as err:\n"
        "        failed.append(f'{name}: {type(err).__name__}: {err}')\n"
        "print('\\n'.join(failed))\n"
        "sys.exit(1 if failed else 0)\n"
    )
    names = sorted(_modules())
    proc = subprocess.run([sys.executable, "-c", code, *names], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
