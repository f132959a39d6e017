"""Magnetic coupling between the external stator and the capsule's rotor magnet (docs/models.md 2.4).

Both magnets are point dipoles with moments along the vertical axis y (positive up, towards
the stator). ``r = (dx, h)`` is the vector from the rotor to the stator: ``dx = x_s - x`` is the
lateral offset [m], ``h`` the vertical centre-to-centre distance [m]. The force that the rotor
(moment m1 = m_r) exerts on the stator (m2 = m_s) is the dipole-dipole formula

    F_on_stator = 3 mu0 / (4 pi |r|^5) * [(m1.r) m2 + (m2.r) m1 + (m1.m2) r
                                          - 5 (m1.r)(m2.r) r / |r|^2]

and the force on the rotor is its opposite (Newton's third law), i.e. minus the gradient of the
interaction energy ``U = -mu0 / (4 pi |r|^3) [3 (m1.r)(m2.r) / |r|^2 - m1.m2]`` with respect to
the rotor's position. With both moments along y it reduces to (rho = |r|)

    F_x = -3 mu0 m_r m_s dx (1 - 5 h^2/rho^2) / (4 pi rho^5)   (towards the stator, small dx)
    F_y = -3 mu0 m_r m_s h (3 - 5 h^2/rho^2) / (4 pi rho^5)    (coaxial: 3 mu0 m_r m_s/(2 pi h^4))

Those are the rotor-side terms ``F_mx``, ``F_my`` of the paper's Eq. (5). Yaw (assumption of
docs/models.md 2.4): a torsional coupling ``T = T_max(h) sin(psi_s - psi)`` with
``T_max(h) = T_ref (h_ref / h)^3``, T_ref = 15 mN.m at h_ref = 51 mm.

A measured stator replaces the dipole: with a table of the coaxial attraction F(h) the vertical
force is the table's CasADi interpolant and the lateral dependence keeps the dipole's shape,
``F(dx, h) = F_dipole(dx, h) * F_table(h) / F_dipole(0, h)`` (exactly the table on the axis).
Outside the table the model does not extrapolate or clip: the forces are NaN (quiet NaN in the
generated C code), the input ``magnet.h`` (and the plant's output ``plant.h``) declares the
table's range as its min/max, and the CasADi-native integrator stops with an error ("NaN
detected for output ode", CV_FIRST_RHSFUNC_ERR). An FMU signals it as follows: setting
``magnet.h`` outside [min, max] is rejected by the exporter's input range check
(fmi3SetFloat64 returns fmi3Error with a log message); inside the composed plant, where h is
computed, the derivatives and forces become NaN, and the exporter's evaluation check turns a
non-finite derivative or output into fmi3Error with a message naming the variable and the time
(lapcam.fmus.wrapper).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
from lapcam.models.base import ComponentModel, Variable, default_experiment
from lapcam.models.errors import ParameterError

#: Vacuum permeability [T.m/A = N/A^2]; 4 pi 1e-7 (the SI-2019 value differs by 5e-10 relative).
MU0_N_PER_A2 = 4.0e-7 * math.pi

TABLE_METHODS = ("bspline", "linear")

#: Declared output ranges (documentation for importers; far beyond any capsule anchoring):
#: |F| <= 1 kN, |T| <= 10 N.m. The dipole model is valid for h in [e_s + e_r, 1 m].
F_MAX_N = 1.0e3
T_MAX_NM = 10.0
H_MAX_DIPOLE_M = 1.0


@dataclass(frozen=True)
class MagnetParams:
    """Stator/rotor magnet pair (docs/models.md 2.4). SI units; lengths in m.

    ``e_r_m``/``e_s_m``: depth of the rotor's/stator's magnet centre in its housing (used by the
    plant: ``h = H + D + e_s + e_r - delta``, and as the least possible h, housings touching).
    ``force_table_h_m``/``force_table_F_N``: optional measured coaxial attraction [N] against
    centre distance h [m] (strictly increasing h, positive forces); when given it replaces the
    dipole force, interpolated with ``force_table_method`` ("bspline" needs >= 4 points,
    "linear" >= 2).
    """

    moment_rotor_A_m2: float = 1.5
    moment_stator_A_m2: float = 18.7
    e_r_m: float = 6.0e-3
    e_s_m: float = 10.0e-3
    torque_max_Nm: float = 15.0e-3
    torque_h_ref_m: float = 51.0e-3
    force_table_h_m: tuple[float, ...] | None = None
    force_table_F_N: tuple[float, ...] | None = None
    force_table_method: str = "bspline"

    def __post_init__(self):
        for name in ("moment_rotor_A_m2", "moment_stator_A_m2", "e_r_m", "e_s_m",
                     "torque_max_Nm", "torque_h_ref_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value <= 0:
                raise ParameterError(f"MagnetParams.{name} must be a finite number > 0, "
                                     f"got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.force_table_method not in TABLE_METHODS:
            raise ParameterError(f"MagnetParams.force_table_method must be one of {TABLE_METHODS}, "
                                 f"got {self.force_table_method!r}")
        h, F = self.force_table_h_m, self.force_table_F_N
        if (h is None) != (F is None):
            raise ParameterError("MagnetParams: force_table_h_m and force_table_F_N must be given "
                                 "together (or neither)")
        if h is None:
            return
        h, F = tuple(float(v) for v in h), tuple(float(v) for v in F)
        object.__setattr__(self, "force_table_h_m", h)
        object.__setattr__(self, "force_table_F_N", F)
        if len(h) != len(F):
            raise ParameterError(f"MagnetParams: force table has {len(h)} h values but {len(F)} "
                                 f"forces")
        n_min = 4 if self.force_table_method == "bspline" else 2
        if len(h) < n_min:
            raise ParameterError(f"MagnetParams: a {self.force_table_method!r} force table needs "
                                 f"at least {n_min} points, got {len(h)}")
        for i, (h_i, F_i) in enumerate(zip(h, F)):
            if not (math.isfinite(h_i) and h_i > 0):
                raise ParameterError(f"MagnetParams.force_table_h_m[{i}] must be finite and > 0 m, "
                                     f"got {h_i}")
            if not (math.isfinite(F_i) and F_i > 0):
                raise ParameterError(f"MagnetParams.force_table_F_N[{i}] must be a finite "
                                     f"attraction > 0 N, got {F_i}")
            if i and not h_i > h[i - 1]:
                raise ParameterError(f"MagnetParams.force_table_h_m must be strictly increasing: "
                                     f"entry {i} ({h_i} m) follows {h[i - 1]} m")

    @property
    def has_table(self) -> bool:
        return self.force_table_h_m is not None

    @property
    def h_min_m(self) -> float:
        """Least valid centre distance [m]: the table's first point, else housings touching."""
        return self.force_table_h_m[0] if self.has_table else self.e_s_m + self.e_r_m

    @property
    def h_max_m(self) -> float:
        """Largest valid centre distance [m]: the table's last point, else 1 m."""
        return self.force_table_h_m[-1] if self.has_table else H_MAX_DIPOLE_M

    def coaxial_force_N(self, h_m: float) -> float:
        """Dipole coaxial attraction ``3 mu0 m_s m_r / (2 pi h^4)`` [N] (not the table)."""
        return 3.0 * MU0_N_PER_A2 * self.moment_stator_A_m2 * self.moment_rotor_A_m2 \
            / (2.0 * math.pi * h_m ** 4)


