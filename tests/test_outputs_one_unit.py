"""A stage's output folder as one unit: with the disk full at the n-th file the stage writes, for
every n, one line naming the path, exit status 2, and the folder exactly as the previous run
left it (tests/test_failure_modes.py section 9, for the stages that write several files:
fmus, interaction, fe, closed-loop). Files of earlier runs that a run does not write stay
as they are. Every run is shrunk to seconds (two small FMUs, short experiments, one run
group, a scenario of a tenth of a second)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from lapcam.pipeline import files as files_module
from lapcam.pipeline.cli import main

from tests.closed_loop_scenarios import tiny_scenario
from tests.test_failure_modes import (
    DiskFullAt,
    check_every_position,
    run_with_disk_full_at,
    tree_hashes,
)

ROOT = Path(__file__).resolve().parents[1]


def no_temporary_files(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if ".tmp" in p.name or p.name.endswith(".part")]


# ---- fmus ------------------------------------------------------------------------------------

def _parameters_csv(path: Path, E1: float) -> Path:
    """A fit's parameters.csv with one 4-element row at 2 N (the stage's nominal load)."""
    path.write_text("load_N,n_elements,E1_N_per_m,E2_N_per_m,E3_N_per_m,E4_N_per_m,"
                    "eta1_Ns_per_m,eta2_Ns_per_m,eta3_Ns_per_m,eta4_Ns_per_m\n"
                    f"2.0,4,{E1},5000,4200,9000,500,250,600,90000\n")
    return path


def _two_components(chain, tissue_model="bed"):
    """CreepSpecimen (its bytes follow the chain) and Magnet: the stage's loop on two FMUs that
    compile in a second instead of six that take a minute."""
    from lapcam.fmus import export
    builders = dict(export.COMPONENTS)
    return {name: builders[name](*export.builder_arguments(builders[name], chain))
            for name in ("CreepSpecimen", "Magnet")}


def test_disk_full_during_export_fmus_leaves_the_previous_fmus(tmp_path, monkeypatch, capsys):
    from lapcam.pipeline.stages import export_fmus
    monkeypatch.setattr(export_fmus, "build_components", _two_components)
    out = tmp_path / "fmus"
    out.mkdir()
    (out / "Tissue.fmu").write_bytes(b"an FMU this run does not write")
    argv = ["fmus", "--out", str(out), "--params", str(ROOT / "params.yaml"),
            "--fit-table"]
    n = check_every_position(monkeypatch, capsys, out,
                             argv + [str(_parameters_csv(tmp_path / "a.csv", 16000))],
                             argv + [str(_parameters_csv(tmp_path / "b.csv", 12000))],
                             "fmus")
    assert n == 2                       # CreepSpecimen.fmu and Magnet.fmu
    assert (out / "Tissue.fmu").read_bytes() == b"an FMU this run does not write"
    assert not no_temporary_files(out)


# ---- interaction -------------------------------------------------------------------------------

def _experiment(folder: Path, motion_s: float) -> list[str]:
    """A small linear-motion experiment: four output files."""
    folder.mkdir()
    (folder / "small.yaml").write_text(f"""experiment: small
motion: linear
indentation_s: 0.1
output_interval_s: 0.02
runs:
  - {{normal_force_N: 1.0, speed_m_per_s: 0.1, motion_s: {motion_s}}}
