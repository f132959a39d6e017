"""The layer model (models/tissue_layer.py) in the `lapcam fe` stage: comparison.csv's model
columns, the indentation group against an independent reference, bad input.

Reduced-size stage runs (module fixture): Fig. 4(b) at 2 N only, the wall-thickness run on
30 mm, the press at rest at 1 N for 5 s; the FE's mesh and travel step twice the shipped, 12 mm
of travel; the layer model in the test's process (``layer_workers: 0``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from lapcam.models.fe.comparison import COMPARISON_COLUMNS
from lapcam.models.fe.config import FEConfig
from lapcam.pipeline.cli import main

REDUCED = dict(h_surface_m=0.0005, travel_step_m=0.00005, travel_m=0.012,
               fig4b_forces_N="[2.0]", thickness_study_m="[0.030]",
               indentation_forces_N="[1.0]", indentation_duration_s=5.0,
               indentation_sample_times_s="[1.0, 5.0]", layer_workers=0)

MODEL_COLUMNS = ("model_depth_mm", "model_horizontal_force_N", "model_over_fe_depth",
                 "model_over_fe_horizontal")
HORIZONTAL = ("model_horizontal_force_N", "model_over_fe_horizontal", "fe_horizontal_force_N",
              "bed_horizontal_force_N")


def params_file(folder: Path, **fe) -> Path:
    p = folder / "params.yaml"
    def text(v):       # YAML reads 5e-05 as a string: positional notation
        return np.format_float_positional(v) if isinstance(v, float) else v
    p.write_text("fe:\n" + "".join(f"  {k}: {text(v)}\n" for k, v in fe.items()))
    return p


def fe_cli(out: Path, params: Path, *only) -> int:
    return main(["fe", "--out", str(out), "--params", str(params), "--interaction",
                 str(out.parent / "no_interaction.csv"), "--only", *only])


@pytest.fixture(scope="module")
def reduced_run(tmp_path_factory):
    """The indentation group, then the capsule groups into the same folder: the second run
    keeps the first's indentation rows (indentation.csv) and comparison.csv is rebuilt from
    both, so the tests below also check the merge of the groups' layer-model rows."""
    folder = tmp_path_factory.mktemp("fe_layer")
    params = params_file(folder, **REDUCED)
    out = folder / "out"
    assert fe_cli(out, params, "indentation") == 0
    assert fe_cli(out, params, "normal_force", "thickness") == 0
    return out, params


def test_every_comparison_row_has_the_layer_columns(reduced_run):
    """Fig. 4(b) under both readings, the thickness run and the indentation run at each sample
    time are rows; every row has the layer model's depth, and the capsule runs its horizontal
    force; indentation rows carry their time and no horizontal force."""
    out, _ = reduced_run
    comp = pd.read_csv(out / "comparison.csv")
    assert list(comp.columns) == list(COMPARISON_COLUMNS)
    assert sorted(comp["experiment"]) == ["indentation", "indentation", "normal_force",
                                          "normal_force_tau_s", "thickness"]
    assert comp["model_depth_mm"].notna().all() and comp["model_over_fe_depth"].notna().all()
    rest = comp[comp["experiment"] == "indentation"]
    moving = comp[comp["experiment"] != "indentation"]
    assert sorted(rest["time_s"]) == [1.0, 5.0] and moving["time_s"].isna().all()
    assert rest[list(HORIZONTAL)].isna().all().all()
    assert moving[list(MODEL_COLUMNS)].notna().all().all()
    # the ratios are the columns they say (model / FE)
    np.testing.assert_allclose(comp["model_over_fe_depth"],
                               comp["model_depth_mm"] / comp["fe_depth_mm"], rtol=1e-8)
    ind = pd.read_csv(out / "indentation.csv")
    assert len(ind) > 100 and (ind["time_s"] > 0).all()
    assert ind["time_s"].max() == pytest.approx(5.0)
    assert (out / "indentation.png").read_bytes().startswith(b"\x89PNG")


def test_layer_model_within_ten_percent_of_the_fe(reduced_run):
    """The project's reading: depth and horizontal force of the layer model within 0.90-1.10
    of the FE's on every row (the benchmark on the shipped FE: 0.935-1.006 on the Plant's
    grid; this run's coarser FE mesh and step are within 0.4 % of the shipped at 2 N)."""
    out, _ = reduced_run
    comp = pd.read_csv(out / "comparison.csv")
    ours = comp[comp["eta_reading"] == "kNs_per_m"]
    assert len(ours) == 4
    for col in ("model_over_fe_depth", "model_over_fe_horizontal"):
        values = ours[col].dropna()
        assert len(values) and values.between(0.90, 1.10).all(), (col, values.tolist())


