"""Abdominal-wall tissue under the capsule: a viscoelastic bonded layer (docs/models.md 2.10).

Physics
-------
The wall is the finite-element study's continuum (docs/models.md 2.7): a layer of thickness H,
fixed on its far side, of the Table I chain as an isotropic material with one Poisson's ratio nu
for every spring and dashpot. Because every element shares nu, the layer's stiffness at any
instant is one unit-modulus operator times a scalar, and by the correspondence principle the
surface deflection under a history of vertical surface pressures p(x, t) is::

    w(x, t) = int G_H(x - x') e(x', t) dx',     e(x, t) = int_0^t D(t - t') dp(x, t')

with G_H the layer's elastic surface influence at unit modulus (plane strain, per unit length)
and ``D(t) = (A0/h0) sum_i (1/E_i)(1 - exp(-t/tau_i))`` the uniaxial creep compliance of the
specimen chain (A0 = 20 x 20 mm, h0 the specimen height). The creep "strain" e is the chain
applied to the local pressure of each material point, ``e = sum_i u_i / h0`` with the bed's
element deflections ``du_i/dt = v du_i/ds + (p - k_i u_i)/c_i`` (k_i = E_i/A0, c_i = eta_i/A0),
transported with the tissue in the capsule's frame. So the states are exactly the Winkler bed's
(:mod:`lapcam.models.tissue`) and only the surface deflection changes: the bed is the special
case ``G_H = h0 * delta(x - x')`` (a specimen column under every point), the layer spreads each
point's creep over its neighbours and feels the wall's thickness.

Discretised on the bed's cells, ``w = K_H e`` with K_H the Galerkin cell influence matrix of the
FE's own layer (:mod:`lapcam.models.layer_kernel`). H enters as an input: K_H is computed at a
grid of thicknesses and interpolated in log H (a natural cubic spline; the weights are the
spline's cardinal functions of H, so ``K_H e = sum_m phi_m(H) K_m e``).

The chain has no instantaneous spring, so w is a function of the states alone and the contact
stays the bed's explicit penalty layer, ``p = k_pen * smooth_max(z_c - w, 0)`` with k_pen =
``penalty_factor`` times the bed's static stiffness 1/sum(1/k_i): no algebraic loop.

Inputs, parameters, outputs and state names are those of :func:`lapcam.models.tissue.build_tissue`
plus the input ``tissue.H`` [m], so the model composes wherever the bed does once H is wired.

Assumptions beyond the FE's: only the vertical pressure loads the layer in the reduced model
(the friction's and the pressure's horizontal tractions, which the FE applies, also deflect the
surface vertically through G_yx: with nu = 0.45 a coupling of order (1 - 2 nu)/(2 (1 - nu)) ~ 9 %
of tractions that are themselves 7.5 % (friction) and up to sin(theta) ~ 20 % (pressure) of
the normal load; measured effect in docs/models.md 2.10); horizontal surface displacements
do not move the material points along the capsule; pan slices are independent plane-strain
layers (no coupling along the capsule axis), as in the bed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
from lapcam.models.base import ComponentModel, Variable, default_experiment
from lapcam.models.errors import ParameterError
from lapcam.models.layer_kernel import KERNEL_H_SURFACE_M, influence_matrix
from lapcam.models.tissue import (
    STATE_SCALE_M,
    UPWIND_SMOOTHING_M_PER_S,
    SliceForces,
    TissueParams,
    element_rates,
    element_states,
    tissue_parameter_symbols,
    _grid,
    _smooth_pos,
    _tissue_variables,
    _upwind_weights,
)

#: Wall thicknesses [m] at which the layer's influence matrix is computed (interpolated in
#: log H between them): the patients' walls are 18-46 mm (Rivas et al.), the FE's 30 mm.
THICKNESS_GRID_M = (0.012, 0.018, 0.026, 0.036, 0.050, 0.070)

#: Grids: the Plant's (40 cells on [-r, r] stretched to 0.19 mm at the centre, 4 growing cells
#: each side out to 60 mm: 48 cells, 192 states per slice, 384 with the Plant's 2 slices, as
#: the bed's 40 + 2 x 4) and the Tissue FMU's (60 cells, as the bed's TISSUE_FMU_GRID).
LAYER_PLANT_GRID = {"n_cells": 40, "grid_stretch": 3.0, "n_outer_cells": 4}
LAYER_FMU_GRID = {"n_cells": 60, "grid_stretch": 3.0, "n_outer_cells": 4}


@dataclass(frozen=True)
class LayerTissueParams(TissueParams):
    """Parameters of the layer model: the bed's (:class:`TissueParams`) plus

    ``specimen_height_m`` h0 (the creep specimens' height: the chain's modulus M_i = E_i h0/A0;
    the FE study's 30 mm), ``nu`` (every element's Poisson's ratio, the FE's 0.45),
    ``thickness_grid_m`` (the wall thicknesses of the precomputed influence matrices; the input
    ``tissue.H`` must lie within them) and ``kernel_h_m`` (the FE strip's element size of the
    kernels). ``penalty_factor`` 1e4 (the bed's 1e3 leaves the penalty's compliance in series
    with tissue loaded afresh at the contact's front, where the chain is stiffest: -6 % on the
    drag at 100 mm/s; 1e4 is within 0.3 % of 1e5) and ``contact_smoothing_Pa`` 100 (the
    Plant's: at 1 Pa and this penalty the smoothing spans 1e-11 m of gap, in effect a kink, and
    CVODES stalls when the motion starts). The grid reaches ``half_width_m`` = S either side:
    beyond it the wake behind the capsule is forgotten (the layer spreads its creep over about
    one thickness, so S is several).
    """

    n_cells: int = 40
    n_outer_cells: int = 4
    half_width_m: float = 0.060
    n_slices: int = 1
    grid_stretch: float = 3.0
    penalty_factor: float = 10000.0
    contact_smoothing_Pa: float = 100.0
    specimen_height_m: float = 0.030
    nu: float = 0.45
    thickness_grid_m: tuple = THICKNESS_GRID_M
    kernel_h_m: float = KERNEL_H_SURFACE_M

    def __post_init__(self):
        super().__post_init__()
        h0 = self.specimen_height_m
        if not (isinstance(h0, (int, float)) and math.isfinite(h0) and h0 > 0):
            raise ParameterError(f"LayerTissueParams.specimen_height_m must be finite and > 0, "
                                 f"got {h0!r}")
        if not (isinstance(self.nu, (int, float)) and 0 <= self.nu < 0.5):
            raise ParameterError(f"LayerTissueParams.nu must be in [0, 0.5), got {self.nu!r}")
        grid = tuple(float(h) for h in self.thickness_grid_m)
        if len(grid) < 1 or any(not (math.isfinite(h) and h > 0) for h in grid) or \
                any(b <= a for a, b in zip(grid, grid[1:])):
            raise ParameterError(f"LayerTissueParams.thickness_grid_m must be increasing "
                                 f"thicknesses > 0, got {self.thickness_grid_m!r}")
        object.__setattr__(self, "thickness_grid_m", grid)

    @property
    def thickness_range_m(self) -> tuple[float, float]:
        return self.thickness_grid_m[0], self.thickness_grid_m[-1]


def _spline_weights(grid_m: tuple):
    """Cardinal natural cubic splines in log H: per node m, piecewise cubic coefficients
    (segments x 4, highest power first, in t - t_seg) so that ``sum_m phi_m(H) y_m`` is the
    natural spline through (log H_m, y_m)."""
    from scipy.interpolate import CubicSpline
    t = np.log(np.asarray(grid_m))
    coeffs = []
    for m in range(len(t)):
        y = np.zeros(len(t))
        y[m] = 1.0
        coeffs.append(CubicSpline(t, y, bc_type="natural").c.T)    # (segments, 4)
    return t, coeffs


def thickness_weights(H, grid_m: tuple):
    """phi_m(H) (numbers or SX): the cardinal spline weights of the thickness grid; a
    single-thickness grid gives the constant 1. Outside the grid the end segments extrapolate
    (the model's input range refuses such H)."""
    if len(grid_m) == 1:
        return [1.0 if not isinstance(H, (ca.SX, ca.MX)) else ca.SX(1.0)]
    t_nodes, coeffs = _spline_weights(grid_m)
    symbolic = isinstance(H, (ca.SX, ca.MX))
    t = ca.log(H) if symbolic else math.log(H)
    out = []
    for c in coeffs:
        def seg(k):
            d = t - t_nodes[k]
            return ((c[k, 0] * d + c[k, 1]) * d + c[k, 2]) * d + c[k, 3]
        n_seg = len(t_nodes) - 1
        if symbolic:
            val = seg(n_seg - 1)
            for k in reversed(range(n_seg - 1)):
                val = ca.if_else(t < t_nodes[k + 1], seg(k), val)
        else:
            k = int(np.clip(np.searchsorted(t_nodes, t) - 1, 0, n_seg - 1))
            val = seg(k)
        out.append(val)
    return out


def influence_matrices(params: LayerTissueParams, component: str = "yy") -> list[np.ndarray]:
    """K_m [m per unit creep strain] of the model's grid at every thickness of the grid."""
    faces = params.cell_faces_m()
    return [influence_matrix(faces, H, params.nu, params.kernel_h_m, component)
            for H in params.thickness_grid_m]


#: Largest entry error of the low-rank thickness factors, relative to the largest entry of K.
THICKNESS_RANK_TOLERANCE = 2e-4


def thickness_factors(params: LayerTissueParams):
    """K_H on the cells under the capsule (rows) as ``K0 + U (sum_m phi_m(H) C_m) V^T``.

    K0 is K at the grid thickness nearest 30 mm; the differences ``K_m - K0`` are mostly a
    uniform deflection and a few smooth shapes (the wall's thickness acts at wavelengths of
    the order of H, longer than the contact), so a common row basis U and column basis V of
    rank R (the leading singular vectors of the differences side by side and stacked) carry
    them, ``C_m = U^T (K_m - K0) V``; R is the least that keeps every entry within
    ``THICKNESS_RANK_TOLERANCE`` of the largest entry of K0. The model's cost per evaluation
    is then one N_reach x N product plus O(R N) instead of one product per thickness.
    Returns (K0, U, [C_m], V) (C empty for a single thickness)."""
    _, _, _, in_reach, _, _ = _grid(params)
    reach = np.flatnonzero(in_reach)
    Ks = [K[reach, :] for K in influence_matrices(params)]
    grid = params.thickness_grid_m
    ref = int(np.argmin(np.abs(np.log(np.array(grid) / 0.030))))
    K0 = Ks[ref]
    D = [K - K0 for K in Ks]
    if len(Ks) == 1:
        return K0, np.zeros((len(reach), 0)), [], np.zeros((K0.shape[1], 0))
    Ur = np.linalg.svd(np.hstack(D), full_matrices=False)[0]
    Vr = np.linalg.svd(np.vstack(D), full_matrices=False)[2].T
    scale = np.abs(K0).max()
    for R in range(1, min(Ur.shape[1], Vr.shape[1]) + 1):
        U, V = Ur[:, :R], Vr[:, :R]
        C = [U.T @ Dm @ V for Dm in D]
        if max(np.abs(U @ Cm @ V.T - Dm).max() for Cm, Dm in zip(C, D)) \
                <= THICKNESS_RANK_TOLERANCE * scale:
            break
    return K0, U, C, V


def influence_at(params: LayerTissueParams, thickness_m: float) -> np.ndarray:
    """K_H interpolated as the model does (numbers)."""
    Ks = influence_matrices(params)
    phi = thickness_weights(thickness_m, params.thickness_grid_m)
    return sum(f * K for f, K in zip(phi, Ks))


def relaxed_contact(params: LayerTissueParams, delta_m: float, K: np.ndarray, active=None,
                    settled_or_raise: bool = False):
    """(p [Pa] per cell, active set, gap [m] per cell) of the relaxed penalty contact at
    indentation ``delta_m`` on the influence matrix K (every dashpot relaxed, no contact
    smoothing): ``p = k_pen max(z_c - K e, 0)`` with ``e = p / (h0 k_s)``, k_s = 1/sum(1/k_i),
    by an active-set iteration started from ``active`` (default: every cell the capsule
    reaches at that depth). ``settled_or_raise``: a ParameterError when the set has not
    settled after 200 iterations (else the last iterate)."""
    _, _, _, in_reach, drop, _ = _grid(params)
    ks = 1.0 / np.sum(1.0 / np.array(params.k_Pa_per_m))
    kp = params.penalty_stiffness_Pa_per_m
    z = np.where(in_reach, delta_m - drop, -1.0)
    A = (z > 0) if active is None else np.asarray(active) & (z > 0)
    if not A.any():
        A = z > 0
    p = np.zeros(len(z))
    for _ in range(200):
        p[:] = 0.0
        idx = np.flatnonzero(A)
        if len(idx):
            M = K[np.ix_(idx, idx)] / (params.specimen_height_m * ks) + np.eye(len(idx)) / kp
            p[idx] = np.linalg.solve(M, z[idx])
        gap = z - K @ p / (params.specimen_height_m * ks)
        new = (A & (p > 0)) | (~A & (gap > 0) & in_reach)
        if np.array_equal(new, A):
            return p, A, gap
        A = new
    if settled_or_raise:
        raise ParameterError(f"layer contact: the active set did not settle at delta = "
                             f"{delta_m:.3g} m")
    return p, A, gap


def static_state(params: LayerTissueParams, delta_m: float, thickness_m: float = 0.030,
                 K: np.ndarray | None = None) -> np.ndarray:
    """States [mm] in static equilibrium at indentation ``delta_m`` on a wall ``thickness_m``
    (v = omega = 0, every dashpot relaxed): ``u_ij = p_j / k_i`` with the pressures of the
    penalty contact ``p = k_pen max(z_c - K e, 0)``, ``e = p / (h0 k_s)``, k_s = 1/sum(1/k_i)
    solved by an active-set iteration without the contact smoothing, then polished by Newton
    with it (the model's own equilibrium). A consistent start
    instead of an indentation step into undeformed tissue (a force spike on the penalty)."""
    _, _, _, in_reach, drop, _ = _grid(params)
    K = influence_at(params, thickness_m) if K is None else K
    k = np.array(params.k_Pa_per_m)
    ks = 1.0 / np.sum(1.0 / k)
    kp = params.penalty_stiffness_Pa_per_m
    z = np.where(in_reach, delta_m - drop, -1.0)
    p, _, _ = relaxed_contact(params, delta_m, K)
    # Newton polish with the model's contact smoothing, so the state is its equilibrium
    eps = params.contact_smoothing_Pa
    R = np.flatnonzero(in_reach)
    C = K[np.ix_(R, R)] / (params.specimen_height_m * ks)
    for _ in range(50):
        arg = kp * (z[R] - C @ p[R])
        root = np.sqrt(arg * arg + eps * eps)
        res = p[R] - 0.5 * (arg + root)
        if np.max(np.abs(res)) <= 1e-12 * max(np.max(p), eps):
            break
        J = np.eye(len(R)) + (0.5 * (1 + arg / root) * kp)[:, None] * C
        p[R] -= np.linalg.solve(J, res)
    one_slice = np.concatenate([p / k_i for k_i in k]) / STATE_SCALE_M
    return np.tile(one_slice, params.n_slices)


def _thickness_input(params: LayerTissueParams) -> Variable:
    lo, hi = params.thickness_range_m
    return Variable("tissue.H", "m", "abdominal wall thickness: the tissue layer's thickness "
                    "over its fixed far side (the influence matrices' range)", min=lo, max=hi,
                    start=min(max(0.030, lo), hi), nominal=0.03)


def build_tissue_layer(params: LayerTissueParams | None = None) -> ComponentModel:
    """The bonded viscoelastic layer under the capsule as an explicit ODE (module doc)."""
    params = LayerTissueParams() if params is None else params
    if not isinstance(params, LayerTissueParams):
        raise ParameterError(f"build_tissue_layer needs LayerTissueParams, got "
                             f"{type(params).__name__}")
    n_el = params.chain.n_elements
    M = params.n_slices
    r = params.radius_m
    faces, s, dx, in_reach, drop, slope_int = _grid(params)
    N = len(s)
    reach = np.flatnonzero(in_reach)
    ls = params.slice_positions_m()
    beta_R, beta_L = _upwind_weights(s, dx, faces)
    K0, U_H, C_H, V_H = thickness_factors(params)
    K0, U_H, V_H = ca.DM(K0), ca.DM(U_H), ca.DM(V_H)

    delta, v, omega, H = (ca.SX.sym(n) for n in ("delta", "v", "omega", "H"))
    u_sym = ca.vertcat(delta, v, omega, H)
    p_sym, (_, _, mu_s, mu_d, mu_f, h_f), (k, c) = tissue_parameter_symbols(n_el)
    k_pen = params.penalty_factor / ca.sum1(1.0 / k)
    p_eps = params.contact_smoothing_Pa
    phi = thickness_weights(H, params.thickness_grid_m)
    h0 = params.specimen_height_m

    x_blocks, ode_blocks, states = [], [], []
    w_syms, w_exprs = [], []     # the surface deflections under the capsule, per slice
    e_syms, e_exprs = [], []     # the creep strains of the cells, per slice
    forces = SliceForces(params, s, dx, in_reach, slope_int, mu_s, mu_d, mu_f, h_f)
    for m in range(M):
        v_m = v + omega * ls[m]
        v_abs = ca.sqrt(v_m * v_m + UPWIND_SMOOTHING_M_PER_S ** 2)
        v_plus, v_minus = 0.5 * (v_m + v_abs), 0.5 * (v_m - v_abs)
        xs = ca.SX.sym(f"x{m}", N, n_el)
        U = xs * STATE_SCALE_M
        e = ca.SX.sym(f"e{m}", N)                 # creep strain per cell ...
        e_syms.append(e)
        e_exprs.append(ca.sum2(U) / h0)            # ... the elements' deflections summed
        w_reach = ca.mtimes(K0, e)
        if C_H:                                    # the thickness's low-rank part
            C = sum(f * ca.DM(Cm) for f, Cm in zip(phi, C_H))
            w_reach = w_reach + ca.mtimes(U_H, ca.mtimes(C, ca.mtimes(V_H.T, e)))
        w_m = ca.SX.sym(f"w{m}", len(reach))
        w_syms.append(w_m)
        w_exprs.append(w_reach)
        gap_in = [None] * N
        p_cells = [ca.SX(0)] * N
        for q, j in enumerate(reach):
            g = delta - drop[j] - w_m[q]
            gap_in[j] = g
            p_cells[j] = _smooth_pos(k_pen * g, p_eps)
        P = ca.vertcat(*p_cells)
        dU = element_rates(U, P, k, c, v_plus, v_minus, dx, beta_R, beta_L,
                           params.upwind_order)
        x_blocks.append(ca.vec(xs))
        ode_blocks.append(ca.vec(dU / STATE_SCALE_M))
        states += element_states(params, m, s, "creep",
                                 " as the deflection of a specimen-height column (h0 times the "
                                 "element's creep strain)")
        forces.add(P, gap_in, v_m, ls[m])

    # The equations are written with the deflections w as symbols, then w = K_H e put in:
    # the model's equations are the same, and the form with w kept apart (``bottleneck``)
    # gives its Jacobian as a sparse part plus a product through w
    # (:mod:`lapcam.fmus.dense_jacobian`): every cell's rows depend on every cell's creep
    # only through the 40 deflections of its slice, and those on the states only through
    # the cells' creep strains e (w linear in e).
    # dw/de, the layer's influence at the wall thickness, formed once for the Jacobian only
    # (the right-hand side keeps the cheaper products above): the same for every slice
    A_H = K0 if not C_H else K0 + ca.mtimes(
        U_H, ca.mtimes(sum(f * ca.DM(Cm) for f, Cm in zip(phi, C_H)), V_H.T))
    dw_de = ca.diagcat(*([A_H] * M))
    w_sym, w_of_e = ca.vertcat(*w_syms), ca.vertcat(*w_exprs)
    e_sym, e_of_x = ca.vertcat(*e_syms), ca.vertcat(*e_exprs)
    ode_w, y_w = ca.vertcat(*ode_blocks), forces.outputs()
    w_of_x = ca.substitute(w_of_e, e_sym, e_of_x)
    ode, y = ca.substitute([ode_w, y_w], [w_sym], [w_of_x])
    inputs, pars, outputs = _tissue_variables(params)
    inputs = inputs + (_thickness_input(params),)
    return ComponentModel(
        name="Tissue", x=ca.vertcat(*x_blocks), u=u_sym, p=p_sym, ode=ode,
        y=y, states=tuple(states), inputs=inputs, parameters=pars, outputs=outputs,
        description="Viscoelastic bonded layer of abdominal-wall tissue (thickness H) under a "
                    "sliding and panning capsule: the bed's creep states, the layer's surface "
                    "influence (docs/models.md 2.10)",
        metadata={"params": params, "cell_centres_m": s, "cell_widths_m": dx,
                  "default_experiment": default_experiment(1.0, 0.01),
                  "slice_positions_m": ls, "state_scale_m": STATE_SCALE_M,
                  "state_layout": "slice-major, then element-major, then cell",
                  "tissue_model": "layer",
                  "bottleneck": {"w": w_sym, "ode": ode_w, "y": y_w, "e": e_sym,
                                 "e_of": e_of_x, "w_of_e": w_of_e, "dw_de": dw_de}},
    )
