"""The `lapcam fe` stage: bad input is one clear error and nothing is written; merging."""

from __future__ import annotations

import csv
from pathlib import Path

import pandas as pd
import pytest
from lapcam.models.errors import DataError, LapcamError, ParameterError
from lapcam.models.fe.config import EXPERIMENT_GROUP, FEConfig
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


# the layer model is not run here (tests/fe/test_fe_layer.py runs it)
SMALL = dict(h_surface_m=0.001, travel_step_m=0.0001, creep_duration_s=5.0, layer_grid="none")


def fitted_file(tmp_path: Path, loads) -> Path:
    """A fit's parameters.csv with 4-element rows at ``loads`` only (a chain unlike Table I)."""
    path = tmp_path / "parameters.csv"
    cols = ["load_N", "n_elements"] + [f"E{i}_N_per_m" for i in range(1, 5)] \
        + [f"eta{i}_Ns_per_m" for i in range(1, 5)]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for k, load in enumerate(loads):
            w.writerow([load, 4, 16000 - 1000 * k, 5000, 4200, 9000, 500, 250, 600, 90000])
    return path


def test_forces_outside_the_fitted_loads_use_the_nearest_row_and_are_flagged(tmp_path, caplog):
    """A fit at 2 and 3 N only: the Fig. 4(b) runs at 1 and 5 N take the 2 N and 3 N rows'
    chains (models.parameters.EXTRAPOLATION_RULE), say so in summary.csv and comparison.csv,
    and the stage warns once naming the forces; a run inside the loads is interpolated."""
    from lapcam.models.parameters import EXTRAPOLATION_RULE, read_fitted_parameters
    fitted = fitted_file(tmp_path, (2.0, 3.0))
    params = params_with(tmp_path, fig4b_forces_N="[1.0, 2.5, 5.0]", **SMALL)
    with caplog.at_level("WARNING"):
        status, out = run_cli(tmp_path, "--fit-table", str(fitted), "--only", "normal_force",
                              params=params)
    assert status == 0
    warnings = [r.getMessage() for r in caplog.records
                if r.levelname == "WARNING" and "outside the fitted loads" in r.getMessage()]
    assert len(warnings) == 1 and "1, 5 N" in warnings[0] and EXTRAPOLATION_RULE in warnings[0]
    summary = pd.read_csv(out / "summary.csv")
    ours = summary[summary["experiment"] == "normal_force"].set_index("normal_force_N")
    assert ours["tissue_extrapolated"].to_dict() == {1.0: True, 2.5: False, 5.0: True}
    assert ours["tissue_from_load_N"].to_dict() == {1.0: 2.0, 2.5: 2.5, 5.0: 3.0}
    # the tau reading runs on Table I, which covers 1-5 N
    assert not summary[summary["experiment"] == "normal_force_tau_s"]["tissue_extrapolated"].any()
    comp = pd.read_csv(out / "comparison.csv")
    flagged = comp[comp["tissue_extrapolated"]]
    assert sorted(flagged["normal_force_N"]) == [1.0, 5.0]
    assert set(flagged["experiment"]) == {"normal_force"}
    # the run at 1 N is the 2 N row's chain: its FE record carries that chain
    import h5py
    chains = read_fitted_parameters(fitted)
    with h5py.File(out / "timeseries.h5") as h5:
        g = h5["normal_force"]["F1N_v50mm_per_s"]
        assert tuple(g.attrs["E_N_per_m"]) == pytest.approx(chains[2.0].stiffness_N_per_m)


def test_creep_group_needs_no_fig4_load(tmp_path):
    """The creep group runs at the fit's own loads: a fit at 1-4 N is not refused for want of
    a 5 N row, and its rows are exactly the fit's loads."""
    fitted = fitted_file(tmp_path, (1.0, 2.5, 4.0))
    status, out = run_cli(tmp_path, "--fit-table", str(fitted), "--only", "creep",
                          params=params_with(tmp_path, **SMALL))
    assert status == 0
    summary = pd.read_csv(out / "summary.csv")
    assert sorted(summary[summary["experiment"] == "creep"]["normal_force_N"]) == [1.0, 2.5, 4.0]
    assert not summary["tissue_extrapolated"].any()


def test_missing_parameters_file(tmp_path, capsys):
    status, out = run_cli(tmp_path, "--fit-table", str(tmp_path / "nope.csv"))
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
             "bed_over_fe_horizontal": b / f, "bed_over_fe_depth": 2.0,
             "tissue_extrapolated": False}
            for v, f, b in ((0.01, 0.9, 0.7), (0.05, 0.8, 1.2), (0.1, 0.7, 1.5))]
    html = _fe_answers(pd.DataFrame(rows))
    assert "falls (0.900, 0.800, 0.700 N" in html and "reproduced." in html
    assert "the bed rises" in html


def test_the_bed_calibration_search_stays_on_the_bed_curves():
    """The stiffness-factor search of calibration.csv is narrowed to the factors at which every
    run's force F / s lies on its bed curve (a stiff tissue's 1 N run at s = 50 fell below the
    curve's smallest force); a search with no such factor is one clear error."""
    import math

    import numpy as np
    from lapcam.models.fe.comparison import search_bounds

    class Curve:
        F_n = np.array([0.01, 10.0])      # forces [N] at the curve's shallowest/deepest depth

    rows = [{"normal_force_N": 1.0, "speed_m_per_s": 0.05}]
    lo, hi = search_bounds({(1.0, 0.05): Curve()}, rows)
    assert math.exp(lo) == pytest.approx(0.2) and math.exp(hi) == pytest.approx(50.0)
    Curve.F_n = np.array([0.05, 2.0])
    lo, hi = search_bounds({(1.0, 0.05): Curve()}, rows)
    assert math.exp(lo) == pytest.approx(0.5) and math.exp(hi) == pytest.approx(20.0)
    # 1 N needs s in [1.67, 2], 5 N needs s in [8.3, 10]: no factor serves both
    Curve.F_n = np.array([0.5, 0.6])
    rows2 = rows + [{"normal_force_N": 5.0, "speed_m_per_s": 0.05}]
    with pytest.raises(ParameterError, match="no stiffness factor"):
        search_bounds({(1.0, 0.05): Curve(), (5.0, 0.05): Curve()}, rows2)
