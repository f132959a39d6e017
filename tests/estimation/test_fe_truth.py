"""The FE truth of the insertion test and the layer estimator fitted to it.

References independent of the estimator: the FE study's own runs (models/fe) at reduced
sizes, and the FE's relaxed contact solver."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from lapcam.models.errors import DataError, ParameterError
from lapcam.models.fe.config import FEConfig
from lapcam.models.parameters import table1
from lapcam.pipeline.estimation import fe_truth as ft
from lapcam.pipeline.config import tissue_model
from lapcam.pipeline.estimation.config import EstimationConfig
from lapcam.pipeline.estimation.estimator import estimate_from_window
from lapcam.pipeline.estimation.layer_map import estimator_map
from lapcam.pipeline.estimation.insertion import measure_window_fe
from lapcam.pipeline.estimation.patients import Patient
from lapcam.pipeline.estimation.retune import layer_static_indentation_m

CHAIN_2N = table1()[2.0]
#: The FE at reduced size: surface elements and steps twice the shipped, 6 mm of travel.
SMALL_FE = FEConfig(h_surface_m=0.0005, travel_step_m=0.0001, travel_m=0.006,
                    end_distance_m=0.04)
CONFIG = EstimationConfig(tissue_model="layer")
NOISE_FREE = dict(force_noise_N=0.0, contact_length_noise_m=0.0, force_gain_error=0.0,
                  force_hysteresis_N=0.0, hall_noise_m=0.0)


def _fake_truth(*_args, **_kw):
    t = np.linspace(0.0, 1.0, 5)
    return {"time_s": t, "delta_m": 1e-4 * t, "fe_arc_m": 1e-3 * t, "F_n_N": 2.0 + 0 * t,
            "static_indentation_m": 3e-4, "drag_N": 0.1, "drag_depth_m": 2.5e-4,
            "drag_horizontal_force_N": 0.25, "wall_s": 1.5}


ARGS = (CHAIN_2N, 0.026, 2.0, 3.0, 2.0, 0.02, SMALL_FE)


# ---- the cache -------------------------------------------------------------------------------

def test_cache_reuses_an_entry_and_its_key_covers_everything_physical(tmp_path, monkeypatch):
    monkeypatch.setenv(ft.CACHE_ENV, str(tmp_path))
    calls = []
    monkeypatch.setattr(ft, "compute_fe_truth", lambda *a: calls.append(a) or _fake_truth())
    first = ft.fe_truth(*ARGS)
    second = ft.fe_truth(*ARGS)
    assert len(calls) == 1 and not first["cached"] and second["cached"]
    for k in ft.RECORD_KEYS:
        np.testing.assert_array_equal(first[k], second[k])
    (entry,) = (tmp_path / ft.CACHE_FOLDER).glob("*.npz")
    with np.load(entry) as z:                       # the entry stores its key's document
        assert json.loads(str(z["key_json"])) == ft.key_document(*ARGS)
    base = ft.key_of(ft.key_document(*ARGS))
    changed = [(CHAIN_2N.__class__(CHAIN_2N.stiffness_N_per_m[:3] + (9000.0,),
                                   CHAIN_2N.viscosity_Ns_per_m),) + ARGS[1:],
               ARGS[:1] + (0.027,) + ARGS[2:], ARGS[:2] + (2.1,) + ARGS[3:],
               ARGS[:3] + (2.5,) + ARGS[4:], ARGS[:4] + (3.0,) + ARGS[5:],
               ARGS[:5] + (0.05,) + ARGS[6:], ARGS[:6] + (replace(SMALL_FE, nu=0.49),)]
    keys = {ft.key_of(ft.key_document(*a)) for a in changed}
    assert base not in keys and len(keys) == len(changed)
    monkeypatch.setattr(ft, "fe_source_sha256", lambda: "0" * 64)     # the FE code changed
    assert ft.key_of(ft.key_document(*ARGS)) != base


def test_corrupt_or_foreign_cache_entries_are_one_line_errors(tmp_path, monkeypatch):
    monkeypatch.setenv(ft.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(ft, "compute_fe_truth", lambda *a: _fake_truth())
    ft.fe_truth(*ARGS)
    (entry,) = (tmp_path / ft.CACHE_FOLDER).glob("*.npz")
    good = entry.read_bytes()
    entry.write_bytes(good[: len(good) // 2])       # truncated
    with pytest.raises(DataError) as err:
        ft.fe_truth(*ARGS)
    assert str(entry) in str(err.value) and "corrupt" in str(err.value)
    assert "\n" not in str(err.value)
    # another parameter set's entry under this key's name
    other = ARGS[:1] + (0.030,) + ARGS[2:]
    entry.unlink()
    ft.fe_truth(*other)
    (other_entry,) = (tmp_path / ft.CACHE_FOLDER).glob("*.npz")
    other_entry.rename(entry)
    with pytest.raises(DataError) as err:
        ft.fe_truth(*ARGS)
    assert str(entry) in str(err.value) and "another parameter set" in str(err.value)
    assert "wall_thickness_m" in str(err.value) and "\n" not in str(err.value)
    assert sorted(p.name for p in (tmp_path / ft.CACHE_FOLDER).iterdir()) == [entry.name]


def test_a_failing_fe_run_writes_no_entry(tmp_path, monkeypatch):
    monkeypatch.setenv(ft.CACHE_ENV, str(tmp_path))

    def boom(*_a):
        raise ParameterError("fe truth: contact too wide")
    monkeypatch.setattr(ft, "compute_fe_truth", boom)
    with pytest.raises(ParameterError):
        ft.fe_truth(*ARGS)
    assert not list(tmp_path.rglob("*.npz"))


def test_tissue_model_of_the_parameter_file(tmp_path):
    p = tmp_path / "params.yaml"
    p.write_text("tissue:\n  model: layer\n")
    assert tissue_model(p) == "layer"
    p.write_text("tissue:\n  model: bed\n")
    assert tissue_model(p) == "bed"
    p.write_text("tissue:\n  model: winkler\n")
    with pytest.raises(ParameterError) as err:
        tissue_model(p)
    assert str(p) in str(err.value) and "tissue.model" in str(err.value)
    with pytest.raises(ParameterError, match="tissue model"):
        EstimationConfig(tissue_model="winkler")
    with pytest.raises(ParameterError, match="fe_truth"):
        EstimationConfig(fe_truth=1)


# ---- the layer's maps against the FE ---------------------------------------------------------

def test_layer_static_indentation_against_the_fe_relaxed_contact():
    """The estimator's static map (the layer's static contact, interpolated to the wall) at
    2 N against the FE's own relaxed contact solver (compute_fe_truth's static part) on a
    26 mm wall: within 1.5 % (the layer model's documented elastic-limit agreement is 0.15 %
    in force; depth ~ force^0.8 and the reduced FE mesh add to it)."""
    from lapcam.models.fe.contact import ContactState, solve_step
    from lapcam.models.fe.layer import SurfaceKernel
    from lapcam.models.fe.material import ContinuumChain
    mat = ContinuumChain.from_specimen(CHAIN_2N, 0.030, 0.45)
    kernel = SurfaceKernel(0.026, 0.00025, 0.02, 0.05, 0.06, 0.45, 0.004)
    n = 2 * int(0.008 / kernel.spacing_m / 2)
    nodes = np.arange(-n, n + 1) + n
    xs = (nodes - n) * kernel.spacing_m
    res = solve_step(x_ref=xs, nodes=nodes, base=np.zeros((len(nodes), 2)),
                     G=kernel.matrix(nodes, nodes) / mat.relaxed_modulus_Pa,
                     prev_positions=np.stack([xs, np.zeros(len(nodes))], axis=1), X=0.0,
                     X_prev=0.0, delta_prev=0.0, delta_guess=3e-4, P=2.0 / 0.080, r=0.0125,
                     mu_s=0.0, mu_d=0.0, state=ContactState(), gap_tol_m=1e-10)
    est = layer_static_indentation_m(CHAIN_2N, 0.026, CONFIG)
    assert est == pytest.approx(res.delta_m, rel=0.015)


@pytest.fixture(scope="module")
def fe_record():
    """A 2 N press held 3 s on a 26 mm wall, the FE at reduced size (no cache)."""
    return ft.compute_fe_truth(CHAIN_2N, 0.026, 2.0, 3.0, 2.0, 0.02, SMALL_FE)


def test_correspondence_principle_predicts_the_fe_creep_record(fe_record):
    """u_H(delta(t)) creeps like the specimen under the held force (layer_map's docstring):
    the true chain's creep under 2 N mapped back through u_H gives the FE's depth at every
    FE step after 0.1 s within 3 % (the layer against the FE pressed at rest, docs/models.md
    2.10: 1.001-1.024; the reduced FE mesh)."""
    lmap = estimator_map(CONFIG, 0.026)
    t, d_fe = fe_record["time_s"], fe_record["delta_m"]
    late = t >= 0.1
    predicted = lmap.delta_of_unit(CHAIN_2N.creep_m(2.0, t[late]))
    ratio = predicted / d_fe[late]
    assert np.all(np.abs(ratio - 1) < 0.03), (ratio.min(), ratio.max())
    # and not the bed's: its depth at 3 s is several times the FE's
    assert fe_record["static_indentation_m"] > d_fe[-1] > 0


def test_layer_estimator_recovers_the_fe_patient(monkeypatch, tmp_path):
    """Noise-free sensors on the FE record of a patient (stiffness x 1.3, time x 0.8, 24 mm
    wall): the layer estimator's static indentation at 2 N against the FE's relaxed contact
    within 10 % (the requirement), the wall within 0.2 mm."""
    monkeypatch.setenv(ft.CACHE_ENV, str(tmp_path))
    p = Patient("fe_noise_free", stiffness_scale=1.3, time_scale=0.8, wall_thickness_m=0.024,
                seed=3, **NOISE_FREE)
    w = measure_window_fe(p, CONFIG, fe_config=SMALL_FE)
    r = estimate_from_window(w, CONFIG, p.name)
    ind = layer_static_indentation_m(r.chain, r.wall_thickness_m, CONFIG)
    assert ind == pytest.approx(w.fe_truth["static_indentation_m"], rel=0.10)
    assert r.wall_thickness_m == pytest.approx(0.024, abs=2e-4)
    assert r.compute_s < 0.5
    assert r.stiffness_scale == pytest.approx(1.3, rel=0.15)


def test_layer_window_model_maps_the_creep_through_the_arc_map():
    """The layer's CasADi window model against numpy: the chain's exact creep under a held
    force (VoigtChain.creep_m, closed form) mapped through the map's arc by np.interp in
    log-log, at every sample."""
    from lapcam.pipeline.estimation.estimator import map_arrays, window_model
    model = window_model(CONFIG)
    lmap = estimator_map(CONFIG, 0.030)
    g, V = map_arrays(lmap)
    t = np.arange(model.n) * model.dt
    F = np.full(model.n, 2.0)
    arc, d_eq = (np.array(v).ravel() for v in model.arc(np.zeros(2), F[1:].reshape(1, -1), g,
                                                        V))
    np.testing.assert_allclose(d_eq, CHAIN_2N.creep_m(2.0, t), rtol=1e-9, atol=1e-15)
    expect = np.exp(np.interp(np.log(d_eq[1:]), g, V))
    np.testing.assert_allclose(arc[1:], expect, rtol=1e-9)
    assert arc[0] == 0.0
