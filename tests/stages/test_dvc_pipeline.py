"""The DVC pipeline (dvc.yaml): complete deps, and what reruns after which change.

The fast tests read dvc.yaml: every stage lists the code it runs (checked against the static
import analysis of ``lapcam.pipeline.stage_deps``), its params.yaml section and the stage
order. The slow test copies the repository into a temporary git repository, shrinks the
stages' sizes through params.yaml (fewer runs, not other physics) and runs DVC for real:

1. a full ``dvc repro``; a second one is a no-op and says so; an edit of a model's source
   (models/tissue.py) puts the FMU export out of date;
2. a changed controller parameter: ``dvc status`` names design and not fit; a changed scenario
   parameter: the rerun runs the closed loop and the stages downstream of it, nothing upstream;
3. a new raw data file: ``dvc status`` names ingest only (not the bundled-data stage); the rerun
   runs ingest and every stage downstream of it;
4. a malformed raw file: ``dvc repro`` stops at ingest with ingest's error and every output
   stays byte-identical;
5. a second full run from nothing in another folder gives the same bytes in every output and
   the same output hashes in dvc.lock (the first run is that of 1.).

"Downstream" is computed here from dvc.yaml's deps and outs, independently of DVC.
"""

from __future__ import annotations

import ast
import hashlib
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from lapcam.pipeline.cli import STAGES
from lapcam.pipeline.stage_deps import module_file, stage_code_deps

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
DVC = BIN / "dvc"
PIPELINE = yaml.safe_load((ROOT / "dvc.yaml").read_text())
MODULES = {name: module for name, module, _ in STAGES}

# Smaller runs for the temporary repository: params.yaml overrides per section. Only sizes
# (how many runs, how long, how fine the FE mesh and steps), never the physics.
# The bundled data and the fit keep their size: the FMUs then come out as those of the
# pipeline that ``make test`` builds first, from its FMU build cache.
SMALL = {
    "design": {"n_grid": 12},
    "estimation": {"cohort_size": 2, "retune_n_grid": 6},
    "fe": {"fig4a_speeds_m_per_s": [0.010, 0.100], "fig4b_forces_N": [1.0, 5.0],
           "thickness_study_m": [0.030], "creep_duration_s": 5.0, "h_surface_m": 0.001,
           "travel_step_m": 0.0001, "hertz_h_surface_m": 0.0004},
}
# ... and fewer experiment files: the interaction stage runs the first run of Fig. 4(b), the
# closed loop the thickness scenario (closed and open).
KEEP_EXPERIMENTS = {"experiments/interaction": {"normal_force.yaml": 1},
                    "experiments/closed_loop": {"system.yaml": None, "thickness_step.yaml": None}}


def _shrink_experiments(repo: Path) -> None:
    for folder, keep in KEEP_EXPERIMENTS.items():
        for path in sorted((repo / folder).glob("*.yaml")):
            if path.name not in keep:
                path.unlink()
            elif keep[path.name] is not None:
                doc = yaml.safe_load(path.read_text())
                doc["runs"] = doc["runs"][:keep[path.name]]
                path.write_text(yaml.safe_dump(doc, sort_keys=False))


def _stage_items():
    return list(PIPELINE["stages"].items())


def _subcommand(cmd: str) -> str:
    words = cmd.split()
    assert words[0] == "lapcam", f"stage command {cmd!r} should call lapcam"
    return words[1]


def _deps(stage: dict) -> list[str]:
    return [d if isinstance(d, str) else next(iter(d)) for d in stage.get("deps", [])]


def _outs(stage: dict) -> list[str]:
    return [o if isinstance(o, str) else next(iter(o)) for o in stage.get("outs", [])]


def _under(path: str, folder: str) -> bool:
    return path == folder or path.startswith(folder.rstrip("/") + "/")


def downstream_of(name: str) -> set[str]:
    """``name`` and every stage that depends, directly or not, on one of its outputs."""
    found = {name}
    changed = True
    while changed:
        changed = False
        outs = [o for s in found for o in _outs(PIPELINE["stages"][s])]
        for other, stage in _stage_items():
            if other not in found and any(_under(d, o) or _under(o, d)
                                          for d in _deps(stage) for o in outs):
                found.add(other)
                changed = True
    return found