def _dipole_force_on_rotor(m_r, m_s, dx, h):
    """Rotor force (F_x, F_y) [N] of two y-dipoles, r = (dx, h) from rotor to stator."""
    r = ca.vertcat(dx, h)
    m1 = ca.vertcat(0, m_r)
    m2 = ca.vertcat(0, m_s)
    rho2 = ca.dot(r, r)
    rho = ca.sqrt(rho2)
    m1r, m2r = ca.dot(m1, r), ca.dot(m2, r)
    on_stator = 3.0 * MU0_N_PER_A2 / (4.0 * math.pi * rho ** 5) * (
        m1r * m2 + m2r * m1 + ca.dot(m1, m2) * r - 5.0 * m1r * m2r * r / rho2)
    return -on_stator[0], -on_stator[1]


def build_magnet(params: MagnetParams | None = None) -> ComponentModel:
    """The static "Magnet" model: inputs dx, h, dpsi; outputs F_x, F_y, T (no states).

    Parameters (FMU parameters, start = ``params``): ``magnet.T_ref`` [N.m], ``magnet.h_ref``
    [m], and, for the dipole model, ``magnet.m_r``, ``magnet.m_s`` [A.m2]. The force table, if
    any, is structural (built into the interpolant).
    """
    params = MagnetParams() if params is None else params
    if not isinstance(params, MagnetParams):
        raise ParameterError(f"build_magnet needs MagnetParams, got {type(params).__name__}")
    dx = ca.SX.sym("magnet.dx")
    h = ca.SX.sym("magnet.h")
    dpsi = ca.SX.sym("magnet.dpsi")
    T_ref = ca.SX.sym("magnet.T_ref")
    h_ref = ca.SX.sym("magnet.h_ref")
    parameters = [
        Variable("magnet.T_ref", "N.m", "peak yaw coupling torque at distance h_ref", min=0.0,
                 max=T_MAX_NM, start=params.torque_max_Nm, nominal=params.torque_max_Nm),
        Variable("magnet.h_ref", "m", "distance at which the peak torque is T_ref", min=1e-3,
                 max=H_MAX_DIPOLE_M, start=params.torque_h_ref_m, nominal=params.torque_h_ref_m),
    ]
    p = [T_ref, h_ref]
    if params.has_table:
        h_tab = np.array(params.force_table_h_m)
        F_tab = np.array(params.force_table_F_N)
        table = ca.interpolant("magnet_force_table", params.force_table_method, [h_tab], F_tab)
        # The dipole's shape with unit moments; moments cancel in the ratio to the coaxial force.
        shape_x, shape_y = _dipole_force_on_rotor(1.0, 1.0, dx, h)
        coax = 3.0 * MU0_N_PER_A2 / (2.0 * math.pi * h ** 4)
        inside = ca.logic_and(h >= h_tab[0], h <= h_tab[-1])
        scale = ca.if_else(inside, table(h) / coax, np.nan)
        F_x, F_y = shape_x * scale, shape_y * scale
        force_note = (f"measured coaxial force table ({len(h_tab)} points, "
                      f"{params.force_table_method}, h in [{h_tab[0]}, {h_tab[-1]}] m)")
    else:
        m_r = ca.SX.sym("magnet.m_r")
        m_s = ca.SX.sym("magnet.m_s")
        parameters += [
            Variable("magnet.m_r", "A.m2", "magnetic moment of the rotor (capsule) magnet",
                     min=0.0, max=1e3, start=params.moment_rotor_A_m2,
                     nominal=params.moment_rotor_A_m2),
            Variable("magnet.m_s", "A.m2", "magnetic moment of the stator (external) magnet",
                     min=0.0, max=1e3, start=params.moment_stator_A_m2,
                     nominal=params.moment_stator_A_m2),
        ]
        p += [m_r, m_s]
        F_x, F_y = _dipole_force_on_rotor(m_r, m_s, dx, h)
        force_note = "point-dipole model, both moments vertical"
    T = T_ref * (h_ref / h) ** 3 * ca.sin(dpsi)

    F_nominal = params.coaxial_force_N(0.052) if not params.has_table \
        else float(np.median(params.force_table_F_N))
    inputs = (
        Variable("magnet.dx", "m", "lateral offset of the stator from the rotor, x_s - x",
                 min=-1.0, max=1.0, start=0.0, nominal=0.01),
        Variable("magnet.h", "m", "vertical stator-rotor centre distance",
                 min=params.h_min_m, max=params.h_max_m,
                 start=min(max(0.052, params.h_min_m), params.h_max_m), nominal=0.05),
        Variable("magnet.dpsi", "rad", "yaw error of the rotor, psi_s - psi", min=-100.0,
                 max=100.0, start=0.0, nominal=1.0),
    )
    outputs = (
        Variable("magnet.F_x", "N", "lateral magnetic force on the rotor, positive along +x",
                 min=-F_MAX_N, max=F_MAX_N, nominal=F_nominal),
        Variable("magnet.F_y", "N", "vertical magnetic force on the rotor, positive up (attraction "
                 "towards the stator)", min=-F_MAX_N, max=F_MAX_N, nominal=F_nominal),
        Variable("magnet.T", "N.m", "yaw torque on the rotor, positive along +psi",
                 min=-T_MAX_NM, max=T_MAX_NM, nominal=params.torque_max_Nm),
    )
    return ComponentModel(
        name="Magnet",
        x=ca.SX(0, 1), u=ca.vertcat(dx, h, dpsi), p=ca.vertcat(*p), ode=ca.SX(0, 1),
        y=ca.vertcat(F_x, F_y, T),
        states=(), inputs=inputs, parameters=tuple(parameters), outputs=outputs,
        description="Stator-rotor magnetic coupling (static): " + force_note
                    + "; yaw torque T_ref (h_ref/h)^3 sin(dpsi). docs/models.md 2.4.",
        # static: the coaxial pull at the start distance, constant over 1 s
        metadata={"force_model": "table" if params.has_table else "dipole",
                  "default_experiment": default_experiment(1.0, 0.1)},
    )