def test_indentation_depth_against_the_correspondence_principle(reduced_run):
    """The FE's depth pressed at rest against an independent reference: with one Poisson's
    ratio for every element and a contact that only grows, the viscoelastic contact at time t
    is the elastic one with the modulus 1 / D(t) (Lee and Radok 1960; D the uniaxial creep
    compliance of docs/models.md 2.7). Reference: the FE's frictionless contact solver in one
    elastic solve at that modulus, no time stepping and no history. Within 1 % at 1 and 5 s
    (measured -0.02 % at 1 N on the shipped mesh, -0.3 % at 6 N where friction acts); the
    stage's rows are FE samples interpolated to the sample times."""
    from lapcam.models.fe.contact import ContactState, solve_step
    from lapcam.models.fe.material import ContinuumChain
    from lapcam.models.fe.study import KernelCache
    from lapcam.models.parameters import chain_for_load, table1
    out, _ = reduced_run
    config = FEConfig(h_surface_m=REDUCED["h_surface_m"],
                      travel_step_m=REDUCED["travel_step_m"])
    comp = pd.read_csv(out / "comparison.csv")
    rest = comp[comp["experiment"] == "indentation"]
    F = 1.0
    mat = ContinuumChain.from_specimen(chain_for_load(F, table1("kNs_per_m")),
                                       config.specimen_height_m, config.nu)
    kernel = KernelCache().get(config.thickness_m, config.discretisation(), config.nu,
                               0.05, 0.025)
    n = 2 * int(0.008 / kernel.spacing_m / 2)
    nodes = np.arange(-n, n + 1) + n
    xs = (nodes - n) * kernel.spacing_m
    G1 = kernel.matrix(nodes, nodes)
    for t in (1.0, 5.0):
        res = solve_step(x_ref=xs, nodes=nodes, base=np.zeros((len(nodes), 2)),
                         G=G1 * float(mat.creep_compliance(t)),
                         prev_positions=np.stack([xs, np.zeros(len(nodes))], axis=1), X=0.0,
                         X_prev=0.0, delta_prev=0.0, delta_guess=1e-4, P=F / config.length_m,
                         r=config.radius_m, mu_s=0.0, mu_d=0.0, state=ContactState(),
                         gap_tol_m=1e-10)
        fe_mm = float(rest[rest["time_s"] == t]["fe_depth_mm"].iloc[0])
        assert fe_mm == pytest.approx(1e3 * res.delta_m, rel=0.01), t
    # the bed at rest is its quasi-static creep: deeper than the continuum (the specimen
    # column's stiffness under every point; the sliding runs' bed is 2.3-5 times deeper)
    assert (rest["bed_over_fe_depth"] > 2).all()


def test_report_shows_the_layer_table_and_the_indentation(reduced_run):
    """The report's FE section: every FE run with the bed's and the layer model's ratios, the
    layer's ratio range of the project's reading as computed here from comparison.csv, and the
    indentation figure and CSV embedded."""
    from types import SimpleNamespace

    from lapcam.pipeline.stages.report import section_fe
    out, _ = reduced_run
    comp = pd.read_csv(out / "comparison.csv")
    ours = comp[comp["eta_reading"] == "kNs_per_m"]["model_over_fe_depth"]
    html = section_fe(SimpleNamespace(fe=out))
    assert "The FE against the bed and the layer model" in html
    assert f"depth {ours.min():.3f}-{ours.max():.3f}" in html
    assert html.count("<td>indentation</td>") == 2 and html.count("<td>thickness</td>") == 1
    assert 'download="indentation.csv" href="data:text/csv;base64,' in html
    assert "indentation.png" in html


@pytest.mark.parametrize("fe, key, words", [
    (dict(indentation_forces_N="[1.0, 0.0]"), "fe.indentation_forces_N[1]", "> 0 N"),
    (dict(indentation_forces_N="[-2.0]"), "fe.indentation_forces_N[0]", "> 0 N"),
    (dict(indentation_duration_s=4.0), "fe.indentation_duration_s", "shorter than"),
    (dict(layer_grid="fine"), "fe.layer_grid", "plant"),
])
def test_bad_indentation_input_is_one_clear_line(tmp_path, capsys, fe, key, words):
    out = tmp_path / "out"
    status = fe_cli(out, params_file(tmp_path, **fe), "indentation")
    err = capsys.readouterr().err.strip()
    assert status == 2 and key in err and words in err
    assert len(err.splitlines()) == 1, err
    assert not out.exists()


def test_indentation_sample_times_are_checked_against_the_duration():
    """The default duration (20 s) covers the default sample times; a sample time beyond it is
    refused naming both keys."""
    from lapcam.models.errors import ParameterError
    assert max(FEConfig().indentation_sample_times_s) <= FEConfig().indentation_duration_s
    with pytest.raises(ParameterError, match="indentation_duration_s.*indentation_sample_times_s"):
        FEConfig(indentation_sample_times_s=(1.0, 30.0))
    assert math.isclose(FEConfig(indentation_duration_s=30.0,
                                 indentation_sample_times_s=(1.0, 30.0)).indentation_duration_s,
                        30.0)


def test_a_negligible_element_beyond_the_model_range_is_left_out():
    """A fitted element the fit drove to 4.4e11 N/m (the bundled data's 0.5 N row) is left out
    of the layer model's chain: the creep under 1 N changes by less than 1e-6 of itself over
    0-40 s; a chain whose elements are all beyond the range is refused naming the element."""
    from lapcam.models.errors import ParameterError
    from lapcam.models.parameters import VoigtChain
    from lapcam.models.tissue_layer_fe import model_chain
    fitted = VoigtChain((19100.5, 6619.5, 40053.6, 4.3738e11),
                        (506.33, 593.49, 106229.97, 8.7476e13))
    chain, left_out = model_chain(fitted)
    assert left_out == [4] and chain.stiffness_N_per_m == fitted.stiffness_N_per_m[:3]
    t = np.linspace(0.0, 40.0, 401)
    full = sum((1 - np.exp(-t * E / eta)) / E for E, eta in
               zip(fitted.stiffness_N_per_m, fitted.viscosity_Ns_per_m))
    kept = sum((1 - np.exp(-t * E / eta)) / E for E, eta in
               zip(chain.stiffness_N_per_m, chain.viscosity_Ns_per_m))
    assert np.max(np.abs(kept[1:] / full[1:] - 1)) < 1e-6
    assert model_chain(chain) == (chain, [])
    with pytest.raises(ParameterError, match="chain element 1"):
        model_chain(VoigtChain((5e9, 2e9), (1e10, 1e10)))