@pytest.mark.parametrize("name,stage", _stage_items(), ids=[n for n, _ in _stage_items()])
def test_stage_lists_the_code_it_runs(name, stage):
    module = MODULES[_subcommand(stage["cmd"])]
    deps = _deps(stage)
    experiment_dirs = tuple(ROOT / d for d in deps if d.startswith("experiments/"))
    missing = sorted(set(stage_code_deps(module, experiment_dirs)) - set(deps))
    assert not missing, f"dvc.yaml stage {name!r} misses deps on the code it runs: {missing}"
    for d in deps:
        assert (ROOT / d).exists() or any(_under(d, o) for s in PIPELINE["stages"].values()
                                          for o in _outs(s)), f"{name}: dep {d} does not exist"


def test_every_params_section_belongs_to_a_stage():
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    tracked = {p.split(".")[0] for stage in PIPELINE["stages"].values()
               for p in stage.get("params", [])}
    # sections of commands outside dvc.yaml (run by hand or by their own make targets)
    by_hand = {"sweep"}
    assert set(params) - tracked - by_hand == set(), "params.yaml sections no stage tracks"
    assert tracked <= set(params), "dvc.yaml tracks sections params.yaml does not have"


_LOAD_SECTION = re.compile(r'load_section\([^,]+,\s*"(\w+)"')


def _sections_read(stage_module: str) -> set[str]:
    """The params.yaml sections a stage reads: its module's ``load_section(..., "name")`` calls
    and those of the ``Config.from_params`` constructors it calls (a config that combines
    sections, as the closed loop's band comes from the design's)."""
    text = module_file(stage_module).read_text()
    sections = set(_LOAD_SECTION.findall(text))
    for cls in set(re.findall(r"(\w+)\.from_params\(", text)):
        for path in stage_code_deps(stage_module):
            tree = ast.parse((ROOT / path).read_text()) if path.endswith(".py") else None
            for node in ast.walk(tree) if tree else ():
                if isinstance(node, ast.ClassDef) and node.name == cls:
                    for fn in node.body:
                        if isinstance(fn, ast.FunctionDef) and fn.name == "from_params":
                            sections |= set(_LOAD_SECTION.findall(ast.unparse(fn).replace("'", '"')))
    return sections


def test_stage_modules_read_their_own_section():
    """A stage that reads a params.yaml section must track it (a tunable change must rerun it)."""
    for name, stage in _stage_items():
        sections = _sections_read(MODULES[_subcommand(stage["cmd"])])
        tracked = {p.split(".")[0] for p in stage.get("params", [])}
        assert sections <= tracked, \
            f"stage {name!r} reads params sections {sorted(sections)} but tracks {stage.get('params')}"


def test_the_section_finder_follows_from_params():
    assert _sections_read("lapcam.pipeline.stages.closed_loop") == {"closed_loop", "design"}


def test_downstream_analysis_on_known_edges():
    """The helper itself: the fit feeds the FMUs, the FMUs feed interaction; nothing feeds data."""
    assert {"ingest", "fit", "fmus"} <= downstream_of("ingest")
    assert "bundled_data" not in downstream_of("ingest")
    assert "fit" not in downstream_of("design")


# --------------------------------------------------------------------------- the real DVC run

def _run(args, cwd, check=True):
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ['PATH']}", DVC_NO_ANALYTICS="1",
               GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@t", GIT_COMMITTER_NAME="t",
               GIT_COMMITTER_EMAIL="t@t")
    proc = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, args))} failed ({proc.returncode}):\n"
                             f"{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return proc


def _ran(output: str) -> set[str]:
    return set(re.findall(r"Running stage '([\w-]+)'", output))


def _changed(status_output: str) -> set[str]:
    return set(re.findall(r"^([\w-]+):\s*$", status_output, flags=re.M))


def _digest(repo: Path) -> dict[str, str]:
    """SHA-256 of every file under every stage output."""
    files = {}
    for stage in PIPELINE["stages"].values():
        for out in _outs(stage):
            path = repo / out
            for f in ([path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())):
                files[f.relative_to(repo).as_posix()] = hashlib.sha256(f.read_bytes()).hexdigest()
    return files


