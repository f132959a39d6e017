"""The code each pipeline stage runs, as the file list of its ``deps`` in ``dvc.yaml``.

DVC reruns a stage when one of its dependencies changes, so a stage must list every source
file whose change can change its outputs: the stage module and, transitively, every
``lapcam.*`` module it imports (at module level or inside a function), the modules of the
block types that the stage's experiment files name (``type: force_control_loop``, through the
registry :data:`lapcam.pipeline.cosim.block_types.BLOCK_TYPES`, read here as text), and the
package data those modules read. The analysis is static (``ast``), so nothing is imported to
compute it.

Not counted: the other stages that ``lapcam.pipeline.cli`` imports to build its argument parser
(they do not change this stage's outputs).

``python -m lapcam.pipeline.stage_deps STAGE [EXPERIMENT_DIR ...]`` prints the list;
``tests/test_dvc_pipeline.py`` checks that ``dvc.yaml`` lists at least these files for every
stage, so the pipeline cannot silently miss a code change.
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Import name -> folder of the repository (pyproject.toml's package-dir).
PACKAGES = {"lapcam.models": "models", "lapcam.pipeline": "pipeline", "lapcam.fmus": "fmus"}
# Package data read at run time by a module: module -> files.
PACKAGE_DATA = {"lapcam.models.parameters": ["models/table1_creep_parameters.csv"],
                "lapcam.fmus.cosimulation": ["fmus/cosimulation.c"]}
# Blocks named in experiment files (``type: force_control_loop``: a registered type; the
# ``class:`` key and a class name or import path are other spellings of a type).
_BLOCK_CLASS = re.compile(r"^[\s{-]*(?:type|class):\s*[\"']?([A-Za-z_][\w.:]*)", re.MULTILINE)
_BLOCK_TYPES_FILE = ROOT / "pipeline" / "cosim" / "block_types.py"


def block_type_modules() -> dict[str, str]:
    """{registered block type: its module}, from the ``BLOCK_TYPES`` table of
    ``pipeline/cosim/block_types.py`` (parsed, not imported)."""
    tree = ast.parse(_BLOCK_TYPES_FILE.read_text(), filename=str(_BLOCK_TYPES_FILE))
    for node in tree.body:
        target = getattr(node, "target", None) or (node.targets[0] if isinstance(
            node, ast.Assign) else None)
        if isinstance(target, ast.Name) and target.id == "BLOCK_TYPES":
            table = ast.literal_eval(node.value)
            modules = {name: path.partition(":")[0] for name, path in table.items()}
            # a class name, or an import path ending in one, is read as its type
            modules.update({path.partition(":")[2]: path.partition(":")[0]
                            for path in table.values()})
            return modules
    raise RuntimeError(f"{_BLOCK_TYPES_FILE}: no BLOCK_TYPES table")


def experiment_block_modules(yaml_text: str) -> list[str]:
    """The modules of the blocks an experiment file names (registered types)."""
    types = block_type_modules()
    names = [name.rpartition(":")[2] if name.startswith("lapcam.") else name
             for name in _BLOCK_CLASS.findall(yaml_text)]
    return [types[name] for name in names if name in types]


def module_file(name: str) -> Path | None:
    """The source file of a ``lapcam.*`` module (a module or a package's ``__init__``), or None."""
    for package, folder in PACKAGES.items():
        if name == package:
            return ROOT / folder / "__init__.py"
        if name.startswith(package + "."):
            rest = name[len(package) + 1:].split(".")
            path = ROOT / folder / Path(*rest)
            if path.with_suffix(".py").is_file():
                return path.with_suffix(".py")
            if (path / "__init__.py").is_file():
                return path / "__init__.py"
    return None


def _imports_of(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            # `from lapcam.pipeline import cosim` imports the submodule lapcam.pipeline.cosim
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return {n for n in names if n.startswith("lapcam.")}


def imported_modules(module: str, experiment_dirs: tuple[Path, ...] = ()) -> set[str]:
    """``module`` and every ``lapcam.*`` module reachable from it (and from the experiments)."""
    todo = [module]
    for folder in experiment_dirs:
        for yaml_file in sorted(Path(folder).rglob("*.yaml")):
            todo += experiment_block_modules(yaml_file.read_text())
    seen: set[str] = set()
    while todo:
        name = todo.pop()
        if name in seen or module_file(name) is None:
            continue
        seen.add(name)
        parts = name.split(".")
        # importing a.b.c runs a/__init__ and a/b/__init__ first
        todo += [".".join(parts[:i]) for i in range(2, len(parts))]
        todo += sorted(_imports_of(module_file(name)))
    return seen


def stage_code_deps(module: str, experiment_dirs: tuple[Path, ...] = ()) -> list[str]:
    """Repository-relative paths of the code and package data the stage ``module`` runs."""
    modules = imported_modules(module, experiment_dirs) | {"lapcam.pipeline.cli"}
    modules |= {"lapcam.models.errors"}          # the CLI's error printing
    files = {module_file(m).relative_to(ROOT).as_posix() for m in modules}
    for m in modules:
        files.update(PACKAGE_DATA.get(m, []))
    return sorted(files)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print("usage: python -m lapcam.pipeline.stage_deps STAGE [EXPERIMENT_DIR ...]",
              file=sys.stderr)
        return 2
    from lapcam.pipeline.cli import STAGES
    modules = {name: module for name, module, _ in STAGES}
    if argv[0] not in modules:
        print(f"unknown stage {argv[0]!r}; stages: {', '.join(modules)}", file=sys.stderr)
        return 2
    for path in stage_code_deps(modules[argv[0]], tuple(Path(p) for p in argv[1:])):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
