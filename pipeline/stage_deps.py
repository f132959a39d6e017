"""The code each pipeline stage runs, as the file list of its ``deps`` in ``dvc.yaml``.

DVC reruns a stage when one of its dependencies changes, so a stage must list every source
file whose change can change its outputs: the stage module and, transitively, every
``lapcam.*`` module it imports (at module level or inside a function), the modules that the
stage's experiment files name as ``"module:Class"`` blocks, and the package data those modules
read. The analysis is static (``ast``), so nothing is imported to compute it.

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
# Blocks named in experiment files ("lapcam.pipeline.control.force_control:ForceControlLoop").
_BLOCK_CLASS = re.compile(r"(lapcam\.[A-Za-z_][\w.]*):[A-Za-z_]\w*")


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
            todo += _BLOCK_CLASS.findall(yaml_file.read_text())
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
