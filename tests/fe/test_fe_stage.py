"""The `lapcam fe` stage: bad input is one clear error and nothing is written; merging."""

from __future__ import annotations

import csv
from pathlib import Path

import pandas as pd
import pytest
from lapcam.models.errors import DataError, LapcamError, ParameterError
from lapcam.models.fe.config import EXPERIMENT_GROUP, FEConfig
from lapcam.models.fe.experiments import load_chains
from lapcam.pipeline.cli import main
from lapcam.pipeline.stages import fe as stage


def params_with(tmp_path: Path, **fe) -> Path:
    lines = ["fe:"] + [f"  {k}: {v}" for k, v in fe.items()]
    p = tmp_path / "params.yaml"
    p.write_text("\n".join(lines) + "\n")
    return p


def run_cli(tmp_path, *extra, params=None):
    out = tmp_path / "out"
    argv = ["fe", "--out", str(out), "--params", str(params or params_with(tmp_path)),
            *extra]
    return main(argv), out


def test_parameters_file_without_the_needed_load_rows(tmp_path, capsys):
    bad = tmp_path / "parameters.csv"
    cols = ["load_N", "n_elements"] + [f"E{i}_N_per_m" for i in range(1, 5)] \
        + [f"eta{i}_Ns_per_m" for i in range(1, 5)]
    with open(bad, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for load in (2.0, 3.0):             # no rows at 1, 4 or 5 N
            w.writerow([load, 4, 13000, 3900, 3900, 9800, 350, 330, 330, 99900])
    status, out = run_cli(tmp_path, "--parameters", str(bad), "--only", "normal_force")
    err = capsys.readouterr().err
    assert status == 2
    assert str(bad) in err and "1.0" in err and "expected" in err
    assert not out.exists()
    with pytest.raises(DataError):
        load_chains(bad, FEConfig())


def test_missing_parameters_file(tmp_path, capsys):
    status, out = run_cli(tmp_path, "--parameters", str(tmp_path / "nope.csv"))
    assert status == 2 and "nope.csv" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("value", [0.0, -0.001])
def test_non_positive_mesh_size(tmp_path, capsys, value):
    status, out = run_cli(tmp_path, "--only", "thickness",
                          params=params_with(tmp_path, h_surface_m=value))
    err = capsys.readouterr().err
    assert status == 2 and "fe.h_surface_m" in err and "> 0" in err
    assert not out.exists()


def test_zero_speed_for_a_motion_run(tmp_path, capsys):
    status, out = run_cli(tmp_path, "--only", "linear_speed",
                          params=params_with(tmp_path, fig4a_speeds_m_per_s="[0.01, 0.0]"))
    err = capsys.readouterr().err
    assert status == 2 and "fe.fig4a_speeds_m_per_s[1]" in err and "> 0 m/s" in err
    assert not out.exists()
    from lapcam.models.fe.study import CapsuleRun
    from lapcam.models.parameters import chain_for_load, table1
    with pytest.raises(ParameterError, match="speed"):
        CapsuleRun("linear_speed", 5.0, 0.0, chain_for_load(5.0, table1()), "kNs_per_m")


def test_unknown_group_and_key(tmp_path, capsys):
    status, out = run_cli(tmp_path, "--only", "thicknes")
    assert status == 2 and "thickness" in capsys.readouterr().err
    status, out = run_cli(tmp_path, params=params_with(tmp_path, h_surfce_m=0.001))
    assert status == 2 and "h_surfce_m" in capsys.readouterr().err
    assert not out.exists()


def test_merge_keeps_the_other_groups_rows():
    old = [{"experiment": "creep", "x": 1}, {"experiment": "linear_speed", "x": 2},
           {"experiment": "thickness", "x": 3}]
    new = [{"experiment": "linear_speed", "x": 4}, {"experiment": "linear_speed_tau_s",
                                                     "x": 5}]
    group = lambda r: EXPERIMENT_GROUP[r["experiment"]]       # noqa: E731
    merged = stage.merge(old, new, group, ("linear_speed",))
    assert [r["x"] for r in merged] == [1, 4, 5, 3]


def test_errors_are_lapcam_errors():
    assert issubclass(DataError, LapcamError) and issubclass(ParameterError, LapcamError)


def test_report_states_the_answer_from_the_comparison():
    from lapcam.pipeline.stages.report import _fe_answers
    rows = [{"experiment": "linear_speed", "eta_reading": "kNs_per_m", "normal_force_N": 5.0,
             "speed_m_per_s": v, "fe_horizontal_force_N": f, "bed_horizontal_force_N": b,
             "bed_over_fe_horizontal": b / f, "bed_over_fe_depth": 2.0}
            for v, f, b in ((0.01, 0.9, 0.7), (0.05, 0.8, 1.2), (0.1, 0.7, 1.5))]
    html = _fe_answers(pd.DataFrame(rows))
    assert "falls (0.900, 0.800, 0.700 N" in html and "reproduced." in html
    assert "the bed rises" in html
