"""A user's own creep data at loads unlike the bundled set runs the whole pipeline (README,
"Your own creep data"; docs/failure_modes.md, "Loads the data do not cover").

One temporary repository (pipeline_repo.copy_repo: the stages' sizes shrunk, not their
physics) receives two data sets in turn, the second replacing the first in data/raw/creep/
as a user would, each followed by ``dvc repro``:

1. three loads inside 1-4 N (1, 2 and 4 N): 1 and 4 N from a chain unlike Table I, 2 N the
   bundled tests (so that the FMUs come from the build cache, see DATA_SETS);
2. a single low load (1 N), from the chain unlike Table I: every force the stages need above
   it (the FMUs' nominal load, the set point, the band's upper edge) rests on the rule.

For each: every stage runs and every declared output exists; the forces a stage needs outside
the fitted loads (the band's edges, the set point, the Fig. 4 forces, the FMUs' nominal load)
are exactly those flagged ``tissue_extrapolated`` and named in one WARNING per stage; the
report says which values rest on the rule; nothing of the previous data set's loads is left in
results/. The expected flags are computed here from the loads and params.yaml, independently
of the stages' code. Last, a data set whose fit fails the quality gate stops at the fit.
"""

from __future__ import annotations

import json
import re
import shutil

import pandas as pd
import pytest
import yaml
from lapcam.models.parameters import EXTRAPOLATION_RULE, VoigtChain
from lapcam.pipeline.config import load_section
from lapcam.pipeline.creep.synthetic import (
    CreepDataConfig,
    bundled_creep_frame,
    generate_creep_frame,
    write_raw_folder,
)
from pipeline_repo import DVC, PIPELINE, changed, copy_repo, downstream_of, outs, ran, run

# A tissue unlike Table I: other retardation times (0.04-4 s against Table I's 0.03-10 s),
# stiffer at low load, softening by 20 % per newton.
TAUS_S = (0.04, 0.3, 1.2, 4.0)
STIFFNESS_AT_1N = (3.0e4, 9.0e3, 6.0e3, 1.2e4)

# The 2 N tests of the first set are the bundled set's own (Table I at 2 N): their fit row, and
# so the FMUs, are those `make test` built, which its build cache holds; the other loads come
# from the tissue above. The second set's FMUs take its 1 N row (2 N is outside it) and are
# compiled, so the interaction stage reruns on them.
BUNDLED = 2.0
DATA_SETS = (("three_loads", (1.0, 2.0, 4.0)), ("one_low_load", (1.0,)))


def own_chain(load_N: float) -> VoigtChain:
    soften = 1.0 + 0.2 * (load_N - 1.0)
    return VoigtChain.from_tau([E / soften for E in STIFFNESS_AT_1N], TAUS_S)


def write_data_set(repo, loads, duration_s=10.0) -> None:
    """The user's files for ``loads``, replacing what data/raw/creep held. Each load's tests
    come from their own seed, so a load's tests are the same in every data set that has it."""
    raw = repo / "data" / "raw" / "creep"
    shutil.rmtree(raw, ignore_errors=True)
    raw.mkdir(parents=True)
    for F in loads:
        if F == BUNDLED:
            config = load_section(repo / "params.yaml", "make_creep_data", CreepDataConfig)
            frame = bundled_creep_frame(config)
            write_raw_folder(frame[frame["load_N"] == F], raw)
            continue
        frame = generate_creep_frame({F: own_chain(F)}, seed=int(1000 * F), n_specimens=3,
                                     n_repeats=3, duration_s=duration_s, frame_rate_Hz=150.0,
                                     resolution_mm=0.0254, reading_noise_mm=0.0127,
                                     specimen_compliance_cv=0.1, specimen_tau_cv=0.05,
                                     repeat_amplitude_cv=0.03)
        write_raw_folder(frame, raw)


def outside(forces, loads) -> list[float]:
    return sorted({float(F) for F in forces if not min(loads) <= F <= max(loads)})


def nearest(F, loads) -> float:
    return min(loads) if F < min(loads) else max(loads) if F > max(loads) else F


@pytest.fixture(scope="module")
def own_repo(tmp_path_factory, build_cache, dvc_ready):
    # one estimated patient: the estimation stage only has to run on each data set
    return copy_repo(tmp_path_factory.mktemp("own_data") / "lapcam",
                     small={"estimation": {"cohort_size": 1}})


def _warnings(output: str, module: str) -> list[str]:
    """The rule's WARNING lines of a stage (its logger: lapcam.pipeline.stages.<module>)."""
    return [line for line in output.splitlines()
            if line.startswith(f"WARNING lapcam.pipeline.stages.{module}:")
            and "outside the fitted loads" in line]


