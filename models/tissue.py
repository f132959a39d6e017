"""Abdominal-wall tissue under the capsule: a viscoelastic Winkler bed (docs/models.md 2.2, Eqs. 2-4).

Physics
-------
The capsule is a rigid cylinder (radius r, length L) with its axis horizontal, pushed up into
the wall by its indentation ``delta`` [m]. The coordinate s [m] runs across the capsule from its
axis, positive in the direction of motion (+s). The capsule's top profile is::

    z_c(s) = delta - (r - sqrt(r^2 - s^2))        for |s| < r   (nothing below the capsule else)

Every surface point of the wall carries the creep chain of Section II (Eq. 1, four Kelvin-Voigt
elements in series) with per-area coefficients ``k_i = E_i / A0`` [Pa/m] and ``c_i = eta_i / A0``
[Pa.s/m], A0 the creep specimens' cross-section (``SPECIMEN_AREA_M2``). All elements carry the
local contact pressure p(s) [Pa]; the surface deflection is ``w = sum_i u_i`` [m].

In the capsule's frame, sliding at v [m/s] relative to the tissue, the tissue streams backwards::

    du_i/dt = v du_i/ds + (p - k_i u_i) / c_i,        u_i = 0 far ahead (undisturbed tissue).

The series-Voigt chain has no instantaneous spring, so contact is a stiff penalty layer in
series with the bed (an explicit ODE, no algebraic loop)::

    p = k_pen * smooth_max(z_c - w, 0),     k_pen = penalty_factor / sum_i(1/k_i).

Method of lines (finite volumes): ``n_cells`` cells on [-r, r], the only place the capsule can
touch, uniform of width h = 2r/n_cells (default) or stretched towards s = 0 by ``grid_stretch``
(faces ``r sinh(beta xi)/sinh(beta)``, xi uniform; the Tissue FMU's grid ``TISSUE_FMU_GRID``),
and ``n_outer_cells`` cells growing geometrically on each side out to [-S, S] (they carry the
undisturbed tissue ahead and the recovery behind). Transport
is upwind with the flux splitting ``v = v+ + v-``, ``v+- = (v +- sqrt(v^2 + v_0^2)) / 2`` (v_0 =
1 nm/s), so both signs of v work::

    du_j/dt = [v+ (uR_{j+1/2} - uR_{j-1/2}) + v- (uL_{j+1/2} - uL_{j-1/2})] / dx_j
              + (p_j - k u_j) / c

with face values from the upwind side only: second-order upwind (MUSCL kappa = -1, the upwind
cell extrapolated linearly from the next upwind cell; ``upwind_order = 1`` takes the upwind cell
itself). Ghost cells beyond both ends hold u = 0 (the inflow end is "far ahead"; the outflow
end's ghosts never enter). Each cell compares its mean deflection with the cell mean of z_c
(exact integral of the circle), and F_n, F_p use the cell integrals of p and dz_c/ds: the scheme
is second order in h where the fields are smooth (measured 3x-5x error reduction per halving).

Outputs (summed over the pan slices; each slice has length L / n_slices)
    normal force   ``F_n = L * int p ds``                      (Eq. 4, y)
    pressure drag  ``F_p = -L * int p dz_c/ds ds``             (Eq. 4, x; > 0 against +s motion)
    friction       ``F_f = mu(v) F_n``, Brown-McPhee smooth Coulomb/Stribeck law with the
                   paper's FE coefficients mu_s = 0.1, mu_d = 0.075
    fluid shear    ``F_s = L int tau cos(theta) r dtheta``, ``tau = mu_f v cos(theta) / h_f``
                   (Eq. 3), over the contact arc [-theta_B, theta_F]
    total          ``F_x = F_p + F_f + F_s``;  pan torque ``T = sum_slices l * F_x(slice)``
    contact edges  s_F (the +s edge), s_B (the -s edge), where ``z_c - w`` crosses 0 (the open
                   gap extrapolated linearly from outside the contact), mean over the slices;
                   ``theta_F = asin(s_F/r)``, ``theta_B = asin(-s_B/r)``, arc
                   ``r (theta_F + theta_B)`` (what the ribbon potentiometers measure).

Pan: ``n_slices`` slices at the midpoints of [-L/2, L/2]; the slice at axial position l moves
across the capsule at ``v + omega * l`` and is its own bed. ``n_slices = 1`` is linear motion.

States are the element deflections in mm (``tissue.u1[3]`` or ``tissue.slice2.u1[3]``), so that
an importer's absolute tolerance derived from nominal 1 is right (0.1 mm to 1 mm at 1-5 N).

Limits of the model: the bed is local (no lateral coupling) and truncated at |s| = S, so residual
deflection further than S behind the capsule is forgotten when the motion reverses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from lapcam.models.base import ComponentModel, Variable, default_experiment
from lapcam.models.errors import ParameterError
from lapcam.models.parameters import SPECIMEN_AREA_M2, VoigtChain, table1
from scipy.optimize import brentq

#: Speed [m/s] that smooths the upwind flux splitting at v = 0 (v+ >= 0 >= v- for every v, so
#: the split stays dissipative). At rest it leaves a numerical dissipation of rate ~v_0/h ~ 2e-6
#: 1/s, far below the slowest element's relaxation rate k_4/c_4 ~ 0.1 1/s, so the static state
#: is unaffected; the right-hand side is Lipschitz in v and smooth for |v| >> v_0.
UPWIND_SMOOTHING_M_PER_S = 1e-9

#: Range declared for the force outputs [N] (FMI min/max; far above any contact force here).
F_MAX_N = 1e4

#: Length scale of the state scaling: states are element deflections in mm.
STATE_SCALE_M = 1e-3


#: Largest ``grid_stretch``: at beta = 8 the centre cell is 2 beta / sinh(beta) ~ 1/100 of the
#: uniform width, far finer than any contact of the project (half-width >= 1 mm).
MAX_GRID_STRETCH = 8.0

#: Grid of the Tissue FMU and of the interaction experiments' native reference.
#: Stretched towards s = 0 (where every contact is centred): 60 cells with beta = 3 put cells of
#: 0.125 mm at the centre, growing to ~ 2 beta / n_cells = 10 % of |s| beyond |s| ~ 1.3 mm, so
#: the 1 N contact with Table I's eta read as tau (0.08 mm deep, front edge at 1.4 mm) spans 10
#: cells from the centre instead of 3.5 (5 N: 22 instead of 13). Measured against the steady
#: solver at 1 N, 50 mm/s: drag -3.9 % (uniform: -14.3 %); at 1-5 N, 10-100 mm/s, both eta
#: readings, within 4 % (tests/test_tissue.py). Same number of states as the uniform 60 cells.
#: The default of TissueParams stays uniform (the Plant's 40-cell bed uses it).
TISSUE_FMU_GRID = {"n_cells": 60, "grid_stretch": 3.0}


def inner_faces_m(radius_m: float, n_cells: int, stretch: float) -> np.ndarray:
    """The ``n_cells + 1`` faces on [-r, r] [m]: uniform at ``stretch`` = 0, else
    ``r sinh(beta xi) / sinh(beta)`` at uniform xi in [-1, 1] (beta = ``stretch``).

    The sinh map is smooth and its cell widths vary by the factor ``exp(beta * 2/n)`` at most
    from one cell to the next, so the second-order upwind scheme (linear extrapolation on the
    actual non-uniform positions) keeps its order; the width is ~ ``(2 beta / n) *
    sqrt(s^2 + (r / sinh beta)^2)``: uniform near the centre, proportional to |s| further out.
    """
    if stretch == 0:
        return np.linspace(-radius_m, radius_m, n_cells + 1)
    xi = np.linspace(-1.0, 1.0, n_cells + 1)
    faces = radius_m * np.sinh(stretch * xi) / math.sinh(stretch)
    faces = 0.5 * (faces - faces[::-1])            # exactly mirror-symmetric about s = 0
    faces[0], faces[-1] = -radius_m, radius_m
    return faces


def _default_chain() -> VoigtChain:
    # The Table I row of the project's nominal normal force (params.yaml export_fmus: 2 N).
    return table1()[2.0]


@dataclass(frozen=True)
class TissueParams:
    """Parameters of the tissue bed under the capsule (SI units; docs/models.md 2.2).

    ``chain`` is the specimen chain (E_i [N/m], eta_i [N.s/m] as fitted on the 20 mm x 20 mm
    specimens); the bed uses ``k_i = E_i / A0``, ``c_i = eta_i / A0``. ``penalty_factor`` is the
    contact penalty stiffness over the bed's static stiffness ``1 / sum_i(1/k_i)``; the penalty
    layer's compliance adds ``1 / penalty_factor`` to the bed's static compliance.

    Grid: ``n_cells`` cells on [-r, r], uniform at ``grid_stretch`` = 0 (the default 60,
    h = 0.42 mm, keeps the depth for a given normal force within 1 % and the pressure drag
    within 2.6 % of the steady solver for 1-5 N and 10-100 mm/s with Table I's eta in kN.s/m,
    but misses the 1 N drag by 14 % with eta read as tau in s, where the contact is 0.08 mm
    deep), else stretched towards s = 0 (:func:`inner_faces_m`; ``TISSUE_FMU_GRID``, the Tissue
    FMU's, is 60 cells at beta = 3), plus ``n_outer_cells`` growing cells on each side out to
    ``half_width_m`` = S. ``n_slices`` pan slices (1: linear motion only). ``upwind_order`` 2
    (default) or 1. ``friction_smoothing_speed_m_per_s`` is the speed of the static friction
    peak; ``contact_smoothing_Pa`` the pressure over which the penalty's max(., 0) is rounded.
    """

    chain: VoigtChain = field(default_factory=_default_chain)
    radius_m: float = 0.0125
    length_m: float = 0.080
    n_cells: int = 60
    n_outer_cells: int = 4
    half_width_m: float = 0.025
    penalty_factor: float = 1000.0
    mu_static: float = 0.1
    mu_dynamic: float = 0.075
    friction_smoothing_speed_m_per_s: float = 1e-3
    fluid_viscosity_Pa_s: float = 1e-3
    fluid_film_m: float = 10e-6
    n_slices: int = 4
    contact_smoothing_Pa: float = 1.0
    upwind_order: int = 2
    grid_stretch: float = 0.0

    def __post_init__(self):
        if not isinstance(self.chain, VoigtChain):
            raise ParameterError(f"TissueParams.chain must be a VoigtChain, got "
                                 f"{type(self.chain).__name__}")

        def positive(name):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ParameterError(f"TissueParams.{name} must be finite and > 0, got {value!r}")

        for name in ("radius_m", "length_m", "half_width_m", "friction_smoothing_speed_m_per_s",
                     "fluid_film_m", "contact_smoothing_Pa"):
            positive(name)
        for name in ("mu_static", "mu_dynamic", "fluid_viscosity_Pa_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ParameterError(f"TissueParams.{name} must be finite and >= 0, got {value!r}")
        if self.mu_dynamic > self.mu_static:
            raise ParameterError(f"TissueParams.mu_dynamic ({self.mu_dynamic}) must not exceed "
                                 f"mu_static ({self.mu_static})")
        if not (isinstance(self.penalty_factor, (int, float)) and math.isfinite(self.penalty_factor)
                and self.penalty_factor >= 50):
            raise ParameterError(f"TissueParams.penalty_factor must be >= 50 (penalty stiffness "
                                 f"over the bed's static stiffness), got {self.penalty_factor!r}")
        for name, least in (("n_cells", 3), ("n_outer_cells", 1), ("n_slices", 1)):
            value = getattr(self, name)
            if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool)
                    and value >= least):
                raise ParameterError(f"TissueParams.{name} must be an integer >= {least}, "
                                     f"got {value!r}")
        if isinstance(self.grid_stretch, bool) or not isinstance(self.grid_stretch, (int, float)) \
                or not 0 <= self.grid_stretch <= MAX_GRID_STRETCH:
            raise ParameterError(f"TissueParams.grid_stretch must be a number in [0, "
                                 f"{MAX_GRID_STRETCH:g}] (0: uniform cells), got "
                                 f"{self.grid_stretch!r}")
        if self.upwind_order not in (1, 2):
            raise ParameterError(f"TissueParams.upwind_order must be 1 or 2, got "
                                 f"{self.upwind_order!r}")
        if not self.half_width_m > self.radius_m:
            raise ParameterError(f"TissueParams.half_width_m ({self.half_width_m} m) must exceed "
                                 f"the capsule radius ({self.radius_m} m)")

    # --- derived quantities (SI) -------------------------------------------------------------
    @property
    def k_Pa_per_m(self) -> tuple[float, ...]:
        """Per-area element stiffnesses ``k_i = E_i / A0`` [Pa/m]."""
        return tuple(E / SPECIMEN_AREA_M2 for E in self.chain.stiffness_N_per_m)

    @property
    def c_Pa_s_per_m(self) -> tuple[float, ...]:
        """Per-area element viscosities ``c_i = eta_i / A0`` [Pa.s/m]."""
        return tuple(eta / SPECIMEN_AREA_M2 for eta in self.chain.viscosity_Ns_per_m)

    @property
    def static_bed_stiffness_Pa_per_m(self) -> float:
        return 1.0 / sum(1.0 / k for k in self.k_Pa_per_m)

    @property
    def penalty_stiffness_Pa_per_m(self) -> float:
        return self.penalty_factor * self.static_bed_stiffness_Pa_per_m

    def cell_faces_m(self) -> np.ndarray:
        """Faces of the grid on [-S, S] [m]: ``n_cells`` cells on [-r, r] (where contact can
        occur; uniform, or stretched by ``grid_stretch``, see :func:`inner_faces_m`) and
        ``n_outer_cells`` cells on each side in (r, S], growing geometrically from the outermost
        inner width (they only carry the undisturbed tissue ahead and the recovery behind)."""
        r, S, n, n_out = self.radius_m, self.half_width_m, self.n_cells, self.n_outer_cells
        inner = inner_faces_m(r, n, self.grid_stretch)
        h = 2.0 * r / n if self.grid_stretch == 0 else inner[-1] - inner[-2]
        span = S - r
        if abs(span - n_out * h) <= 1e-12 * S:
            widths = np.full(n_out, h)
        else:  # h (q + q^2 + ... + q^n_out) = S - r, solved for the growth ratio q
            def excess(q):
                return h * sum(q ** m for m in range(1, n_out + 1)) - span
            lo, hi = (1e-6, 1.0) if span < n_out * h else (1.0, 2.0)
            while excess(hi) < 0:
                hi *= 2.0
            q = brentq(excess, lo, hi, xtol=1e-14)
            widths = h * q ** np.arange(1, n_out + 1)
        outer = r + np.cumsum(widths)
        outer[-1] = S
        return np.concatenate([-outer[::-1], inner, outer])

    def cell_centres_m(self) -> np.ndarray:
        f = self.cell_faces_m()
        return 0.5 * (f[1:] + f[:-1])

    def cell_widths_m(self) -> np.ndarray:
        return np.diff(self.cell_faces_m())

    def slice_positions_m(self) -> np.ndarray:
        """Axial positions l [m] of the pan slices: midpoints of n equal parts of [-L/2, L/2]."""
        n = self.n_slices
        return -self.length_m / 2 + self.length_m / n * (np.arange(n) + 0.5)


def _smooth_pos(x, eps):
    """``max(x, 0)`` smoothed over |x| ~ eps: ``(x + sqrt(x^2 + eps^2)) / 2``."""
    return 0.5 * (x + ca.sqrt(x * x + eps * eps))


def friction_coefficient(v, mu_s, mu_d, v_t):
    """Smooth Coulomb friction with static peak (Brown and McPhee, J. Comput. Nonlinear Dyn. 2016).

    ``mu(v) = mu_d tanh(4 v/v_t) + (mu_s - mu_d) (v/v_t) / (((v/v_t)^2)/4 + 3/4)^2``: odd in v,
    0 at v = 0, peaks at mu_s at |v| = v_t, tends to mu_d for |v| >> v_t. Works on floats and SX.
    """
    z = v / v_t
    tanh = ca.tanh if isinstance(v, (ca.SX, ca.MX)) else np.tanh
    return mu_d * tanh(4.0 * z) + (mu_s - mu_d) * z / (0.25 * z * z + 0.75) ** 2


def _grid(params: TissueParams):
    """Cell faces, centres, widths [m], which cells lie under the capsule, the cell means of
    ``r - sqrt(r^2 - s^2)`` (so that ``mean z_c = delta - drop``) and the cell integrals of
    ``dz_c/ds``."""
    r = params.radius_m
    faces = params.cell_faces_m()
    s = 0.5 * (faces[1:] + faces[:-1])
    dx = np.diff(faces)
    # only cells lying wholly under the capsule (|s| <= r) can touch it
    in_reach = (np.abs(faces[:-1]) <= r * (1 + 1e-12)) & (np.abs(faces[1:]) <= r * (1 + 1e-12))
    f_cl = np.clip(faces, -r, r)
    drop_face = r - np.sqrt(r * r - f_cl * f_cl)
    G = 0.5 * (f_cl * np.sqrt(r * r - f_cl * f_cl) + r * r * np.arcsin(f_cl / r))
    drop = r - np.diff(G) / dx                      # exact cell mean of the circle
    slope_int = -np.diff(drop_face)
    return faces, s, dx, in_reach, drop, slope_int


def static_state(params: TissueParams, delta_m: float) -> np.ndarray:
    """The model's states [mm] in static equilibrium at indentation ``delta_m`` (v = omega = 0).

    Every dashpot has relaxed, so each element carries the cell's pressure, ``u_i = p / k_i``, and
    the penalty layer is in series with the bed: ``p = max(mean z_c, 0) / (sum 1/k_i + 1/k_pen)``
    (the contact smoothing of ``contact_smoothing_Pa`` is left out). Use it as a consistent start
    (x0) instead of an indentation step into undeformed tissue, which the chain, having no
    instantaneous spring, can only meet with the penalty stiffness (a force spike).
    """
    _, _, _, in_reach, drop, _ = _grid(params)
    k = np.array(params.k_Pa_per_m)
    p = np.where(in_reach, np.clip(delta_m - drop, 0.0, None), 0.0) \
        / (np.sum(1.0 / k) + 1.0 / params.penalty_stiffness_Pa_per_m)
    one_slice = np.concatenate([p / k_i for k_i in k]) / STATE_SCALE_M
    return np.tile(one_slice, params.n_slices)


def chain_parameter_names(n_elements: int) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The FMI names of the chain's parameters, ``(tissue.E1.., tissue.eta1..)`` [N/m], [N.s/m]:
    the Tissue model's, the Plant's and their FMUs'."""
    return (tuple(f"tissue.E{i}" for i in range(1, n_elements + 1)),
            tuple(f"tissue.eta{i}" for i in range(1, n_elements + 1)))


def chain_start_values(chain: VoigtChain) -> dict[str, float]:
    """``{"tissue.E1": .., "tissue.eta1": ..}`` [N/m], [N.s/m]: the start values that put
    ``chain`` into a Tissue or Plant model or FMU."""
    E_names, eta_names = chain_parameter_names(chain.n_elements)
    values = {n: float(E) for n, E in zip(E_names, chain.stiffness_N_per_m)}
    values.update({n: float(eta) for n, eta in zip(eta_names, chain.viscosity_Ns_per_m)})
    return values



def _upwind_weights(s, dx, faces):
    """Weights of the second-order upwind (MUSCL kappa = -1) face values on the non-uniform
    grid: the face value is the upwind cell's value extrapolated linearly from the next upwind
    cell. Ghost cells (two at each end, the end width repeated) hold u = 0: undisturbed tissue
    far ahead. Returns (beta_R for v > 0, beta_L for v < 0), one per face."""
    N = len(s)
    xg = np.concatenate([[s[0] - 2 * dx[0], s[0] - dx[0]], s, [s[-1] + dx[-1], s[-1] + 2 * dx[-1]]])
    fidx = np.arange(N + 1)                         # face f lies between cells f-1 and f
    # v > 0: upwind cell of face f is cell f (padded index f+2), next upwind f+1 (f+3)
    beta_R = (xg[fidx + 2] - faces) / (xg[fidx + 3] - xg[fidx + 2])
    # v < 0: upwind cell of face f is cell f-1 (padded f+1), next upwind f-2 (padded f)
    beta_L = (faces - xg[fidx + 1]) / (xg[fidx + 1] - xg[fidx])
    return beta_R, beta_L


def _contact_edges(s, gap_in, in_reach):
    """Front and back contact edges (s_F, s_B) [m] of one slice: where the gap g = z_c - w
    changes sign between neighbouring cells. In contact g ~ p/k_pen ~ 0, so the zero is found
    by extrapolating the open gap linearly from the two cells outside contact (exact for the
    flat surface ahead, clamped to the pair of cells that brackets the edge)."""
    sF, sB = ca.SX(0), ca.SX(0)
    reach = [j for j in range(len(s)) if in_reach[j]]
    for n_pair in range(len(reach) - 1):     # left to right: the last front edge wins
        a, b = reach[n_pair], reach[n_pair + 1]
        ga, gb = gap_in[a], gap_in[b]
        cross = s[a] + (s[b] - s[a]) * ga / (ga - gb + 1e-300)
        if n_pair + 2 < len(reach):
            gc = gap_in[reach[n_pair + 2]]
            den = gc - gb
            extra = s[b] - gb * (s[reach[n_pair + 2]] - s[b]) / ca.if_else(den < 0, den, -1.0)
            cross = ca.if_else(den < 0, ca.fmax(s[a], ca.fmin(s[b], extra)), cross)
        sF = ca.if_else(ca.logic_and(ga > 0, gb <= 0), cross, sF)
    for n_pair in reversed(range(len(reach) - 1)):  # right to left: the last back edge wins
        a, b = reach[n_pair], reach[n_pair + 1]
        ga, gb = gap_in[a], gap_in[b]
        cross = s[a] + (s[b] - s[a]) * ga / (ga - gb - 1e-300)
        if n_pair >= 1:
            gz = gap_in[reach[n_pair - 1]]
            den = gz - ga
            extra = s[a] + ga * (s[a] - s[reach[n_pair - 1]]) / ca.if_else(den < 0, den, -1.0)
            cross = ca.if_else(den < 0, ca.fmax(s[a], ca.fmin(s[b], extra)), cross)
        sB = ca.if_else(ca.logic_and(ga <= 0, gb > 0), cross, sB)
    # contact reaching the outermost cells under the capsule: the edge is that cell
    g_first, g_last = gap_in[reach[0]], gap_in[reach[-1]]
    sF = ca.if_else(g_last > 0, s[reach[-1]], sF)
    sB = ca.if_else(g_first > 0, s[reach[0]], sB)
    return sF, sB


def _tissue_variables(params: TissueParams):
    """The Tissue model's inputs, parameters and outputs (names, units, ranges, starts)."""
    n_el = params.chain.n_elements
    r, L = params.radius_m, params.length_m
    inputs = (
        Variable("tissue.delta", "m", "indentation of the capsule into the wall: capsule top "
                 "above the undeformed wall surface", min=-r, max=r, start=0.0),
        Variable("tissue.v", "m/s", "sliding speed of the capsule relative to the tissue, "
                 "positive in +s", min=-1.0, max=1.0, start=0.0),
        Variable("tissue.omega", "rad/s", "pan rate of the capsule about the wall normal",
                 min=-20.0, max=20.0, start=0.0),
    )
    E_names, eta_names = chain_parameter_names(n_el)
    pars = tuple(
        Variable(E_names[i], "N/m", f"spring stiffness E{i + 1} of Voigt element {i + 1} "
                 f"(specimen value; per area E/A0 with A0 = {SPECIMEN_AREA_M2} m2)",
                 min=1.0, max=1e9, start=params.chain.stiffness_N_per_m[i])
        for i in range(n_el)) + tuple(
        Variable(eta_names[i], "N.s/m", f"dashpot viscosity eta{i + 1} of Voigt element "
                 f"{i + 1} (specimen value; per area eta/A0)",
                 min=1e-3, max=1e9, start=params.chain.viscosity_Ns_per_m[i])
        for i in range(n_el)) + (
        Variable("tissue.mu_static", "1", "static (peak) Coulomb friction coefficient",
                 min=0.0, max=2.0, start=params.mu_static),
        Variable("tissue.mu_dynamic", "1", "dynamic (sliding) Coulomb friction coefficient",
                 min=0.0, max=2.0, start=params.mu_dynamic),
        Variable("tissue.mu_f", "Pa.s", "viscosity of the peritoneal fluid film (Eq. 3)",
                 min=0.0, max=10.0, start=params.fluid_viscosity_Pa_s),
        Variable("tissue.h_f", "m", "thickness of the peritoneal fluid film (Eq. 3)",
                 min=1e-9, max=1e-2, start=params.fluid_film_m),
    )
    outputs = (
        Variable("tissue.F_n", "N", "normal force of the tissue on the capsule (Eq. 4, y)",
                 min=0.0, max=F_MAX_N),
        Variable("tissue.F_p", "N", "pressure drag (Eq. 4, x), positive against motion in +s",
                 min=-F_MAX_N, max=F_MAX_N),
        Variable("tissue.F_f", "N", "Coulomb friction, smoothed at v = 0, positive against "
                 "motion in +s", min=-F_MAX_N, max=F_MAX_N),
        Variable("tissue.F_s", "N", "fluid shear of the peritoneal film (Eq. 3), positive "
                 "against motion in +s", min=-F_MAX_N, max=F_MAX_N),
        Variable("tissue.F_x", "N", "total horizontal resisting force F_p + F_f + F_s, "
                 "positive against motion in +s", min=-F_MAX_N, max=F_MAX_N),
        Variable("tissue.T", "N.m", "pan torque of the tissue on the capsule, sum over slices "
                 "of l * F_x, positive against omega > 0", min=-F_MAX_N * L, max=F_MAX_N * L),
        Variable("tissue.s_F", "m", "front (+s) contact edge, mean over pan slices",
                 min=-r, max=r),
        Variable("tissue.s_B", "m", "back (-s) contact edge, mean over pan slices",
                 min=-r, max=r),
        Variable("tissue.theta_F", "rad", "front contact angle asin(s_F/r)",
                 min=-math.pi / 2, max=math.pi / 2),
        Variable("tissue.theta_B", "rad", "back contact angle asin(-s_B/r)",
                 min=-math.pi / 2, max=math.pi / 2),
        Variable("tissue.arc", "m", "contact arc length r (theta_F + theta_B), what the ribbon "
                 "potentiometers measure", min=0.0, max=math.pi * r),
    )
    return inputs, pars, outputs


def element_rates(U, P, k, c, v_plus, v_minus, dx, beta_R, beta_L, upwind_order: int):
    """d/dt of the element deflections U (cells x elements, [m]) of one slice: the tissue
    streaming backwards under the capsule, ``v du/ds`` (upwind of order ``upwind_order``:
    1, or 2 = MUSCL kappa = -1 with the weights of :func:`_upwind_weights`), plus each
    element's Voigt law under the cell pressure P [Pa], ``(p - k_i u_i) / c_i``."""
    N, n_el = U.shape
    Kr = ca.repmat(k.T, N, 1)
    Cr = ca.repmat(c.T, N, 1)
    pad = ca.vertcat(ca.SX.zeros(2, n_el), U, ca.SX.zeros(2, n_el))  # ghosts: 0 far ahead
    if upwind_order == 1:
        face_R = pad[2:N + 3, :]                 # v > 0: upwind cell is the one at +s
        face_L = pad[1:N + 2, :]                 # v < 0: upwind cell is the one at -s
    else:
        bR, bL = ca.DM(beta_R), ca.DM(beta_L)
        face_R = pad[2:N + 3, :] + (pad[2:N + 3, :] - pad[3:N + 4, :]) * ca.repmat(bR, 1, n_el)
        face_L = pad[1:N + 2, :] + (pad[1:N + 2, :] - pad[0:N + 1, :]) * ca.repmat(bL, 1, n_el)
    inv_dx = ca.repmat(ca.DM(1.0 / dx), 1, n_el)
    return ((v_plus * (face_R[1:, :] - face_R[:-1, :])
             + v_minus * (face_L[1:, :] - face_L[:-1, :])) * inv_dx
            + (ca.repmat(P, 1, n_el) - U * Kr) / Cr)


def tissue_parameter_symbols(n_el: int):
    """The run-time parameters of a tissue model, in the order of ``_tissue_variables``:
    (their vector, (E, eta, mu_s, mu_d, mu_f, h_f), (k, c) the per-area stiffnesses and
    viscosities of the chain, k_i = E_i / A0, c_i = eta_i / A0)."""
    E = ca.SX.sym("E", n_el)
    eta = ca.SX.sym("eta", n_el)
    mu_s, mu_d = ca.SX.sym("mu_s"), ca.SX.sym("mu_d")
    mu_f, h_f = ca.SX.sym("mu_f"), ca.SX.sym("h_f")
    p_sym = ca.vertcat(E, eta, mu_s, mu_d, mu_f, h_f)
    return p_sym, (E, eta, mu_s, mu_d, mu_f, h_f), (E / SPECIMEN_AREA_M2, eta / SPECIMEN_AREA_M2)


def element_states(params: TissueParams, m: int, s, what: str, meaning: str) -> list:
    """The state variables of slice ``m``'s element deflections (mm, element-major, then
    cell), described as ``what`` of each element at each cell, then ``meaning``."""
    M, r = params.n_slices, params.radius_m
    prefix = "tissue." if M == 1 else f"tissue.slice{m + 1}."
    where = "" if M == 1 else (f" of slice {m + 1} (axial position "
                               f"{params.slice_positions_m()[m] * 1e3:.1f} mm)")
    return [Variable(f"{prefix}u{i + 1}[{j + 1}]", "mm",
                     f"{what} of Voigt element {i + 1} at cell {j + 1} (s = {s[j] * 1e3:.3f} mm)"
                     f"{where}{meaning}, in mm", min=-1e3 * r * 4, max=1e3 * r * 4, start=0.0,
                     nominal=1.0)
            for i in range(params.chain.n_elements) for j in range(len(s))]


class SliceForces:
    """The contact pressure's forces on the capsule, slice by slice, summed (docs/models.md 2.2):
    normal force, pressure drag (Eq. 4), Coulomb friction, fluid shear (Eq. 3), horizontal
    force and pan torque, and the mean contact edges and angles: the outputs of every tissue
    model whose pressure acts on the cells of ``s`` (this bed, the bonded layer)."""

    def __init__(self, params: TissueParams, s, dx, in_reach, slope_int, mu_s, mu_d, mu_f, h_f):
        self.params, self.s, self.dx, self.in_reach, self.slope_int = (params, s, dx, in_reach,
                                                                       slope_int)
        self.mu = (mu_s, mu_d, mu_f, h_f)
        self.L_slice = params.length_m / params.n_slices
        self.Fn = self.Fp = self.Ff = self.Fs = self.Fx = self.T = 0
        self.sF = self.sB = 0

    def add(self, P, gap_in, v_m, l_m) -> None:
        """One slice at axial position ``l_m`` [m] moving at ``v_m`` [m/s] across the capsule,
        its cell pressures ``P`` [Pa] and gaps ``gap_in`` (None out of reach)."""
        r, L_slice = self.params.radius_m, self.L_slice
        mu_s, mu_d, mu_f, h_f = self.mu
        Fn = L_slice * ca.dot(P, ca.DM(self.dx))
        Fp = -L_slice * ca.dot(P, ca.DM(self.slope_int))
        sF, sB = _contact_edges(self.s, gap_in, self.in_reach)
        thF = ca.asin(sF / r)
        thB = ca.asin(-sB / r)
        Ff = friction_coefficient(v_m, mu_s, mu_d,
                                  self.params.friction_smoothing_speed_m_per_s) * Fn
        # Eq. 3: L int_{-theta_B}^{theta_F} mu_f v cos^2(theta)/h_f r dtheta
        arc_int = r * (0.5 * (thF + thB) + 0.25 * (ca.sin(2 * thF) + ca.sin(2 * thB)))
        Fs = L_slice * mu_f * v_m / h_f * arc_int
        Fx = Fp + Ff + Fs
        self.Fn += Fn
        self.Fp += Fp
        self.Ff += Ff
        self.Fs += Fs
        self.Fx += Fx
        self.T += l_m * Fx
        self.sF += sF
        self.sB += sB

    def outputs(self):
        """The output vector in the order of ``_tissue_variables``' outputs."""
        M, r = self.params.n_slices, self.params.radius_m
        sF_mean, sB_mean = self.sF / M, self.sB / M
        thF, thB = ca.asin(sF_mean / r), ca.asin(-sB_mean / r)
        return ca.vertcat(self.Fn, self.Fp, self.Ff, self.Fs, self.Fx, self.T, sF_mean,
                          sB_mean, thF, thB, r * (thF + thB))


def build_tissue(params: TissueParams | None = None) -> ComponentModel:
    """The tissue bed under the capsule as an explicit ODE (docs/models.md 2.2); see the module doc."""
    params = TissueParams() if params is None else params
    n_el = params.chain.n_elements
    M = params.n_slices
    r = params.radius_m
    faces, s, dx, in_reach, drop, slope_int = _grid(params)
    N = len(s)
    ls = params.slice_positions_m()
    # second-order upwind (MUSCL kappa = -1) on the non-uniform grid: the face value is the
    # upwind cell's value extrapolated linearly from the next upwind cell. Ghost cells (two at
    # each end, the end width repeated) hold u = 0: undisturbed tissue far ahead.
    beta_R, beta_L = _upwind_weights(s, dx, faces)
    # inputs
    delta = ca.SX.sym("delta")
    v = ca.SX.sym("v")
    omega = ca.SX.sym("omega")
    u_sym = ca.vertcat(delta, v, omega)
    p_sym, (_, _, mu_s, mu_d, mu_f, h_f), (k, c) = tissue_parameter_symbols(n_el)
    k_static = 1.0 / ca.sum1(1.0 / k)
    k_pen = params.penalty_factor * k_static
    p_eps = params.contact_smoothing_Pa

    x_blocks, ode_blocks = [], []
    forces = SliceForces(params, s, dx, in_reach, slope_int, mu_s, mu_d, mu_f, h_f)
    states = []
    for m in range(M):
        v_m = v + omega * ls[m]
        v0 = UPWIND_SMOOTHING_M_PER_S
        v_abs = ca.sqrt(v_m * v_m + v0 * v0)
        v_plus, v_minus = 0.5 * (v_m + v_abs), 0.5 * (v_m - v_abs)
        xs = ca.SX.sym(f"x{m}", N, n_el)          # scaled deflections [mm], cells x elements
        U = xs * STATE_SCALE_M                     # [m]
        w = ca.sum2(U)                             # surface deflection per cell [m]
        gap_in = [None] * N
        p_cells = []
        for j in range(N):
            if in_reach[j]:
                g = delta - drop[j] - w[j]
                gap_in[j] = g
                p_cells.append(_smooth_pos(k_pen * g, p_eps))
            else:
                p_cells.append(ca.SX(0))
        P = ca.vertcat(*p_cells)                   # contact pressure per cell [Pa]
        dU = element_rates(U, P, k, c, v_plus, v_minus, dx, beta_R, beta_L,
                           params.upwind_order)
        x_blocks.append(ca.vec(xs))               # column-major: element 1 cells 1..N, then 2 ...
        ode_blocks.append(ca.vec(dU / STATE_SCALE_M))
        states += element_states(params, m, s, "deflection", "")

        forces.add(P, gap_in, v_m, ls[m])

    y = forces.outputs()
    x = ca.vertcat(*x_blocks)
    ode = ca.vertcat(*ode_blocks)

    inputs, pars, outputs = _tissue_variables(params)
    return ComponentModel(
        name="Tissue", x=x, u=u_sym, p=p_sym, ode=ode, y=y, states=tuple(states), inputs=inputs,
        parameters=pars, outputs=outputs,
        description="Viscoelastic Winkler bed of abdominal-wall tissue under a sliding and "
                    "panning capsule (docs/models.md 2.2; Eqs. 2-4 of the seed paper)",
        # 1 s at the start values (no indentation); the README's slide runs 1 s
        metadata={"params": params, "cell_centres_m": s, "cell_widths_m": dx,
                  "default_experiment": default_experiment(1.0, 0.01),
                  "slice_positions_m": ls, "state_scale_m": STATE_SCALE_M,
                  "state_layout": "slice-major, then element-major, then cell"},
    )
