"""Helpers of the tests that run the DVC pipeline for real in a temporary repository
(test_dvc_pipeline.py, test_own_data.py): a copy of this worktree with the stages' sizes
shrunk, DVC and git run with the venv on PATH, and what a run ran and wrote.

Not a test module: tests/stages/conftest.py puts this folder on ``sys.path``.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
DVC = BIN / "dvc"
PIPELINE = yaml.safe_load((ROOT / "dvc.yaml").read_text())

# Smaller runs for the temporary repository: params.yaml overrides per section. Only sizes
# (how many runs, how long, how fine the FE mesh and steps), never the physics.
# The bundled data and the fit keep their size: the FMUs then come out as those of the
# pipeline that ``make test`` builds first, from its FMU build cache.
SMALL = {
    "design": {"n_grid": 12},
    "estimation": {"cohort_size": 2, "retune_n_grid": 6},
    "fe": {"fig4a_speeds_m_per_s": [0.010, 0.100], "fig4b_forces_N": [1.0, 5.0],
           "thickness_study_m": [0.030], "creep_duration_s": 5.0, "h_surface_m": 0.001,
           "travel_step_m": 0.0001, "hertz_h_surface_m": 0.0004,
           # one short press for the indentation group (the shipped: 5 forces for 20 s)
           "indentation_forces_N": [2.0], "indentation_duration_s": 1.0,
           "indentation_sample_times_s": [1.0],
           # the reduced model beside every FE run is tests/fe/test_fe_layer.py's
           "layer_grid": "none"},
}
# ... and fewer experiment files: the interaction stage runs the first run of Fig. 4(b), the
# closed loop the thickness scenario (closed and open).
KEEP_EXPERIMENTS = {"experiments/interaction": {"normal_force.yaml": 1},
                    "experiments/closed_loop": {"system.yaml": None, "thickness_step.yaml": None}}


def shrink_experiments(repo: Path) -> None:
    for folder, keep in KEEP_EXPERIMENTS.items():
        for path in sorted((repo / folder).glob("*.yaml")):
            if path.name not in keep:
                path.unlink()
            elif keep[path.name] is not None:
                doc = yaml.safe_load(path.read_text())
                doc["runs"] = doc["runs"][:keep[path.name]]
                path.write_text(yaml.safe_dump(doc, sort_keys=False))


def outs(stage: dict) -> list[str]:
    return [o if isinstance(o, str) else next(iter(o)) for o in stage.get("outs", [])]


def deps(stage: dict) -> list[str]:
    return [d if isinstance(d, str) else next(iter(d)) for d in stage.get("deps", [])]


def under(path: str, folder: str) -> bool:
    return path == folder or path.startswith(folder.rstrip("/") + "/")


def downstream_of(name: str) -> set[str]:
    """``name`` and every stage that depends, directly or not, on one of its outputs
    (computed from dvc.yaml's deps and outs, independently of DVC)."""
    found = {name}
    grew = True
    while grew:
        grew = False
        made = [o for s in found for o in outs(PIPELINE["stages"][s])]
        for other, stage in PIPELINE["stages"].items():
            if other not in found and any(under(d, o) or under(o, d)
                                          for d in deps(stage) for o in made):
                found.add(other)
                grew = True
    return found


def changed(status_output: str) -> set[str]:
    """The stages ``dvc status`` names as changed."""
    return set(re.findall(r"^([\w-]+):\s*$", status_output, flags=re.M))


def run(args, cwd, check=True):
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ['PATH']}", DVC_NO_ANALYTICS="1",
               GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@t", GIT_COMMITTER_NAME="t",
               GIT_COMMITTER_EMAIL="t@t")
    proc = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, args))} failed ({proc.returncode}):\n"
                             f"{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return proc


def ran(output: str) -> set[str]:
    """The stages a ``dvc repro`` output says it ran."""
    return set(re.findall(r"Running stage '([\w-]+)'", output))


def digest(repo: Path) -> dict[str, str]:
    """SHA-256 of every file under every stage output."""
    files = {}
    for stage in PIPELINE["stages"].values():
        for out in outs(stage):
            path = repo / out
            for f in ([path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())):
                files[f.relative_to(repo).as_posix()] = hashlib.sha256(f.read_bytes()).hexdigest()
    return files


def lock_outs(repo: Path) -> dict[str, str]:
    """dvc.lock's hash of every stage output: ``{"stage: path": md5}``."""
    lock = yaml.safe_load((repo / "dvc.lock").read_text())
    return {f"{name}: {out['path']}": out.get("md5") or out.get("hash")
            for name, stage in lock["stages"].items() for out in stage.get("outs", [])}


def copy_repo(dest: Path, small: dict | None = None) -> Path:
    """A git repository at ``dest`` with this worktree's files (no dvc.lock), sizes shrunk
    (:data:`SMALL`, then ``small``'s sections on top)."""
    files = run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], ROOT).stdout
    for rel in files.split():
        src = ROOT / rel
        if src.is_file() and not rel.startswith("dvc.lock"):
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    params = yaml.safe_load((dest / "params.yaml").read_text())
    for extra in (SMALL, small or {}):
        for section, values in extra.items():
            params[section].update(values)
    (dest / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    shrink_experiments(dest)
    run(["git", "init", "-q"], dest)
    run(["git", "add", "-A"], dest)
    run(["git", "commit", "-qm", "lapcam copy"], dest)
    return dest
