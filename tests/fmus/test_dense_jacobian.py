"""Directional derivatives of a dense-Jacobian FMU from its cached Jacobian factors
(fmus/dense_jacobian.py), against CasADi's own Jacobian of the same model (an independent
derivation: symbolic differentiation of the substituted equations, not of the factors).

A small layer tissue (two slices, 10 + 2 x 2 cells, two wall thicknesses) keeps the export to
seconds; its state Jacobian is as dense as the Plant's (every contact cell's rows depend on every
cell's creep). Tolerance 1e-10 of the largest entry: both sides are exact derivatives, the
difference is rounding in sums of up to ~100 products.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from lapcam.fmus import dense_jacobian
from lapcam.fmus.export import export_fmu
from lapcam.models.parameters import table1
from lapcam.models.tissue import TissueParams, build_tissue
from lapcam.models.tissue_layer import LayerTissueParams, build_tissue_layer, static_state

SMALL_LAYER = LayerTissueParams(chain=table1()[2.0], n_cells=10, n_outer_cells=2, n_slices=2,
                                thickness_grid_m=(0.02, 0.04), contact_smoothing_Pa=100.0)
DELTA_M, H_M = 0.3e-3, 0.026


@pytest.fixture(scope="module")
def layer():
    return build_tissue_layer(SMALL_LAYER)


def _reference(model, x, u, p):
    """CasADi's Jacobian of [ode; y] by [x; u] and by p, at (x, u, p)."""
    out = ca.vertcat(model.ode, model.y)
    f = ca.Function("ref", [model.x, model.u, model.p],
                    [ca.jacobian(out, ca.vertcat(model.x, model.u)), ca.jacobian(out, model.p)])
    J, Jp = f(x, u, p)
    return np.array(J.full()), np.array(Jp.full())


def _point(model):
    x = static_state(SMALL_LAYER, DELTA_M, H_M)
    # a sliding, panning capsule on a partly relaxed bed: every term of the equations active
    x = x * (1.0 + 0.1 * np.sin(np.arange(len(x))))
    u = np.array([DELTA_M, 0.02, 0.5, H_M])
    return x, u, model.p0()


def test_the_factors_give_the_models_jacobian(layer):
    fun = dense_jacobian.jacobian_functions(layer)
    assert fun is not None, "the layer's state Jacobian is dense: it must get the factors"
    x, u, p = _point(layer)
    J_w, G = (np.array(M.full()) for M in fun(0.0, x, np.zeros(0), p, u))
    n = layer.x.numel() + layer.u.numel()
    J = J_w[:, :n] + J_w[:, n:] @ G
    reference, _ = _reference(layer, x, u, p)
    assert np.abs(J - reference).max() <= 1e-10 * np.abs(reference).max()


def test_the_bed_keeps_the_generated_derivatives():
    """A banded Jacobian (the bed) is cheap to take by grouped forward sweeps: no factors, so
    its FMUs stay as they were."""
    bed = build_tissue(TissueParams(chain=table1()[2.0], n_cells=10))
    assert dense_jacobian.jacobian_functions(bed) is None


def _fmu_model(path, tmp_path):
    from fmpy import extract, read_model_description
    from fmpy.fmi3 import FMU3Model
    md = read_model_description(str(path))
    model = FMU3Model(guid=md.guid, unzipDirectory=extract(str(path), str(tmp_path / "unzip")),
                      modelIdentifier=md.modelExchange.modelIdentifier, instanceName="dense")
    model.instantiate()
    model.enterInitializationMode()
    model.exitInitializationMode()
    model.enterContinuousTimeMode()
    return md, model


def test_the_fmus_directional_derivatives_are_the_jacobians(layer, tmp_path):
    path = export_fmu(layer, tmp_path, adjoint_derivatives=True)
    md, fmu = _fmu_model(path, tmp_path)
    try:
        # the cached Jacobian answers forward calls; the adjoint code is left out
        assert md.modelExchange.providesAdjointDerivatives is False
        by_name = {v.name: v.valueReference for v in md.modelVariables}
        states = [by_name[v.name] for v in layer.states]
        inputs = [by_name[v.name] for v in layer.inputs]
        params = [by_name[v.name] for v in layer.parameters]
        unknowns = [d.variable.valueReference for d in md.derivatives] + \
                   [by_name[v.name] for v in layer.outputs]
        x, u, p = _point(layer)
        fmu.setFloat64(inputs, list(u))
        fmu.setContinuousStates((ctypes_array(x)), len(x))
        reference, reference_p = _reference(layer, x, u, p)
        scale = np.abs(reference).max()
        # column by column, then a seed on many columns at once (a colour group), twice at
        # the same point (the cache) and after the states change (the cache dropped)
        for j, vr in enumerate(states + inputs):
            col = fmu.getDirectionalDerivative(unknowns, [vr], [1.0])
            assert np.abs(np.array(col) - reference[:, j]).max() <= 1e-10 * scale, j
        seed = np.cos(np.arange(len(states)))
        both = [fmu.getDirectionalDerivative(unknowns, states, list(seed)) for _ in range(2)]
        assert np.abs(np.array(both[0]) - reference[:, :len(states)] @ seed).max() <= \
            1e-10 * scale * np.abs(seed).sum()
        assert both[0] == both[1]
        x2 = x * 1.05
        fmu.setContinuousStates(ctypes_array(x2), len(x2))
        moved, _ = _reference(layer, x2, u, p)
        col = fmu.getDirectionalDerivative(unknowns, [states[0]], [1.0])
        assert np.abs(np.array(col) - moved[:, 0]).max() <= 1e-10 * np.abs(moved).max()
        # a parameter seed: the generated forward code
        fmu.setContinuousStates(ctypes_array(x), len(x))
        col = fmu.getDirectionalDerivative(unknowns, [params[-1]], [1.0])
        assert np.abs(np.array(col) - reference_p[:, -1]).max() <= \
            1e-10 * max(np.abs(reference_p[:, -1]).max(), 1e-300)
    finally:
        fmu.terminate()
        fmu.freeInstance()


def ctypes_array(x):
    from ctypes import c_double
    return (c_double * len(x))(*x)


def _tissue_master(path):
    from lapcam.pipeline.cosim import Master, System
    from fmpy import read_model_description
    names = {v.name for v in read_model_description(str(path)).modelVariables}
    values = {"tissue.delta": DELTA_M, "tissue.v": 0.02, "tissue.omega": 0.5, "tissue.H": H_M}
    system = System(fmus={"tissue": path}, inputs={
        name: (lambda t, value=value: value) for name, value in values.items() if name in names})
    return Master(system, rtol=1e-6)


def test_the_master_refreshes_a_dense_fmus_jacobian_in_full(layer, tmp_path):
    """A partial refresh keeps the output rows and the dense derivative rows of the last J.
    On the layer, where every contact cell's rows depend on every cell's creep, those are most
    of the rows (a partial J would be mostly the old one, and Newton fails on it): the master
    refreshes its Jacobian in full."""
    master = _tissue_master(export_fmu(layer, tmp_path, adjoint_derivatives=True))
    try:
        master.simulate(0.01, 0.01, None, False)
        (part,) = master.jacobians.parts
        assert part["fmu"]._adj is None            # the cached Jacobian's FMU: no adjoints
        assert len(part["dense_rows"]) > part["n"] // 2, (len(part["dense_rows"]), part["n"])
        assert master.jacobians.partial_jacobian_useful is False
    finally:
        master.close()