def check_data_set(repo, loads, output: str) -> None:
    params = yaml.safe_load((repo / "params.yaml").read_text())
    design, fe, export = params["design"], params["fe"], params["export_fmus"]
    results = repo / "results"

    for name, stage in PIPELINE["stages"].items():
        for out in outs(stage):
            path = repo / out
            assert path.exists() and (path.is_file() or any(path.iterdir())), \
                f"{name}: output {out} missing after a data set at {loads} N"

    # the fit: exactly this data set's loads
    fit = pd.read_csv(results / "fit" / "parameters.csv")
    assert sorted(fit["load_N"].unique()) == list(loads)

    # the FMUs: the nominal load's chain, warned once when outside
    expect = outside([export["nominal_load_N"]], loads)
    assert len(_warnings(output, "export_fmus")) == (1 if expect else 0), output[-3000:]

    # the design: row points of the data's loads, band and set point flagged by the rule
    margins = pd.read_csv(results / "controller" / "margins.csv").set_index("operating_point")
    rows = sorted(p for p in margins.index if p.startswith("row_"))
    assert rows == sorted(f"row_{F:g}N" for F in loads)
    for F in (design["F_min_N"], design["F_max_N"]):
        r = margins.loc[f"band_{F:g}N"]
        assert bool(r["tissue_extrapolated"]) == bool(outside([F], loads)), (F, loads)
        assert r["tissue_from_load_N"] == pytest.approx(nearest(F, loads))
        if outside([F], loads):
            assert EXTRAPOLATION_RULE in r["note"]
    sp = design["set_point_N"]
    assert bool(margins.loc["wall_26mm_default", "tissue_extrapolated"]) == bool(outside([sp], loads))
    doc = json.loads((results / "controller" / "controller.json").read_text())
    design_outside = outside([design["F_min_N"], sp, design["F_max_N"]], loads)
    assert doc["tissue_extrapolation"]["loads_N"] == design_outside
    warned = _warnings(output, "design")
    assert len(warned) == (1 if design_outside else 0), output[-3000:]

    # the FE: Fig. 4 runs flagged where their force is outside; creep rows at the data's loads
    summary = pd.read_csv(results / "fe" / "summary.csv")
    assert sorted(summary[summary["experiment"] == "creep"]["normal_force_N"]) == list(loads)
    ours = summary[summary["experiment"].isin(("linear_speed", "normal_force", "thickness"))]
    for r in ours.itertuples():
        assert bool(r.tissue_extrapolated) == bool(outside([r.normal_force_N], loads)), r
        assert r.tissue_from_load_N == pytest.approx(nearest(r.normal_force_N, loads))
    table1_rows = summary[summary["experiment"].str.endswith("_tau_s")]
    assert not table1_rows["tissue_extrapolated"].any()
    fe_forces = (list(fe["fig4b_forces_N"]) + [fe["fig4a_force_N"], fe["thickness_force_N"],
                                                  5.0])   # 5.0: the verification runs
    assert len(_warnings(output, "fe")) == (1 if outside(fe_forces, loads) else 0)

    # the report names the covered loads and the values that rest on the rule
    page = (repo / "reports" / "index.html").read_text()
    covered = ", ".join(f"{F:g}" for F in loads)
    assert f"The fit covers the loads {covered} N" in page
    if design_outside:
        assert "Design: the tissue at " + ", ".join(f"{F:g}" for F in design_outside) in page
    if outside(fe_forces, loads):
        assert "Runs whose tissue lies outside the fitted loads" in page

    # no stale rows of another data set's loads anywhere in results/
    others = {F for _, ls in DATA_SETS for F in ls} - set(loads)
    stale = [f"row_{F:g}N" for F in others if f"row_{F:g}N" in margins.index]
    stale += [F for F in summary[summary["experiment"] == "creep"]["normal_force_N"]
              if F in others]
    assert not stale, stale


@pytest.mark.slow
def test_own_data_at_other_loads_runs_the_whole_pipeline(own_repo):
    previous_fmus = None
    for name, loads in DATA_SETS:
        write_data_set(own_repo, loads)
        if previous_fmus is not None:     # new raw data: ingest only, nothing upstream
            status = run([DVC, "status"], own_repo).stdout
            assert changed(status) == {"ingest"}, status
        result = run([DVC, "repro"], own_repo)
        output = result.stdout + result.stderr
        stages = ran(result.stdout)
        if previous_fmus is None:
            assert stages == set(PIPELINE["stages"]), (name, sorted(stages), output[-3000:])
        else:
            assert {"ingest", "fit", "fmus", "fe", "design", "report"} <= stages, \
                (name, sorted(stages), output[-3000:])
            assert stages <= downstream_of("ingest"), (name, sorted(stages))
        fmus = {p.name: p.read_bytes() for p in sorted((own_repo / "fmus").glob("*.fmu"))}
        # the interaction stage reads only Tissue.fmu: identical FMUs, no rerun
        assert ("interaction" in stages) == (fmus != previous_fmus), (name, sorted(stages))
        check_data_set(own_repo, loads, output)
        previous_fmus = fmus
    assert run([DVC, "repro"], own_repo).stdout.count("Running stage") == 0


@pytest.mark.slow
def test_own_data_that_fails_the_fit_gate_stops_at_the_fit(own_repo):
    """Bad input is still refused where it must be: tests of 3 s, below fit.min_duration_s,
    stop the pipeline at the fit with its message, and no stage after it runs."""
    raw = own_repo / "data" / "raw" / "creep"
    shutil.rmtree(raw)
    raw.mkdir()
    frame = generate_creep_frame({2.0: own_chain(2.0)}, seed=3, n_specimens=2, n_repeats=2,
                                 duration_s=3.0, frame_rate_Hz=150.0, resolution_mm=0.0254,
                                 reading_noise_mm=0.0127, specimen_compliance_cv=0.1,
                                 specimen_tau_cv=0.05, repeat_amplitude_cv=0.03)
    write_raw_folder(frame, raw)
    failed = run([DVC, "repro"], own_repo, check=False)
    assert failed.returncode != 0
    assert ran(failed.stdout) == {"ingest", "fit"}, failed.stdout[-3000:]
    assert re.search(r"lapcam fit: error: .*2 N.*fit\.min_duration_s", failed.stdout
                     + failed.stderr), (failed.stdout + failed.stderr)[-3000:]