""")
    return [str(folder / "small.yaml")]


def _simulated_once(monkeypatch):
    """The stage's simulate_all, computed once per set of runs and without the progress bar
    (whose lines on stderr are not the error line): the runs are real, the repeated stage runs
    only rewrite them, which is what is under test."""
    from lapcam.pipeline.stages import interaction
    real, seen = interaction.simulate_all, {}

    def once(runs, backend, fmus_dir, *args):
        key = (repr(runs), backend)
        if key not in seen:
            seen[key] = real(runs, backend, fmus_dir, *args, progress=False)
        return seen[key]
    monkeypatch.setattr(interaction, "simulate_all", once)


def test_disk_full_during_interaction_leaves_the_previous_outputs(tmp_path, monkeypatch, capsys):
    _simulated_once(monkeypatch)
    out = tmp_path / "out"
    out.mkdir()
    (out / "other_experiment.png").write_bytes(b"a figure this run does not write")
    argv = ["interaction", "--out", str(out), "--backend", "native", "--workers", "1",
            "--params", str(ROOT / "params.yaml"), "--experiments"]
    n = check_every_position(monkeypatch, capsys, out,
                             argv + _experiment(tmp_path / "first", 0.1),
                             argv + _experiment(tmp_path / "second", 0.15), "interaction")
    assert n == 4       # summary.csv, steady_check.csv, timeseries.h5, small.png
    assert (out / "other_experiment.png").read_bytes() == b"a figure this run does not write"


def test_interaction_keeps_the_rig_fmu_it_exported_with_its_unit(tmp_path, monkeypatch, capsys,
                                                                 tissue_fmu):
    """Without Rig.fmu in --fmus the stage exports one for its runs: into a temporary folder
    (the runs need it before the outputs land), then into --out/fmus with the rest. A full disk
    at that last file leaves no Rig.fmu, no link and no other new file; the temporary folder is
    gone either way."""
    fmus = tmp_path / "fmus"
    fmus.mkdir()
    (fmus / "Tissue.fmu").symlink_to(tissue_fmu)
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    folder = tmp_path / "exp"
    folder.mkdir()
    (folder / "small.yaml").write_text("""experiment: small
motion: linear
indentation_s: 0.05
output_interval_s: 0.01
runs:
  - {normal_force_N: 2.0, speed_m_per_s: 0.05, motion_s: 0.05}
