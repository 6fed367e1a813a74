"""The import rules of ``model/``, read from the source (every import, top-level or not).

- No import cycles between modules of ``model`` (a function-level import used to hide several).
- Imports of other ``model`` modules are top-level, except in the command-line modules, which
  import the model inside their handlers so that ``worlddrive --help`` stays cheap.
- ``model.data`` and ``model.evaluation`` never import ``model.training``; nothing outside the
  command-line modules imports a command-line module.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CLI_MODULES = {
    "model.convert.cli",
    "model.evaluation.cli",
    "model.evaluation.closed_loop.command",
    "model.export.cli",
    "model.training.cli",
}
# Import edges allowed to break the rules below (none today).
KNOWN: set[tuple[str, str]] = set()


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(imported model module, at top level) for every import in ``path`` outside TYPE_CHECKING."""
    tree = ast.parse(path.read_text())
    found: list[tuple[str, bool]] = []

    def visit(node: ast.AST, top: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                continue
            if isinstance(child, ast.Import):
                found.extend((alias.name, top) for alias in child.names if alias.name.startswith("model"))
            elif isinstance(child, ast.ImportFrom) and child.module and child.module.startswith("model"):
                for alias in child.names:  # `from model.evaluation import generative_metrics`
                    candidate = f"{child.module}.{alias.name}"
                    is_module = (ROOT / Path(*candidate.split("."))).with_suffix(".py").is_file()
                    found.append((candidate if is_module else child.module, top))
            is_scope = isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef)
            visit(child, top and not is_scope)

    visit(tree, True)
    return found


GRAPH = {_module_name(p): _imports(p) for p in sorted((ROOT / "model").rglob("*.py"))}


def test_model_modules_form_no_import_cycle():
    graph = {
        name: {target for target, _ in imports if target in GRAPH and (name, target) not in KNOWN}
        for name, imports in GRAPH.items()
    }
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    cycles = []

    def walk(node: str, path: list[str]) -> None:
        state[node] = 1
        for target in sorted(graph[node]):
            if state.get(target) == 1:
                cycles.append(path[path.index(target) :] + [target])
            elif target not in state:
                walk(target, [*path, target])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            walk(name, [name])
    assert not cycles, "\n".join(" -> ".join(cycle) for cycle in cycles)


def test_model_imports_are_top_level_outside_the_command_line_modules():
    local = [
        f"{name} imports {target} inside a function"
        for name, imports in GRAPH.items()
        if name not in CLI_MODULES
        for target, top in imports
        if not top and (name, target) not in KNOWN
    ]
    assert not local, "\n".join(local)


def test_dependencies_point_down():
    problems = []
    for name, imports in GRAPH.items():
        for target, _ in imports:
            if name.startswith(("model.data", "model.evaluation")) and target.startswith("model.training"):
                problems.append(f"{name} imports {target}")
            if target in CLI_MODULES and name not in CLI_MODULES:
                problems.append(f"{name} imports the command-line module {target}")
    assert not problems, "\n".join(problems)
