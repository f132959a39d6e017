"""The master's Jacobian from the FMUs' directional and adjoint derivatives against CasADi's
symbolic Jacobian of the composed model."""

import numpy as np
import pytest

from lapcam.pipeline.cosim import Master, System


@pytest.mark.parametrize("system", ["components", "plant"])
@pytest.mark.parametrize("output_rows", ["adjoint", "forward"])
def test_master_jacobian_equals_casadi_jacobian_of_the_composed_plant(fmus, system, output_rows,
                                                                       scenario):
    """The master's Jacobian from the FMUs' derivatives (connections eliminated: J = A +
    B (I - L D)^-1 L C; the dense output rows, and the Plant FMU's capsule rows, by one adjoint
    call per row, or by one forward call per state when the FMU offers no adjoint) equals
    CasADi's symbolic Jacobian of the composed Plant model at the same state, in contact after
    the gap step. Tolerance 1e-10 of the largest entry: exact derivatives on both sides,
    rounding through the elimination's solve, entries below 1e-12 of the largest dropped."""
    sc = scenario
    import casadi as ca
    paths, plant = fmus
    sys_ = sc.component_system(paths) if system == "components" else \
        System(fmus={"plant": paths["Plant"]}, inputs={"plant.D": sc.d_of_t})
    master = Master(sys_, rtol=1e-6)
    try:
        master.simulate(0.15, 0.01, None, False)
        t, x = master.radau.t, master.radau.y.copy()
        parts = master.jacobians.parts
        if output_rows == "forward":
            for part in parts:
                part["fmu"]._adj = None
        assert any(p["fmu"]._adj is not None for p in parts) == (output_rows == "adjoint")
        J = master.jacobians.jacobian(t, x).toarray()
        names = [v.name for f, _, _ in master.evaluator.layout for v in f.states]
    finally:
        master.close()
    # both systems are the pipeline's FMUs of one chain: Plant.fmu's model is also the composed
    # model of the three components (the same tissue chain, element for element)
    order = [names.index(v.name) for v in plant.states]   # master state index per plant state
    J_ref = np.array(ca.Function("J", [plant.x, plant.u, plant.p],
                                 [ca.jacobian(plant.ode, plant.x)])(
        x[order], np.array([sc.d_of_t(t), 0.0, 0.0, 0.026]), plant.p0()))
    big = np.max(np.abs(J_ref))
    np.testing.assert_allclose(J[np.ix_(order, order)], J_ref, rtol=0, atol=1e-10 * big)
