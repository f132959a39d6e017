"""The co-simulation package has no import cycle: no module imports, directly or through
others, a module that imports it, counting imports inside functions too (a cycle hidden in
a function still ties the modules together) and an import of the package itself as an
import of its ``__init__`` (which imports the public modules)."""

import ast
from pathlib import Path

import lapcam.pipeline.cosim as package

PACKAGE = package.__name__


def _import_graph() -> dict[str, set[str]]:
    """{module: package modules it imports} from the source of every module of the package."""
    folder = Path(package.__file__).parent
    modules = {p.stem for p in folder.glob("*.py")}
    graph = {}
    for name in sorted(modules):
        tree = ast.parse((folder / f"{name}.py").read_text())
        targets = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level:
                # relative: from . import x / from .x import y
                base = node.module.split(".")[0] if node.module else None
                names = [base] if base else [a.name for a in node.names]
                targets.update(n if n in modules else "__init__" for n in names)
                continue
            if isinstance(node, ast.ImportFrom) and node.module:
                full = [node.module]
                if node.module == PACKAGE:   # from lapcam.pipeline.cosim import x
                    full = [f"{PACKAGE}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                full = [a.name for a in node.names]
            else:
                continue
            for f in full:
                if f == PACKAGE:
                    targets.add("__init__")
                elif f.startswith(PACKAGE + "."):
                    sub = f[len(PACKAGE) + 1:].split(".")[0]
                    targets.add(sub if sub in modules else "__init__")
        graph[name] = targets - {name}
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}   # 1 visiting, 2 done

    def visit(node, path):
        if state.get(node) == 2:
            return None
        if state.get(node) == 1:
            return path[path.index(node):] + [node]
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            found = visit(nxt, path + [node])
            if found:
                return found
        state[node] = 2
        return None

    for node in sorted(graph):
        found = visit(node, [])
        if found:
            return found
    return None


def test_the_package_has_no_import_cycle():
    graph = _import_graph()
    # the analysis sees the package's structure (else the test proves nothing)
    assert {"master", "radau", "system"} <= set(graph)
    assert "radau" in graph["integration"] and "system" in graph["master"]
    cycle = _cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_cycle_check_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
