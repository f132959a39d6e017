"""The paper's balance rig (Section V): the capsule pressed on the tissue by a dead weight.

Physics
-------
The balance setup of Section V holds the capsule on the tissue with a constant normal load (a
dead weight; the beam and the dial-indicator springs cancel, so nothing else acts vertically)
while a servo drives the tissue underneath at constant speed, or the capsule is turned at a
constant rate (pan). The capsule is free to sink vertically; it is held laterally and in yaw,
so its motion relative to the tissue is prescribed. In the tissue model's convention
(:mod:`lapcam.models.tissue`) the indentation delta [m] is positive into the wall and::

    m * d^2(delta)/dt^2 = F_load - F_n - c_y * d(delta)/dt,      m = m_frame + F_load / g

with F_n [N] the tissue's normal force (input ``rig.F_n``, wired from ``tissue.F_n``), F_load
[N] the dead weight (input ``rig.F_load``), m the moving mass (capsule and holder plus the
dead weight's own mass) and c_y [N.s/m] an optional damper (default 0, see below).
The sliding speed is the capsule's speed relative to the tissue, ``v = v_cmd`` (the tissue is
driven at -v_cmd under the fixed capsule; positive v is +s, the tissue model's direction), and
the pan rate ``omega = omega_cmd``.

No damper is added (``c_y = 0``). The bed has no instantaneous spring, so what holds the mass
at high frequency is the contact penalty spring K = k_pen * A_c (A_c the contact area) in
series with the chain's dashpots, which act together as one dashpot C = A_c / sum_i(1/c_i).
A mass on a spring in series with a dashpot has the characteristic equation
``(m/K) s^2 + (m/C) s + 1 = 0``: real roots (no ringing) when ``m K > 4 C^2``
(:func:`ringing_margin`). With eta read as kN*s/m the margin is 1.3 (0.5 N) to 11 (6 N): the
linearised rig + tissue has only real eigenvalues (checked in the tests). With eta read as a
retardation time (dashpots 13x stiffer) the margin falls below 1 at 0.5-4 N and the mass rings
on the penalty spring at 700-950 Hz, decaying within 1-3 ms: an artefact of the penalty layer
(the real chain has no such spring), invisible on a 10 ms output grid. A damper that removed
it would need c_y ~ 2 sqrt(m K) ~ 1e3 N.s/m, which at the early creep rates (mm/s) would carry
a newton of the load and falsify the creep; so none is used. ``c_y`` stays available.

States (scaled: mm and mm/s): ``rig.delta_mm``, ``rig.v_delta_mm_per_s``. Start: delta = 0,
at rest, touching the undeformed tissue: the dead weight is applied at t = 0 (the paper's
indentation step).

Inputs: ``rig.F_load`` [N], ``rig.v_cmd`` [m/s], ``rig.omega_cmd`` [rad/s], ``rig.F_n`` [N].
Outputs (to the Tissue FMU's inputs): ``rig.delta`` [m] -> ``tissue.delta``, ``rig.v`` [m/s]
-> ``tissue.v``, ``rig.omega`` [rad/s] -> ``tissue.omega``; and ``rig.v_delta`` [m/s].
``rig.v`` and ``rig.omega`` pass the commands through (direct feedthrough); ``rig.delta``
depends on the state only, so the loop rig -> tissue -> rig has no algebraic loop.

Independent references (functions here, sharing only the tissue's parameter object):
:func:`static_depth_m` (closed form: delta where the static F_n of
:func:`lapcam.models.tissue_steady.static_normal_force_N` equals F_load) and
:func:`quasi_static_creep` (the sinking under a dead weight with rigid contact, no penalty, no
inertia, on a fine point set: an ODE written without the time-domain model's grid).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
from lapcam.models.base import ComponentModel, Variable
from lapcam.models.errors import ParameterError
from lapcam.models.parameters import SPECIMEN_AREA_M2
from lapcam.models.tissue import F_MAX_N as TISSUE_F_MAX_N
from lapcam.models.tissue_steady import static_normal_force_N
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

#: Declared range of the load and force inputs [N]: the Tissue model's declared range of
#: tissue.F_n (lapcam.models.tissue.F_MAX_N), so that every value the tissue may output is
#: accepted (a stiff solver's trial states can be far off for an instant).
F_MAX_N = TISSUE_F_MAX_N


@dataclass(frozen=True)
class RigParams:
    """Balance-rig parameters (SI units).

    ``frame_mass_kg``: capsule and holder on the balance arm (the paper's capsule: 50 g);
    ``damping_Ns_per_m``: vertical damper c_y (0: none, see the module docstring);
    ``load_N``: start value of the dead weight input ``rig.F_load``;
    ``g_m_per_s2``: gravity, which converts the dead weight into its mass F_load / g;
    ``radius_m``: capsule radius, the range of ``rig.delta`` (must be the tissue's).
    """

    frame_mass_kg: float = 0.050
    damping_Ns_per_m: float = 0.0
    load_N: float = 2.0
    g_m_per_s2: float = 9.81
    radius_m: float = 0.0125

    def __post_init__(self):
        for name in ("frame_mass_kg", "g_m_per_s2", "radius_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ParameterError(f"RigParams.{name} must be finite and > 0, got {value!r}")
        for name in ("damping_Ns_per_m", "load_N"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ParameterError(f"RigParams.{name} must be finite and >= 0, got {value!r}")


def build_rig(params: RigParams | None = None) -> ComponentModel:
    """The "Rig" model: ``m delta'' = F_load - F_n - c_y delta'`` (module docstring)."""
    params = RigParams() if params is None else params
    if not isinstance(params, RigParams):
        raise ParameterError(f"build_rig needs RigParams, got {type(params).__name__}")
    r = params.radius_m
    x = ca.SX.sym("rig_x", 2)
    d_mm, vd_mm = x[0], x[1]
    u = ca.SX.sym("rig_u", 4)
    F_load, v_cmd, omega_cmd, F_n = u[0], u[1], u[2], u[3]
    m_frame, c_y, g = ca.SX.sym("rig.m_frame"), ca.SX.sym("rig.c_y"), ca.SX.sym("rig.g")
    m = m_frame + F_load / g
    ode = ca.vertcat(vd_mm, 1e3 * (F_load - F_n - c_y * 1e-3 * vd_mm) / m)
    y = ca.vertcat(1e-3 * d_mm, v_cmd, omega_cmd, 1e-3 * vd_mm)
    states = (
        Variable("rig.delta_mm", "mm", "indentation of the capsule into the tissue (state, in mm)",
                 min=-1e3 * r, max=1e3 * r, start=0.0, nominal=1.0),
        Variable("rig.v_delta_mm_per_s", "mm/s", "sinking rate d(delta)/dt (state, in mm/s)",
                 min=-1e5, max=1e5, start=0.0, nominal=1.0),
    )
    inputs = (
        Variable("rig.F_load", "N", "dead weight pressing the capsule into the tissue (the "
                 "normal load of the balance setup)", min=0.0, max=F_MAX_N, start=params.load_N,
                 nominal=1.0),
        Variable("rig.v_cmd", "m/s", "commanded speed of the capsule relative to the tissue "
                 "(the tissue is driven at -v_cmd), positive in +s", min=-1.0, max=1.0,
                 start=0.0, nominal=0.01),
        Variable("rig.omega_cmd", "rad/s", "commanded pan rate of the capsule about the "
                 "tissue normal", min=-20.0, max=20.0, start=0.0, nominal=1.0),
        Variable("rig.F_n", "N", "normal force of the tissue on the capsule (from tissue.F_n)",
                 min=-F_MAX_N, max=F_MAX_N, start=0.0, nominal=1.0),
    )
    parameters = (
        Variable("rig.m_frame", "kg", "mass of capsule and holder on the balance arm (the dead "
                 "weight adds F_load/g)", min=1e-4, max=100.0, start=params.frame_mass_kg,
                 nominal=params.frame_mass_kg),
        Variable("rig.c_y", "N.s/m", "vertical damper of the rig (0: none)", min=0.0, max=1e6,
                 start=params.damping_Ns_per_m),
        Variable("rig.g", "m/s2", "gravitational acceleration (mass of the dead weight)",
                 min=1e-3, max=100.0, start=params.g_m_per_s2),
    )
    outputs = (
        Variable("rig.delta", "m", "indentation of the capsule into the tissue (to tissue.delta)",
                 min=-r, max=r, nominal=1e-3),
        Variable("rig.v", "m/s", "sliding speed of the capsule relative to the tissue (to "
                 "tissue.v)", min=-1.0, max=1.0, nominal=0.01),
        Variable("rig.omega", "rad/s", "pan rate of the capsule (to tissue.omega)",
                 min=-20.0, max=20.0, nominal=1.0),
        Variable("rig.v_delta", "m/s", "sinking rate d(delta)/dt", min=-100.0, max=100.0,
                 nominal=1e-3),
    )
    return ComponentModel(
        name="Rig", x=x, u=u, p=ca.vertcat(m_frame, c_y, g), ode=ode, y=y, states=states,
        inputs=inputs, parameters=parameters, outputs=outputs,
        description="Balance rig of the seed paper's Section V: capsule pressed into the tissue "
                    "by a dead weight, free to sink, tissue driven at a prescribed speed or "
                    "capsule panned at a prescribed rate",
        metadata={"params": params})


def compose_rig_tissue(rig: ComponentModel, tissue: ComponentModel) -> ComponentModel:
    """Rig and tissue as one ODE for CasADi-native integration (the master's wiring, symbolic).

    ``tissue.delta = rig.delta``, ``tissue.v = rig.v``, ``tissue.omega = rig.omega``,
    ``rig.F_n = tissue.F_n``. Inputs: ``rig.F_load``, ``rig.v_cmd``, ``rig.omega_cmd``;
    parameters: the rig's then the tissue's; outputs: the rig's then the tissue's.
    """
    rf, tf = rig.function(), tissue.function()
    xr = ca.SX.sym("rt_xr", rig.x.numel())
    xt = ca.SX.sym("rt_xt", tissue.x.numel())
    pr = ca.SX.sym("rt_pr", rig.p.numel())
    pt = ca.SX.sym("rt_pt", tissue.p.numel())
    ext = ca.SX.sym("rt_u", 3)                      # F_load, v_cmd, omega_cmd
    ur = ca.vertcat(ext, 0)
    i_Fn_in = rig.index("inputs", "rig.F_n")
    if i_Fn_in != 3 or ca.depends_on(rig.y, rig.u[i_Fn_in]):
        raise ParameterError("compose_rig_tissue: rig outputs must not depend on rig.F_n")
    _, yr = rf(xr, ur, pr)
    ut = ca.SX.zeros(tissue.u.numel())
    for t_in, r_out in (("tissue.delta", "rig.delta"), ("tissue.v", "rig.v"),
                        ("tissue.omega", "rig.omega")):
        ut[tissue.index("inputs", t_in)] = yr[rig.index("outputs", r_out)]
    xdot_t, yt = tf(xt, ut, pt)
    ur = ca.vertcat(ext, yt[tissue.index("outputs", "tissue.F_n")])
    xdot_r, yr = rf(xr, ur, pr)
    return ComponentModel(
        name="RigTissue", x=ca.vertcat(xr, xt), u=ext, p=ca.vertcat(pr, pt),
        ode=ca.vertcat(xdot_r, xdot_t), y=ca.vertcat(yr, yt), states=rig.states + tissue.states,
        inputs=rig.inputs[:3], parameters=rig.parameters + tissue.parameters,
        outputs=rig.outputs + tissue.outputs,
        description="Rig and tissue composed (native reference of the co-simulation)",
        metadata={"components": [rig.name, tissue.name], "tissue": tissue.metadata})


# ---- independent references ---------------------------------------------------------------

def static_depth_m(tissue_params, load_N: float) -> float:
    """Static indentation [m] under a dead weight: F_load = L A_seg(delta) / sum_i(1/k_i).

    The closed form of the relaxed Winkler bed (all dashpots relaxed, rigid contact), solved for
    delta by brentq; it is the end point of :func:`quasi_static_creep`.
    """
    r = tissue_params.radius_m
    if not load_N > 0:
        raise ParameterError(f"load must be > 0 N, got {load_N}")
    if static_normal_force_N(tissue_params, 0.999 * r) < load_N:
        raise ParameterError(f"load {load_N} N needs an indentation beyond the radius {r} m")
    return brentq(lambda d: static_normal_force_N(tissue_params, d) - load_N, 1e-12, 0.999 * r,
                  xtol=1e-15, rtol=1e-13)


def ringing_margin(tissue_params, rig_params: RigParams, load_N: float) -> float:
    """``m K / (4 C^2)`` at the static contact under ``load_N`` (> 1: the rig does not ring).

    K = k_pen A_c is the penalty spring over the contact area A_c = L * 2a, C = A_c/sum(1/c_i)
    the chain's dashpots in series (module docstring).
    """
    r, L = tissue_params.radius_m, tissue_params.length_m
    d = static_depth_m(tissue_params, load_N)
    area = L * 2.0 * math.sqrt(r * r - (r - d) ** 2)
    K = tissue_params.penalty_stiffness_Pa_per_m * area
    C = area / sum(1.0 / c for c in tissue_params.c_Pa_s_per_m)
    m = rig_params.frame_mass_kg + load_N / rig_params.g_m_per_s2
    return m * K / (4.0 * C * C)


def quasi_static_creep(tissue_params, load_N: float, t_s, n_points: int = 800,
                       rtol: float = 1e-8) -> np.ndarray:
    """Indentation delta(t) [m] under a dead weight applied at t = 0: rigid contact, no inertia.

    Independent of the time-domain model (no penalty layer, no upwind grid, no rig mass): the
    capsule's half-width [0, r) is sampled at ``n_points`` midpoints s_j (symmetric contact).
    A point is in contact once ``delta >= drop_j = r - sqrt(r^2 - s_j^2)``; from then on its
    surface follows the capsule, ``w_j = delta - drop_j``, and its chain ``du_ij/dt = (p_j -
    k_i u_ij)/c_i`` with ``sum_i u_ij = w_j`` gives the pressure
    ``p_j = (d(delta)/dt + sum_i k_i u_ij / c_i) / sum_i(1/c_i)``. The force balance
    ``F_load = 2 L sum_j p_j ds`` (quasi-static: the rig's inertia is neglected) solves for
    d(delta)/dt. A point enters with u = 0 (undeformed before contact); the very first contact
    (delta -> 0, no area) starts with the first sample point just touching; the singular first
    instant (the load on a vanishing area) is passed in microseconds.
    """
    r, L = tissue_params.radius_m, tissue_params.length_m
    k = np.array(tissue_params.chain.stiffness_N_per_m) / SPECIMEN_AREA_M2
    c = np.array(tissue_params.chain.viscosity_Ns_per_m) / SPECIMEN_AREA_M2
    ds = r / n_points
    s = (np.arange(n_points) + 0.5) * ds
    drop = r - np.sqrt(r * r - s * s)
    inv_c_sum = np.sum(1.0 / c)
    n_el = len(k)
    t_s = np.asarray(t_s, dtype=float)

    def rhs(t, y):
        delta = y[0]
        U = y[1:].reshape(n_el, n_points)
        contact = drop <= delta
        n_c = np.count_nonzero(contact)
        relax = (k[:, None] * U / c[:, None]).sum(axis=0)      # sum_i k_i u_ij / c_i
        # F_load = 2 L ds sum_contact (ddelta + relax_j) / inv_c_sum
        ddelta = (load_N * inv_c_sum / (2 * L * ds) - relax[contact].sum()) / max(n_c, 1)
        p = (ddelta + relax) / inv_c_sum
        dU = np.where(contact[None, :], (p[None, :] - k[:, None] * U) / c[:, None], 0.0)
        return np.concatenate([[ddelta], dU.ravel()])

    # start: first point in contact, dashpots carrying the load
    y0 = np.zeros(1 + n_el * n_points)
    y0[0] = drop[0]
    sol = solve_ivp(rhs, (0.0, t_s[-1]), y0, method="RK45", t_eval=t_s, rtol=rtol,
                    atol=1e-12, max_step=max(t_s[-1] / 200, 1e-3))
    if not sol.success:
        raise ParameterError(f"quasi-static creep reference failed: {sol.message}")
    return sol.y[0]
