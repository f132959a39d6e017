"""Independent steady-state reference for the tissue bed under a sliding capsule (docs/models.md 2.2).

Written separately from :mod:`lapcam.models.tissue` (it shares only the parameter object): no
penalty layer, no grid, rigid contact.

Physics
-------
At constant sliding speed v > 0 the bed ``du_i/dt = v du_i/ds + (p - k_i u_i)/c_i`` is steady,
so ``du_i/ds = (k_i u_i - p) / (c_i v)``. Ahead of the capsule p = 0 and u = 0 far ahead, so the
surface ahead is flat (u = 0: the chain has no instantaneous spring and the bed no lateral
coupling) and the front contact edge is geometric: ``z_c(s_F) = 0``, i.e.
``s_F = sqrt(r^2 - (r - delta)^2)``.
In contact the surface follows the capsule, ``w = sum u_i = z_c``; differentiating,
``sum_i du_i/ds = dz_c/ds`` fixes the pressure algebraically::

    p(s) = (sum_i k_i u_i / c_i - v dz_c/ds) / sum_i (1 / c_i).

March from s_F backwards (decreasing s) until p falls to 0: the back edge s_B (the tissue
then leaves the capsule and recovers freely, ``w > z_c`` behind). Forces per Eq. 4::

    F_n = L int_{s_B}^{s_F} p ds,      F_p = -L int_{s_B}^{s_F} p dz_c/ds ds.

At v = 0 (static limit) every dashpot has relaxed: ``p = z_c / sum_i(1/k_i)`` on |s| < s_F and
``F_n = L * A_seg / sum_i(1/k_i)`` with the circular-segment area
``A_seg = r^2 asin(a/r) - a (r - delta)``, a = s_F. For v < 0 the contact is the mirror image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from lapcam.models.errors import ParameterError
from lapcam.models.parameters import SPECIMEN_AREA_M2
from scipy.integrate import solve_ivp
from scipy.optimize import brentq


@dataclass(frozen=True)
class SteadyContact:
    """Steady contact of the bed under a capsule at constant speed (SI units)."""

    delta_m: float          #: indentation
    speed_m_per_s: float    #: sliding speed v
    F_n_N: float            #: normal force (Eq. 4, y)
    F_p_N: float            #: pressure drag (Eq. 4, x), positive against motion in +s
    s_F_m: float            #: +s contact edge
    s_B_m: float            #: -s contact edge
    s_m: np.ndarray         #: positions of the pressure samples, decreasing
    p_Pa: np.ndarray        #: contact pressure at s_m
    u_m: np.ndarray         #: element deflections at s_m, shape (n_elements, len(s_m))
    radius_m: float         #: capsule radius r

    @property
    def theta_F_rad(self) -> float:
        """The paper's front angle asin(s_F / r)."""
        return math.asin(self.s_F_m / self.radius_m)

    @property
    def theta_B_rad(self) -> float:
        """The paper's back angle asin(-s_B / r)."""
        return math.asin(-self.s_B_m / self.radius_m)


def _coefficients(params):
    k = np.array(params.chain.stiffness_N_per_m) / SPECIMEN_AREA_M2
    c = np.array(params.chain.viscosity_Ns_per_m) / SPECIMEN_AREA_M2
    return k, c


def static_normal_force_N(params, delta_m: float) -> float:
    """Closed form of the static limit: ``F_n = L * A_seg(delta) / sum_i(1/k_i)`` [N]."""
    r, L = params.radius_m, params.length_m
    k, _ = _coefficients(params)
    if delta_m <= 0:
        return 0.0
    if delta_m >= r:
        raise ParameterError(f"indentation {delta_m} m must be below the capsule radius {r} m")
    a = math.sqrt(r * r - (r - delta_m) ** 2)
    area = r * r * math.asin(a / r) - a * (r - delta_m)
    return L * area / np.sum(1.0 / k)