def _lock_outs(repo: Path) -> dict[str, str]:
    """dvc.lock's hash of every stage output: ``{"stage: path": md5}``."""
    lock = yaml.safe_load((repo / "dvc.lock").read_text())
    return {f"{name}: {out['path']}": out.get("md5") or out.get("hash")
            for name, stage in lock["stages"].items() for out in stage.get("outs", [])}


def _copy_repo(dest: Path) -> Path:
    """A git repository at ``dest`` with this worktree's files (no dvc.lock), sizes shrunk."""
    files = _run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], ROOT).stdout
    for rel in files.split():
        src = ROOT / rel
        if src.is_file() and not rel.startswith("dvc.lock"):
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    params = yaml.safe_load((dest / "params.yaml").read_text())
    for section, values in SMALL.items():
        params[section].update(values)
    (dest / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    _shrink_experiments(dest)
    _run(["git", "init", "-q"], dest)
    _run(["git", "add", "-A"], dest)
    _run(["git", "commit", "-qm", "lapcam copy"], dest)
    return dest


@pytest.fixture(scope="module")
def build_cache(tmp_path_factory):
    """One FMU build cache (fmus/build_cache.py) for every DVC run of this module: make's
    (``make test`` builds the pipeline's FMUs first, from the same data and fit, so the first
    run's export finds them there), else a new one. The reruns and the second run from nothing
    export FMUs whose code was compiled and validated before: what the runs compare is
    everything lapcam writes; gcc's own determinism for the same source and flags is not this
    test's subject."""
    folder = os.environ.get("LAPCAM_BUILD_CACHE") or str(tmp_path_factory.mktemp("build_cache"))
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("LAPCAM_BUILD_CACHE", folder)
        yield


@pytest.fixture(scope="module")
def repo(tmp_path_factory, build_cache):
    if not DVC.exists():
        pytest.skip(f"dvc not installed in {BIN} (make venv installs it)")
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    return _copy_repo(tmp_path_factory.mktemp("pipeline") / "lapcam")


@pytest.fixture(scope="module")
def first_run(repo):
    """The full ``dvc repro`` of ``repo`` from nothing: (its output, the SHA-256 of every file
    under every stage output, dvc.lock's output hashes), taken before any test edits ``repo``."""
    full = _run([DVC, "repro"], repo)
    return full, _digest(repo), _lock_outs(repo)


@pytest.mark.slow
def test_pipeline_reruns_only_what_changed(repo, first_run):
    everything = set(PIPELINE["stages"])
    full = first_run[0]
    assert _ran(full.stdout) == everything, full.stdout[-3000:]
    again = _run([DVC, "repro"], repo)
    assert _ran(again.stdout) == set() and "up to date" in again.stdout, again.stdout

    # A model's source: the FMUs are built from it, so the fmus stage is out of date (the
    # export imports every model builder statically; a missed dep would keep old FMUs).
    tissue = repo / "models" / "tissue.py"
    original = tissue.read_text()
    tissue.write_text(original + "\n# an edit of the tissue model\n")
    status = _run([DVC, "status"], repo).stdout
    assert {"fmus", "interaction"} <= _changed(status), status
    tissue.write_text(original)
    assert _changed(_run([DVC, "status"], repo).stdout) == set()

    # A controller parameter: dvc status names design (and estimation: it retunes with the
    # design section), never the fit. The change is taken back before the rerun, which makes a
    # scenario parameter instead: the closed loop and the report run, nothing upstream (the
    # design stage itself reruns in the new-data step below).
    params = yaml.safe_load((repo / "params.yaml").read_text())
    original_params = (repo / "params.yaml").read_text()
    params["design"]["phase_margin_spec_deg"] = params["design"]["phase_margin_spec_deg"] + 1.0
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    changed = _changed(_run([DVC, "status"], repo).stdout)
    assert "design" in changed and changed <= downstream_of("design"), changed
    assert not changed & {"bundled_data", "ingest", "fit", "fmus"}
    params = yaml.safe_load(original_params)
    params["closed_loop"]["settling_tolerance_N"] = 2 * params["closed_loop"]["settling_tolerance_N"]
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    assert _changed(_run([DVC, "status"], repo).stdout) == {"closed_loop"}
    rerun = _run([DVC, "repro"], repo)
    ran = _ran(rerun.stdout)
    assert "closed_loop" in ran and ran <= downstream_of("closed_loop"), rerun.stdout[-3000:]

    # New raw data (the user's own set: the bundled tests minus one specimen's at the first
    # load, 0.5 N): ingest and what follows, nothing upstream. The outputs are functions of
    # their inputs, so a stage whose inputs come out byte-identical does not rerun: the fit's
    # 2 N row (the FMUs' tissue) is unchanged, the rebuilt FMUs are identical, and the
    # interaction stage (Tissue.fmu and its experiments only) is skipped.
    bundled = sorted((repo / "data/bundled/creep").glob("*.csv"))
    for path in bundled[1:]:
        shutil.copy2(path, repo / "data/raw/creep" / path.name)
    status = _run([DVC, "status"], repo).stdout
    assert _changed(status) == {"ingest"}, status
    rerun = _run([DVC, "repro"], repo)
    ran = _ran(rerun.stdout)
    assert {"ingest", "fit", "fmus", "design", "fe", "report"} <= ran, rerun.stdout[-3000:]
    assert ran <= downstream_of("ingest") and "interaction" not in ran, rerun.stdout[-3000:]
    assert _run([DVC, "repro"], repo).stdout.count("Running stage") == 0

    # Malformed data: stops at ingest with its error; every output is left as it was.
    before = _digest(repo)
    bad = bundled[1].read_text().replace("displacement_mm",
                                                                       "displacment_mm", 1)
    (repo / "data/raw/creep" / "bad.csv").write_text(bad)
    failed = _run([DVC, "repro"], repo, check=False)
    assert failed.returncode != 0
    text = failed.stdout + failed.stderr
    assert "lapcam ingest: error: data/raw/creep/bad.csv, row 1, column 'displacment_mm'" in text, text
    assert _ran(failed.stdout) == {"ingest"}
    assert _digest(repo) == before


@pytest.mark.slow
def test_pipeline_outputs_are_reproducible(first_run, tmp_path_factory):
    """Two runs from nothing in two folders give the same bytes: every file under every
    stage output and every output hash in dvc.lock (no times, dates, host paths or random
    tokens in a tracked output; timings go to results/timings/, which no stage declares)."""
    _, digest_one, lock_one = first_run
    second = _copy_repo(tmp_path_factory.mktemp("pipeline_again") / "lapcam")
    _run([DVC, "repro"], second)
    digest_two, lock_two = _digest(second), _lock_outs(second)
    differ = sorted(f for f in set(digest_one) | set(digest_two)
                    if digest_one.get(f) != digest_two.get(f))
    assert not differ, "outputs that differ between two runs from nothing: " + ", ".join(differ)
    differ = sorted(k for k in set(lock_one) | set(lock_two) if lock_one.get(k) != lock_two.get(k))
    assert not differ, "dvc.lock output hashes that differ: " + ", ".join(differ)
    assert (second / "results" / "timings" / "fit.json").is_file()


def test_metrics_json_is_what_dvc_reads(tmp_path):
    """Nested by the key columns; inf (never settles) becomes null, which DVC's JSON parser takes."""
    import json
    import math

    from lapcam.pipeline.files import write_metrics_json
    rows = [{"scenario": "a", "mode": "closed", "max_Fc_N": 2.5, "settling_s": 0.4, "fall": False},
            {"scenario": "a", "mode": "open", "max_Fc_N": 6.1, "settling_s": math.inf, "fall": True}]
    path = tmp_path / "summary.json"
    write_metrics_json(path, rows, ["scenario", "mode"], ["max_Fc_N", "settling_s", "fall"])
    doc = json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON {c}"))
    assert doc == {"a": {"closed": {"max_Fc_N": 2.5, "settling_s": 0.4, "fall": False},
                         "open": {"max_Fc_N": 6.1, "settling_s": None, "fall": True}}}
