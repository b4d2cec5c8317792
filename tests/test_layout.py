"""The package's shape: stages as subpackages whose imports point one way, and short functions.

Every import counts, wherever it is written (module level, inside a function, under
``TYPE_CHECKING``): an import moved into a function to dodge a cycle is still a cycle.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "tagslam"

# Lowest first. A module may import its own stage and those listed before it, never one after.
STAGES = (
    "core",
    "io",
    "detection",
    "backends",
    "eval",
    "sim",
    "localization",
    "viz",
    "pipeline",
    "cli",
)
# Third-party packages only one stage may import (the rest stay light and testable without them).
CONFINED = {
    "gtsam": {"backends"},
    "rerun": {"viz"},
    "rerun_cli": {"viz"},
    "matplotlib": {"eval"},
    "pupil_apriltags": {"detection"},
    "tqdm": {"cli", "detection", "pipeline", "sim"},
}
# Stages that stay free of OpenCV (numpy maths and records).
NO_OPENCV = {"core", "backends", "eval"}
MAX_FUNCTION_LINES = 80


@dataclass(frozen=True)
class Import:
    source: str  # the importing module, dotted
    target: str  # the imported module (for ``from m import name``: m.name when that is a module)
    line: int


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _resolve(source: str, is_package: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = source.split(".") if is_package else source.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(name: str, path: Path) -> list[Import]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out += [Import(name, a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(name, path.name == "__init__.py", node)
            for a in node.names:
                sub = f"{target}.{a.name}"
                out.append(Import(name, sub if sub in MODULES else target, node.lineno))
    return out


ALL_IMPORTS = [i for name, path in MODULES.items() for i in imports_of(name, path)]


def stage_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and parts[1] in STAGES) else None


def internal_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for i in ALL_IMPORTS:
        if i.target in MODULES and i.target != i.source:
            # a package's __init__ importing its own submodules is how packages work, and a
            # submodule's import of a sibling runs the __init__ only once: not an edge back
            graph[i.source].add(i.target)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_every_module_belongs_to_a_stage():
    loose = [m for m in MODULES if m.count(".") and stage_of(m) is None and m != "tagslam.__main__"]
    assert not loose, f"modules outside the stage subpackages: {loose}"


def test_no_import_cycle():
    found = cycles(internal_graph())
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def test_a_cycle_is_found():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_imports_point_down_the_stages():
    wrong = []
    for i in ALL_IMPORTS:
        src, dst = stage_of(i.source), stage_of(i.target)
        if src is None or dst is None or not i.target.startswith("tagslam."):
            continue
        if STAGES.index(dst) > STAGES.index(src):
            wrong.append(
                f"{MODULES[i.source].relative_to(PACKAGE.parent)}:{i.line} imports {i.target}"
            )
    assert not wrong, "imports up the stages:\n" + "\n".join(wrong)


@pytest.mark.parametrize("package", sorted(CONFINED))
def test_heavy_libraries_stay_in_their_stage(package):
    where = [
        f"{MODULES[i.source].relative_to(PACKAGE.parent)}:{i.line}"
        for i in ALL_IMPORTS
        if i.target.split(".")[0] == package and stage_of(i.source) not in CONFINED[package]
    ]
    assert not where, f"{package} imported outside {sorted(CONFINED[package])}: {where}"


def test_core_backends_and_eval_do_not_import_opencv():
    where = [
        f"{MODULES[i.source].relative_to(PACKAGE.parent)}:{i.line}"
        for i in ALL_IMPORTS
        if i.target.split(".")[0] == "cv2" and stage_of(i.source) in NO_OPENCV
    ]
    assert not where, f"cv2 imported in {sorted(NO_OPENCV)}: {where}"


def long_functions(limit: int) -> list[str]:
    out = []
    for path in MODULES.values():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = (node.end_lineno or node.lineno) - node.lineno + 1
                if n > limit:
                    out.append(
                        f"{path.relative_to(PACKAGE.parent)}:{node.lineno} {node.name} ({n} lines)"
                    )
    return out


def test_no_library_function_is_longer_than_80_lines():
    found = long_functions(MAX_FUNCTION_LINES)
    assert not found, f"functions over {MAX_FUNCTION_LINES} lines:\n" + "\n".join(found)
