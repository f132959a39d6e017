"""The DVC pipeline (dvc.yaml): complete deps, and what reruns after which change.

The fast tests read dvc.yaml: every stage lists the code it runs (checked against the static
import analysis of ``lapcam.pipeline.stage_deps``), its params.yaml section and the stage
order. The slow test copies the repository into a temporary git repository, shrinks the
stages' sizes through params.yaml (fewer runs, not other physics) and runs DVC for real:

1. a full ``dvc repro``; a second one is a no-op and says so; an edit of a model's source
   (models/tissue.py) puts the FMU export out of date;
2. a changed controller parameter: ``dvc status`` names design and not fit; a changed scenario
   parameter: the rerun runs the closed loop and the stages downstream of it, nothing upstream;
3. a malformed raw file: ``dvc repro`` stops at ingest with ingest's error and every output
   stays byte-identical;
4. a second full run from nothing in another folder gives the same bytes in every output and
   the same output hashes in dvc.lock (the first run is that of 1.).

"Downstream" is computed from dvc.yaml's deps and outs, independently of DVC. A user's own
data at other loads, and what a new data set reruns: test_own_data.py.
"""

from __future__ import annotations

import ast
import re

import pytest
import yaml
from lapcam.pipeline.cli import STAGES
from lapcam.pipeline.stage_deps import module_file, stage_code_deps
from pipeline_repo import DVC, PIPELINE, ROOT, downstream_of
from pipeline_repo import changed as _changed
from pipeline_repo import copy_repo as _copy_repo
from pipeline_repo import deps as _deps
from pipeline_repo import digest as _digest
from pipeline_repo import lock_outs as _lock_outs
from pipeline_repo import outs as _outs
from pipeline_repo import ran as _ran
from pipeline_repo import run as _run
from pipeline_repo import under as _under

MODULES = {name: module for name, module, _ in STAGES}

def _stage_items():
    return list(PIPELINE["stages"].items())


def _subcommand(cmd: str) -> str:
    words = cmd.split()
    assert words[0] == "lapcam", f"stage command {cmd!r} should call lapcam"
    return words[1]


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

@pytest.fixture(scope="module")
def repo(tmp_path_factory, build_cache, dvc_ready):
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

    # Malformed data: stops at ingest with its error; every output is left as it was.
    before = _digest(repo)
    bundled = sorted((repo / "data/bundled/creep").glob("*.csv"))
    bad = bundled[1].read_text().replace("displacement_mm", "displacment_mm", 1)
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