""")
    out = tmp_path / "out"
    argv = ["interaction", "--out", str(out), "--fmus", str(fmus), "--workers", "1",
            "--params", str(ROOT / "params.yaml"), "--experiments", str(folder / "small.yaml")]
    # summary, steady_check, timeseries, small.png, fmus/Rig.fmu, fmus/Tissue.fmu: the last fails
    status, fake = run_with_disk_full_at(monkeypatch, 6, argv)
    err = capsys.readouterr().err
    assert status == 2 and fake.calls == 6, err
    assert "No space left on device" in err and str(out / "fmus" / "Tissue.fmu") in err, err
    assert [p for p in out.rglob("*") if not p.is_dir()] == [], "nothing of the unit landed"
    assert list(scratch.iterdir()) == []
    assert main(argv) == 0
    assert sorted(p.name for p in out.rglob("*")) == [
        "Rig.fmu", "Tissue.fmu", "fmus", "small.png", "steady_check.csv", "summary.csv",
        "timeseries.h5"]
    link = out / "fmus" / "Tissue.fmu"
    assert link.is_symlink() and not os.path.isabs(os.readlink(link))
    assert link.resolve() == tissue_fmu.resolve()
    assert list(scratch.iterdir()) == []


# ---- fe ----------------------------------------------------------------------------------------

def _fe_params(path: Path, creep_duration_s: float) -> Path:
    # the creep group, coarse and short, without the layer model (tests/fe/test_fe_stage.py)
    path.write_text("fe:\n  h_surface_m: 0.001\n  travel_step_m: 0.0001\n"
                    f"  creep_duration_s: {creep_duration_s}\n  layer_grid: none\n")
    return path


def _creep_once(monkeypatch):
    """The stage's creep group computed once per configuration: the runs are real, the repeated
    stage runs only rewrite them, which is what is under test."""
    from lapcam.pipeline.stages import fe
    real, seen = fe.creep_group, {}

    def once(config, chains):
        key = repr(config)
        if key not in seen:
            seen[key] = real(config, chains)
        return seen[key]
    monkeypatch.setattr(fe, "creep_group", once)


def test_disk_full_during_fe_leaves_the_previous_outputs(tmp_path, monkeypatch, capsys):
    """`lapcam fe --only creep`: the csv files, timeseries.h5 and the figures, which read the
    merged timeseries.h5 back before it is in place."""
    _creep_once(monkeypatch)
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("a file this run does not write\n")
    argv = ["fe", "--out", str(out), "--only", "creep", "--interaction",
            str(tmp_path / "no_rig_summary.csv"), "--params"]
    n = check_every_position(monkeypatch, capsys, out,
                             argv + [str(_fe_params(tmp_path / "a.yaml", 2.0))],
                             argv + [str(_fe_params(tmp_path / "b.yaml", 3.0))], "fe")
    names = sorted(p.name for p in out.iterdir())
    assert n == len(names) - 1, names                     # every file but notes.txt
    assert {"summary.csv", "verification.csv", "timeseries.h5", "creep.png"} <= set(names)
    assert (out / "notes.txt").read_text() == "a file this run does not write\n"


# ---- closed-loop -------------------------------------------------------------------------------

def _scenario(path: Path, H_after_m: float) -> Path:
    """A closed-loop scenario on Plant.fmu of a tenth of a second: the wall ramps from 26 mm to
    ``H_after_m`` over 0.02-0.1 s."""
    return tiny_scenario(path, H_after_m, ramp_s=(0.02, 0.1), stop_time_s=0.1)


def test_disk_full_during_closed_loop_leaves_the_previous_outputs(tmp_path, monkeypatch, capsys,
                                                                  plant_fmu):
    """One scenario, both modes, in this process (--workers 1: the full disk is injected here):
    two traces, summary.csv, summary.json and the figure; another scenario's files of an
    earlier run stay."""
    first, second = tmp_path / "first", tmp_path / "second"
    first.mkdir()
    second.mkdir()
    _scenario(first / "wall.yaml", 0.022)
    _scenario(second / "wall.yaml", 0.030)
    out = tmp_path / "out"
    out.mkdir()
    (out / "other_closed.h5").write_bytes(b"a trace this run does not write")
    argv = ["closed-loop", "--out", str(out), "--workers", "1", "--params",
            str(ROOT / "params.yaml"), "--scenarios"]
    n = check_every_position(monkeypatch, capsys, out, argv + [str(first)],
                             argv + [str(second)], "closed-loop")
    assert n == 5       # wall_closed.h5, wall_open.h5, summary.csv, summary.json, wall.png
    assert (out / "other_closed.h5").read_bytes() == b"a trace this run does not write"


def test_an_interrupted_closed_loop_keeps_the_finished_runs_as_one_unit(tmp_path, monkeypatch,
                                                                        capsys, plant_fmu):
    """Ctrl-C after the first of two runs: that run's trace and a summary of it land together
    (what ran is kept), no figure and no other file; a full disk while they are written leaves
    the folder as it was and the interrupt is still what the command reports."""
    from lapcam.pipeline.stages import closed_loop
    scenarios = tmp_path / "scenarios"
    scenarios.mkdir()
    _scenario(scenarios / "wall.yaml", 0.022)
    real = closed_loop.run_scenario
    calls = []

    def interrupted_second(path, mode, *args, **kwargs):
        calls.append(mode)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(path, mode, *args, **kwargs)
    monkeypatch.setattr(closed_loop, "run_scenario", interrupted_second)
    out = tmp_path / "out"
    argv = ["closed-loop", "--out", str(out), "--workers", "1", "--params",
            str(ROOT / "params.yaml"), "--scenarios", str(scenarios)]
    status, fake = run_with_disk_full_at(monkeypatch, 2, argv)   # the summary after the trace
    err = capsys.readouterr().err
    assert status == 130 and "interrupted (Ctrl-C)" in err, err
    assert fake.calls == 2 and list(out.iterdir()) == []
    calls.clear()
    assert main(argv) == 130
    assert sorted(p.name for p in out.iterdir()) == sorted([
        f"wall_{calls[0]}.h5", "summary.csv", "summary.json"])
    lines = (out / "summary.csv").read_text().splitlines()
    assert len(lines) == 2 and lines[1].startswith(f"wall,{calls[0]},")
