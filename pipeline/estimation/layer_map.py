"""The layer's elastic contact maps for the insertion estimator: depth -> creep variable, -> arc.

Correspondence principle (docs/models.md 2.10: one Poisson's ratio, so the layer's stiffness
at every instant is one unit-modulus operator times the chain): while the contact grows (a
monotone load: the creep test at insertion), the normal force of the rigid cylinder is
``F(t) = int G(t - tau) d g_H(delta(tau))`` with g_H the layer's unit-modulus elastic
force-indentation curve on a wall H, and its contact is the elastic one at delta(t). Written
with the chain of Eq. (1): the *specimen-equivalent displacement*

    u_H(delta) = F_static(delta) * sum_i 1 / E_i       [m]

(the relaxed force of the chain times its static compliance: the same for every chain, since
the relaxed force is g_H times the relaxed modulus) obeys the chain under the measured force,
``d d_i/dt = (F - E_i d_i) / eta_i``, ``u_H(delta(t)) = sum_i d_i`` -- the Winkler bed's
estimation model with the segment area ``L A_seg / A0`` replaced by u_H. The contact arc is
the elastic contact's at delta, ``arc_H(delta)``.

Both maps come from the layer model's own static contact (:func:`static_state`, the penalty
contact at relaxed equilibrium) on a fine uniform grid (``ESTIMATOR_GRID``: 0.125 mm cells
under the capsule) at every thickness of the layer's grid (``THICKNESS_GRID_M``), once per
process, on the indentation grid ``DELTA_GRID_M``; a wall between them gets the maps
interpolated with the layer's own cardinal splines in log H (``thickness_weights``). The
contact edge between two cells comes from the gaps of the first two cells out of contact,
which grow like distance^(3/2) from the edge (:func:`edge_from_gaps_m`), so the arc is smooth
in delta rather than a staircase of cell widths.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
from lapcam.models.errors import ParameterError
from lapcam.models.parameters import VoigtChain

#: The estimator's grid: 200 uniform cells (0.125 mm) on [-r, r], 4 outer cells each side.
ESTIMATOR_GRID = {"n_cells": 200, "grid_stretch": 0.0, "n_outer_cells": 4}
#: Indentations of the maps [m]: 0.02 mm (a 0.5 mm wide contact) to 3 mm.
DELTA_GRID_M = tuple(np.geomspace(2e-5, 3e-3, 40))
#: Degree of the polynomial in log u that carries log arc in the CasADi model.
ARC_POLY_DEGREE = 6


def edge_from_gaps_m(x_in: float, x1: float, g1: float, x2: float, g2: float) -> float:
    """Contact edge between the last point in contact ``x_in`` and the first out ``x1``, from
    the gaps g1, g2 > 0 at the first two points out (x1, then x2 further out): near the edge of
    an elastic contact whose pressure ends like sqrt(distance) the gap grows like
    distance^(3/2), so ``(g1 / g2)^(2/3) = (x1 - a) / (x2 - a)``; kept within [x_in, x1]."""
    if not (g1 > 0 and g2 > g1):
        return 0.5 * (x_in + x1)
    rho = (g1 / g2) ** (2.0 / 3.0)
    a = (x1 - rho * x2) / (1.0 - rho)
    lo, hi = min(x_in, x1), max(x_in, x1)
    return float(min(max(a, lo), hi))


def contact_arc_m(x_m, gap_m, radius_m: float) -> float:
    """Arc ``r (theta_F + theta_B)`` of a contact on points ``x_m`` (increasing) with gaps
    ``gap_m`` (< 0 in contact), the edges by :func:`edge_from_gaps_m` on each side."""
    x, g = np.asarray(x_m, float), np.asarray(gap_m, float)
    idx = np.flatnonzero(g < 0)
    if not len(idx):
        return 0.0
    j, i = idx.max(), idx.min()
    if j + 2 >= len(x) or i - 2 < 0:
        raise ParameterError("layer map: the contact reaches the end of the grid")
    front = edge_from_gaps_m(x[j], x[j + 1], g[j + 1], x[j + 2], g[j + 2])
    back = edge_from_gaps_m(x[i], x[i - 1], g[i - 1], x[i - 2], g[i - 2])
    return radius_m * (math.asin(min(1.0, front / radius_m))
                       + math.asin(min(1.0, -back / radius_m)))


def estimator_layer_params(template: VoigtChain, radius_m: float, length_m: float):
    """The layer model's parameters on the estimator's grid (one slice, 1 Pa smoothing)."""
    from lapcam.models.plant import default_plant_tissue
    base = default_plant_tissue("layer")
    return replace(base, chain=template, radius_m=radius_m, length_m=length_m, n_slices=1,
                   contact_smoothing_Pa=1.0, **ESTIMATOR_GRID)


def static_contact(params, delta_m: float, K: np.ndarray, active=None):
    """(normal force [N], arc [m], active set) of the layer's relaxed static contact at
    ``delta_m`` (influence K): the penalty contact ``p = k_pen max(z_c - K e, 0)``, ``e = p /
    (h0 k_s)``, by the active-set iteration of :func:`tissue_layer.relaxed_contact` (without
    static_state's Newton polish with the contact smoothing, a few Pa on a contact of
    10^4 Pa), started from ``active`` (the previous indentation's set)."""
    from lapcam.models.tissue import _grid
    from lapcam.models.tissue_layer import relaxed_contact
    _, s, dx, in_reach, _, _ = _grid(params)
    p, A, gap = relaxed_contact(params, delta_m, K, active, settled_or_raise=True)
    gap = -gap                                 # > 0 out of contact
    gap = np.where(in_reach, gap, np.inf)
    gap[A] = -1.0                              # in contact (its gap is -p / k_pen)
    return float(params.length_m * np.dot(p, dx)), contact_arc_m(s, gap, params.radius_m), A


@lru_cache(maxsize=8)
def node_maps(template: VoigtChain, radius_m: float, length_m: float):
    """(thickness grid, [u(delta)], [arc(delta)]) at every thickness of the layer's grid."""
    from lapcam.models.tissue_layer import influence_matrices
    params = estimator_layer_params(template, radius_m, length_m)
    Cs = template.static_compliance_m_per_N
    us, arcs = [], []
    for K in influence_matrices(params):
        F, a, active = [], [], None
        for d in DELTA_GRID_M:
            f_, a_, active = static_contact(params, d, K, active)
            F.append(f_)
            a.append(a_)
        us.append(np.array(F) * Cs)
        arcs.append(np.array(a))
    return params.thickness_grid_m, us, arcs


@dataclass(frozen=True)
class LayerMap:
    """The maps at one wall: ``delta_m`` grid, ``unit_m`` = u_H(delta), ``arc_m`` =
    arc_H(delta) (all increasing), and the log-log polynomial of arc in u for CasADi."""

    thickness_m: float
    delta_m: np.ndarray
    unit_m: np.ndarray
    arc_m: np.ndarray

    def delta_of_unit(self, u):
        return np.interp(np.log(np.maximum(u, 1e-300)), np.log(self.unit_m), self.delta_m)

    def delta_of_arc(self, arc):
        return np.interp(arc, self.arc_m, self.delta_m)

    def arc_of_delta(self, delta):
        return np.interp(delta, self.delta_m, self.arc_m)

    def unit_of_delta(self, delta):
        return np.exp(np.interp(delta, self.delta_m, np.log(self.unit_m)))

    def arc_poly(self) -> np.ndarray:
        """[centre, scale, c_0 .. c_deg]: ``log arc = sum c_k xi^k``, ``xi = (log u - centre) /
        scale``, least squares on the grid."""
        lu, la = np.log(self.unit_m), np.log(self.arc_m)
        centre, scale = 0.5 * (lu[0] + lu[-1]), 0.5 * (lu[-1] - lu[0])
        xi = (lu - centre) / scale
        c = np.polynomial.polynomial.polyfit(xi, la, ARC_POLY_DEGREE)
        return np.concatenate([[centre, scale], c])


def layer_map(template: VoigtChain, radius_m: float, length_m: float,
              thickness_m: float) -> LayerMap:
    """The maps at wall ``thickness_m`` (module docstring)."""
    from lapcam.models.tissue_layer import thickness_weights
    grid, us, arcs = node_maps(template, radius_m, length_m)
    if not grid[0] <= thickness_m <= grid[-1]:
        raise ParameterError(f"layer map: wall {thickness_m * 1e3:.1f} mm outside the layer's "
                             f"thickness grid {grid[0] * 1e3:g}-{grid[-1] * 1e3:g} mm")
    phi = thickness_weights(thickness_m, grid)
    u = np.exp(sum(f * np.log(v) for f, v in zip(phi, us)))
    a = sum(f * v for f, v in zip(phi, arcs))
    return LayerMap(float(thickness_m), np.array(DELTA_GRID_M), u, a)


def estimator_map(config, wall_m: float) -> LayerMap:
    """The maps of the estimator's template (``estimation.template_load_N``) at wall
    ``wall_m``, kept per process: the map at the wall seen at first touch is built when the
    gap is chosen, before the window, and the estimator takes it from there."""
    from lapcam.pipeline.estimation.config import estimator_template
    return _estimator_map(estimator_template(config), float(wall_m))


@lru_cache(maxsize=64)
def _estimator_map(template: VoigtChain, wall_m: float) -> LayerMap:
    from lapcam.models.plant import default_plant_tissue
    tp = default_plant_tissue("layer")
    return layer_map(template, tp.radius_m, tp.length_m, wall_m)
