"""The layout's rules, checked on the source (static: nothing is imported).

- No import cycle between lapcam modules (imports inside functions count too: a lazy import
  that hides a cycle is still a cycle).
- No stage module (``lapcam.pipeline.stages.*``) imports another stage: what two stages share
  lives in a library package.
- Layers: ``lapcam.models`` imports nothing of ``lapcam.fmus`` or ``lapcam.pipeline``, and
  ``lapcam.fmus`` nothing of ``lapcam.pipeline``.
- Size: no class over 400 lines, no function over 120 lines.

The graph helpers are checked on small hand-made graphs first, so a broken helper cannot pass
the real checks vacuously.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from lapcam.pipeline.stage_deps import PACKAGES, ROOT

MAX_CLASS_LINES = 400
MAX_FUNCTION_LINES = 120


def lapcam_modules() -> dict[str, Path]:
    """{module name: source file} of every lapcam module in the repository."""
    modules = {}
    for package, folder in PACKAGES.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join([package, *parts])] = path
    return modules


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """{module: the lapcam modules it imports}, at any depth of the file."""
    graph = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for alias in node.names:
                    sub = f"{node.module}.{alias.name}"
                    found.add(sub if sub in modules else node.module)
        graph[name] = {m for m in found if m in modules and m != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []
    counter = 0
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    out.append(sorted(component))
    return out


def oversized(path: Path) -> list[str]:
    """Classes and functions of ``path`` longer than the limits, as 'file:line name (n lines)'."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        limit = (MAX_CLASS_LINES if isinstance(node, ast.ClassDef) else
                 MAX_FUNCTION_LINES if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
                 else None)
        if limit is not None:
            n = node.end_lineno - node.lineno + 1
            if n > limit:
                where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
                found.append(f"{where}:{node.lineno} {node.name} ({n} lines)")
    return found


MODULES = lapcam_modules()
GRAPH = import_graph(MODULES)


def test_the_cycle_finder_finds_cycles_and_only_cycles():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set(), "c": {"b"}}) == []
    assert sorted(cycles({"a": {"b"}, "b": {"a"}, "c": {"d"}, "d": {"c"}})) == [["a", "b"],
                                                                               ["c", "d"]]


def test_the_import_graph_sees_lazy_imports(tmp_path):
    (tmp_path / "x.py").write_text("def f():\n    from lapcam.models.y import g\n")
    (tmp_path / "y.py").write_text("import lapcam.models.x\n")
    graph = import_graph({"lapcam.models.x": tmp_path / "x.py",
                          "lapcam.models.y": tmp_path / "y.py"})
    assert cycles(graph) == [["lapcam.models.x", "lapcam.models.y"]]


def test_no_import_cycle():
    assert cycles(GRAPH) == []


def test_no_stage_imports_another_stage():
    stages = {m for m in MODULES if m.startswith("lapcam.pipeline.stages.")}
    assert len(stages) >= 10, "the stage modules were not found"
    offending = {m: sorted(GRAPH[m] & stages) for m in sorted(stages) if GRAPH[m] & stages}
    assert offending == {}


@pytest.mark.parametrize("layer,forbidden", [
    ("lapcam.models", ("lapcam.fmus", "lapcam.pipeline")),
    ("lapcam.fmus", ("lapcam.pipeline",)),
])
def test_lower_layers_do_not_import_upper_ones(layer, forbidden):
    offending = {m: sorted(d for d in GRAPH[m] if d.startswith(forbidden))
                 for m in MODULES if m.startswith(layer)}
    assert {m: d for m, d in offending.items() if d} == {}


def test_the_size_check_catches_a_long_function(tmp_path):
    path = tmp_path / "long.py"
    path.write_text("def f():\n" + "    x = 1\n" * MAX_FUNCTION_LINES)
    assert len(oversized(path)) == 1


def test_no_class_or_function_is_too_long():
    found = [f for path in MODULES.values() for f in oversized(path)]
    assert found == []