def steady_contact(params, delta_m: float, speed_m_per_s: float,
                   rtol: float = 1e-10, atol: float = 1e-16) -> SteadyContact:
    """Steady contact at indentation ``delta_m`` and constant speed ``speed_m_per_s``."""
    r, L = params.radius_m, params.length_m
    k, c = _coefficients(params)
    if not 0 < delta_m < r:
        raise ParameterError(f"indentation must be in (0, r = {r}) m, got {delta_m}")
    v = float(speed_m_per_s)
    a = math.sqrt(r * r - (r - delta_m) ** 2)

    if v == 0.0:
        s = np.linspace(a, -a, 401)
        z = delta_m - (r - np.sqrt(r * r - s * s))
        p = np.clip(z, 0, None) / np.sum(1.0 / k)
        return SteadyContact(delta_m, 0.0, static_normal_force_N(params, delta_m), 0.0, a, -a,
                             s, p, np.outer(1.0 / k, p), r)
    if v < 0:  # mirror image: s -> -s
        m = steady_contact(params, delta_m, -v, rtol, atol)
        return SteadyContact(delta_m, v, m.F_n_N, -m.F_p_N, -m.s_B_m, -m.s_F_m, -m.s_m[::-1],
                             m.p_Pa[::-1], m.u_m[:, ::-1], r)

    inv_c = 1.0 / c
    sum_inv_c = inv_c.sum()

    def slope(s):  # dz_c/ds
        return -s / math.sqrt(r * r - s * s)

    def pressure(s, u):
        return (np.dot(k * inv_c, u) - v * slope(s)) / sum_inv_c

    n = len(k)

    # independent variable sigma = s_F - s (marching backwards); y = [u_1..u_n, Q_n, Q_p]
    def rhs(sigma, y):
        s = a - sigma
        u = y[:n]
        p = pressure(s, u)
        du_dsigma = (p - k * u) * inv_c / v      # = -du/ds
        return np.concatenate([du_dsigma, [p, -p * slope(s)]])

    def p_zero(sigma, y):
        return pressure(a - sigma, y[:n])
    p_zero.terminal = True
    p_zero.direction = -1

    # p -> -inf as s -> -r (dz_c/ds -> +inf), so the event always fires before s = -r
    sigma_end = a + r * (1.0 - 1e-9)
    sol = solve_ivp(rhs, (0.0, sigma_end), np.zeros(n + 2), method="LSODA", events=p_zero,
                    rtol=rtol, atol=atol, dense_output=True)
    if sol.status != 1:
        raise ParameterError(f"steady contact: no back edge found at delta = {delta_m} m, "
                             f"v = {v} m/s ({sol.message})")
    sigma_B = float(sol.t_events[0][0])
    yB = sol.y_events[0][0]
    _check_free_recovery(k, c, v, r, delta_m, a - sigma_B, yB[:n])
    sig = np.linspace(0.0, sigma_B, 401)
    Y = sol.sol(sig)
    s = a - sig
    p = np.array([pressure(si, Y[:n, i]) for i, si in enumerate(s)])
    return SteadyContact(delta_m, v, L * yB[n], L * yB[n + 1], a, a - sigma_B, s, p, Y[:n], r)


def _check_free_recovery(k, c, v, r, delta_m, s_B, u_B):
    """Behind s_B the surface recovers freely, ``du_i/ds = k_i u_i / (c_i v)`` (p = 0); check
    that it stays above the capsule (w >= z_c) down to s = -r, i.e. one contact patch."""
    sol = solve_ivp(lambda sigma, u: -k * u / (c * v), (0.0, s_B + r), u_B, method="LSODA",
                    rtol=1e-10, atol=1e-16, dense_output=True)
    sigma = np.linspace(0.0, (s_B + r) * (1 - 1e-9), 400)[1:]
    s = s_B - sigma
    gap = sol.sol(sigma).sum(axis=0) - (delta_m - (r - np.sqrt(r * r - s * s)))
    if gap.min() < -1e-6 * delta_m:
        raise ParameterError(f"steady contact at delta = {delta_m} m, v = {v} m/s: the tissue "
                             f"touches the capsule again behind the back edge (gap "
                             f"{gap.min():.3e} m); a single contact patch was assumed")


def delta_for_normal_force(params, F_n_N: float, speed_m_per_s: float) -> SteadyContact:
    """The steady contact whose normal force is ``F_n_N`` (brentq on delta in (0, r))."""
    r = params.radius_m
    if not F_n_N > 0:
        raise ParameterError(f"target normal force must be > 0 N, got {F_n_N}")

    def residual(delta):
        return steady_contact(params, delta, speed_m_per_s).F_n_N - F_n_N

    hi = 0.999 * r
    if residual(hi) < 0:
        raise ParameterError(f"normal force {F_n_N} N needs an indentation beyond the capsule "
                             f"radius {r} m")
    delta = brentq(residual, 1e-9 * r, hi, xtol=1e-15, rtol=1e-13)
    return steady_contact(params, delta, speed_m_per_s)
