"""The import graph (issue 8): the robot path stands alone, and the cycles the issue lists are gone.

Read from the source with ``ast`` — every ``import``/``from … import`` anywhere in a module (top level, inside
functions, under ``if TYPE_CHECKING``), relative imports resolved — so an import that runs only on some path
counts as much as one at the top.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("firmware_py", "drivers", "hil", "tools")


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Every module name ``path`` imports (absolute; ``from a import b`` counts ``a`` and ``a.b``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    me = _module_name(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join([*base, node.module] if node.module else base)
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
    return out


def _graph() -> dict[str, set[str]]:
    mods = {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        graph[name] = {m for m in _imports(path) if m in mods and m != name}
    return graph


GRAPH = _graph()


def _top(module: str) -> str:
    return module.split(".")[0]


def test_the_graph_is_read() -> None:
    # a reader that found nothing would pass every test below: the known downward edges must be there
    assert "drivers.protocol" in GRAPH["drivers.odrive"]
    assert "firmware_py.runtime" in GRAPH["hil.runner"]
    assert "firmware_py.config" in GRAPH["firmware_py.reference"] or "firmware_py.reference" in GRAPH[
        "firmware_py.config"]
    assert len(GRAPH) > 40


@pytest.mark.parametrize("package", ["firmware_py", "drivers"])
def test_the_robot_path_never_imports_hil_or_tools(package: str) -> None:
    bad = {(m, dep) for m, deps in GRAPH.items() if _top(m) == package for dep in deps
           if _top(dep) in ("hil", "tools")}
    assert not bad, sorted(bad)


def test_drivers_know_nothing_of_controllers() -> None:
    bad = {(m, dep) for m, deps in GRAPH.items() if _top(m) == "drivers" for dep in deps if _top(dep) != "drivers"}
    assert not bad, sorted(bad)


def test_hil_never_imports_tools() -> None:
    bad = {(m, dep) for m, deps in GRAPH.items() if _top(m) == "hil" for dep in deps if _top(dep) == "tools"}
    assert not bad, sorted(bad)


@pytest.mark.parametrize(("a", "b"), [
    ("firmware_py.config", "firmware_py.reference"),
    ("tools.figures", "tools.cli"),
])
def test_the_cycles_the_issue_lists_are_gone(a: str, b: str) -> None:
    assert not (b in GRAPH[a] and a in GRAPH[b]), (a, b)
    assert "tools.cli" not in GRAPH["tools.figures"]  # the CLI's errors live in the leaf tools.errors
    assert not GRAPH["tools.errors"]


def test_no_import_cycle_in_the_robot_path() -> None:
    """No cycle at all among firmware_py/ and drivers/ modules (function-level imports included)."""
    nodes = {m for m in GRAPH if _top(m) in ("firmware_py", "drivers")}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(GRAPH[m] & nodes):
            if d.startswith(m + "."):  # a package importing its own submodule is not a cycle
                continue
            if state.get(d) == 1:
                return [*stack[stack.index(d):], d]
            if d not in state:
                found = visit(d)
                if found:
                    return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(nodes):
        if m not in state:
            cycle = visit(m)
            assert cycle is None, " → ".join(cycle)
