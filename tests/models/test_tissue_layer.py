"""The bonded-layer tissue model (docs/models.md 2.10) against independent references.

References: the bonded layer's closed-form Fourier compliance (no finite elements), a direct
solve of the FE layer operator (no shifted kernel), the FE's own frictionless contact solver on
the relaxed layer (the elastic limit), the steady-state solver of
``lapcam.models.tissue_layer_steady`` (exact chain marching, rigid contact, no penalty, no
upwind scheme), and one FE capsule run at reduced size.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from lapcam.models.base import simulate
from lapcam.models.errors import ParameterError
from lapcam.models.layer_kernel import (
    influence_matrix,
    load_matrix,
    strip_load_centre_displacement,
)
from lapcam.models.parameters import table1
from lapcam.models.tissue import TissueParams, build_tissue
from lapcam.models.tissue_layer import (
    LAYER_PLANT_GRID,
    LayerTissueParams,
    build_tissue_layer,
    influence_at,
    static_state,
)
from lapcam.models.tissue_layer_steady import steady_layer_contact

CHAIN_2N = table1()[2.0]
CHAIN_5N = table1()[5.0]
H30 = (0.030,)                 # one thickness: the FE's wall, one kernel (fast builds)


@pytest.fixture(scope="module")
def layer_30():
    params = LayerTissueParams(chain=CHAIN_5N, thickness_grid_m=H30, **LAYER_PLANT_GRID)
    return params, build_tissue_layer(params)


# (1) the kernel ------------------------------------------------------------------------------

@pytest.mark.parametrize("H", [0.018, 0.046])
def test_kernel_matches_the_bonded_layers_fourier_solution(H):
    """A uniform pressure on |x| < 2 mm: the cell influence matrix (assembled from the FE's
    kernel) against the closed-form Fourier compliance of a layer bonded to a rigid base, at
    the load's centre and 5 mm away (within 0.5 %, measured 0.04-0.11 %: the FE's mesh and
    the cell mean against a point value)."""
    faces = np.linspace(-0.02, 0.02, 81)
    c = 0.5 * (faces[1:] + faces[:-1])
    w = influence_matrix(faces, H, 0.45) @ (np.abs(c) < 0.002).astype(float)
    for x in (0.00025, 0.00525):
        i = int(np.argmin(np.abs(c - x)))
        ref = strip_load_centre_displacement(0.002, H, 0.45, at_m=c[i])
        assert w[i] == pytest.approx(ref, rel=0.005), (H, x)


def test_kernel_column_matches_a_direct_fe_solve():
    """An off-centre cell's column of K against the FE layer operator solved with that cell's
    consistent nodal loads where they are (no translation of the kernel)."""
    from lapcam.models.fe.layer import LayerOperator
    from lapcam.models.fe.mesh import LayerGeometry
    H, h = 0.018, 0.0005
    faces = np.concatenate([np.linspace(-0.01, 0.01, 21)])
    K = influence_matrix(faces, H, 0.45, h_m=h)
    nodes, B = load_matrix(faces, h)
    op = LayerOperator(LayerGeometry(H, -0.2, 0.2, -0.03, 0.03, h, 0.004, 1.2), 0.45)
    # the operator's surface nodes at x = k h / 2
    index = {int(round(x / (h / 2))): n for n, x in enumerate(op.surface_x_m)}
    j = 15                                           # the cell at +5..+6 mm
    forces = np.zeros((len(nodes), 2))
    forces[:, 1] = B[:, j]
    u = op.solve(op.surface_load([index[k] for k in nodes], forces))
    uy = u[op.surface_dofs[[index[k] for k in nodes], 1]]
    column = B.T @ uy / np.diff(faces)
    assert np.max(np.abs(column - K[:, j])) < 2e-3 * np.max(np.abs(K[:, j]))


def test_thickness_interpolation_and_trend():
    """K_H from the log-H spline of the default thickness grid (30 mm is not a node) within
    0.5 % of K computed at 30 mm; a thicker wall is more compliant."""
    params = LayerTissueParams(chain=CHAIN_2N, kernel_h_m=0.0005, **LAYER_PLANT_GRID)
    K30 = influence_matrix(params.cell_faces_m(), 0.030, params.nu, params.kernel_h_m)
    Ki = influence_at(params, 0.030)
    under = np.abs(params.cell_centres_m()) < 0.005
    assert np.max(np.abs(Ki - K30)[np.ix_(under, under)]) < 5e-3 * K30.max()
    centre = int(np.argmin(np.abs(params.cell_centres_m())))
    diag = [influence_at(params, H)[centre, centre] for H in (0.018, 0.026, 0.036, 0.046)]
    assert all(b > a for a, b in zip(diag, diag[1:]))


# (2) the model's interface and statics ------------------------------------------------------

def test_same_interface_as_the_bed_plus_the_wall_thickness(layer_30):
    _, layer = layer_30
    bed = build_tissue(TissueParams(chain=CHAIN_5N, n_slices=1, n_cells=40))

    def described(vs):
        return [(v.name, v.unit) for v in vs]

    assert described(layer.inputs) == described(bed.inputs) + [("tissue.H", "m")]
    assert described(layer.parameters) == described(bed.parameters)
    assert described(layer.outputs) == described(bed.outputs)
    assert [v.name for v in layer.states] == [v.name for v in bed.states][:len(layer.states)]


def test_plant_grid_state_count_is_the_beds():
    """On the Plant's grid with its 2 pan slices: 384 tissue states, as the bed's 40 + 2 x 4
    cells x 4 elements x 2 slices (the Plant's 390 minus the capsule's 6)."""
    params = LayerTissueParams(chain=CHAIN_2N, thickness_grid_m=H30, n_slices=2,
                               **LAYER_PLANT_GRID)
    assert build_tissue_layer(params).x.numel() == 384


def test_static_state_is_an_equilibrium_with_the_normal_force_of_its_pressures(layer_30):
    params, model = layer_30
    delta = 0.4e-3
    x = static_state(params, delta, 0.030)
    f = model.function()
    xdot, y = f(x, [delta, 0.0, 0.0, 0.030], model.p0())
    # mm/s on mm states; what is left is the upwind flux's smoothing at v = 0 (v_0 = 1 nm/s
    # times the creep's gradient, ~1e-6 mm/s) against relaxation rates of 10-40 mm/s per mm
    assert np.max(np.abs(np.array(xdot))) < 1e-5 * np.max(np.abs(x))
    k1 = CHAIN_5N.stiffness_N_per_m[0] / 4e-4
    p = k1 * x[:len(x) // 4] * 1e-3                  # element 1 carries the cell's pressure
    F_n = float(y[model.index("outputs", "tissue.F_n")])
    assert F_n == pytest.approx(params.length_m * np.dot(p, params.cell_widths_m()), rel=1e-9)


def test_elastic_limit_against_the_fe_contact_solver(layer_30):
    """Relaxed (static) contact: the model's static state against the FE's own frictionless
    rigid-cylinder contact (nodal Lagrange multipliers) on the relaxed layer (modulus
    1 / D(inf)), at the FE's depth for 2 N: the model's normal force within 1 % (measured
    -0.15 %)."""
    from lapcam.models.fe.contact import ContactState, solve_step
    from lapcam.models.fe.layer import SurfaceKernel
    from lapcam.models.fe.material import ContinuumChain
    params, model = layer_30
    mat = ContinuumChain.from_specimen(CHAIN_5N, params.specimen_height_m, params.nu)
    kernel = SurfaceKernel(0.030, 0.00025, 0.02, 0.05, 0.06, params.nu, 0.004)
    n = 2 * int(0.008 / kernel.spacing_m / 2)
    nodes = np.arange(-n, n + 1) + n
    xs = (nodes - n) * kernel.spacing_m
    G = kernel.matrix(nodes, nodes) / mat.relaxed_modulus_Pa
    P = 2.0 / params.length_m
    res = solve_step(x_ref=xs, nodes=nodes, base=np.zeros((len(nodes), 2)), G=G,
                     prev_positions=np.stack([xs, np.zeros(len(nodes))], axis=1), X=0.0,
                     X_prev=0.0, delta_prev=0.0, delta_guess=3e-4, P=P, r=params.radius_m,
                     mu_s=0.0, mu_d=0.0, state=ContactState(), gap_tol_m=1e-10)
    x = static_state(params, res.delta_m, 0.030)
    _, y = model.function()(x, [res.delta_m, 0.0, 0.0, 0.030], model.p0())
    assert float(y[model.index("outputs", "tissue.F_n")]) == pytest.approx(2.0, rel=0.01)


# (3) sliding: the steady reference and the FE -------------------------------------------------

def test_sliding_converges_to_the_steady_reference(layer_30):
    """At fixed indentation and 50 mm/s the time-domain model (penalty contact, upwind grid)
    settles to the steady reference (rigid contact, exact chain marching on 0.125 mm cells):
    normal force within 1 %, pressure drag within 3 % (measured -0.04 % and -1.7 %)."""
    params, model = layer_30
    delta, v = 0.7e-3, 0.05
    x0 = static_state(params, delta, 0.030)
    out = simulate(model, [0.0, 2.4, 2.5], lambda t: [delta, v, 0.0, 0.030], x0=x0,
                   rtol=1e-7, atol=1e-9)
    ref = steady_layer_contact(params, delta, v, 0.030)
    assert out["tissue.F_n"][-1] == pytest.approx(ref.F_n_N, rel=0.01)
    assert out["tissue.F_p"][-1] == pytest.approx(ref.F_p_N, rel=0.03)
    assert abs(out["tissue.F_n"][-1] - out["tissue.F_n"][-2]) < 1e-3 * ref.F_n_N


def test_one_fe_run_at_reduced_size():
    """2 N at 50 mm/s on the FE's 30 mm wall, 12 mm of travel, FE mesh and step twice the
    shipped: the layer model's settled depth and horizontal force within 0.90-1.10 of the
    FE's (measured at full size: 0.997-1.00 and 0.99)."""
    from lapcam.models.fe.config import FEConfig
    from lapcam.models.fe.material import ContinuumChain
    from lapcam.models.fe.study import CapsuleRun, KernelCache, simulate_capsule, steady_values
    from lapcam.models.tissue_layer_fe import layer_params_for, settled, simulate_run
    cfg = FEConfig()
    run = CapsuleRun("normal_force", 2.0, 0.05, CHAIN_2N, "kNs_per_m", thickness_m=0.030,
                     indentation_s=1.0, travel_m=0.012)
    disc = cfg.discretisation(mesh_scale=2.0, step_scale=2.0)
    mat = ContinuumChain.from_specimen(CHAIN_2N, cfg.specimen_height_m, cfg.nu)
    fe = steady_values(run, simulate_capsule(run, mat, disc, KernelCache()))
    params = layer_params_for(run, thickness_grid_m=H30, **LAYER_PLANT_GRID)
    model = settled(run, simulate_run(run, params))
    assert 0.90 <= model["depth_mm"] / (1e3 * fe["delta_m"]) <= 1.10
    assert 0.90 <= model["horizontal_force_N"] / fe["F_x_N"] <= 1.10


# (4) bad input -------------------------------------------------------------------------------

@pytest.mark.parametrize("kw", [{"grid_stretch": -1.0},
                                {"thickness_grid_m": (0.03, 0.02)},
                                {"specimen_height_m": 0.0}, {"nu": 0.5}])
def test_bad_parameters_are_refused(kw):
    with pytest.raises(ParameterError):
        LayerTissueParams(chain=CHAIN_2N, **kw)


def test_bed_params_are_refused():
    with pytest.raises(ParameterError, match="LayerTissueParams"):
        build_tissue_layer(TissueParams())


def test_thickness_input_declares_the_grids_range():
    params = LayerTissueParams(chain=CHAIN_2N, thickness_grid_m=(0.012, 0.070),
                               kernel_h_m=0.0005, **LAYER_PLANT_GRID)
    H = build_tissue_layer(params).inputs[-1]
    assert (H.name, H.min, H.max, H.start) == ("tissue.H", 0.012, 0.070, 0.030)
    assert math.isclose(H.start, 0.030)
