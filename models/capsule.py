"""The capsule camera (rotor) as a rigid body: the paper's Eq. (5) plus yaw (docs/models.md 2.3).

World frame: x horizontal along the motion, y vertical positive up (into the abdominal wall),
y = 0 the undeformed wall surface, so the capsule's height y is its indentation delta. Forces
from the stator magnet (F_mx, F_my, T_m) and from the tissue (F_n normal, F_x horizontal
resisting force, positive against the motion, T_t pan torque opposing rotation):

    m x''   = F_mx - F_x
    m y''   = F_my - m g - F_n           (y = delta)
    I psi'' = T_m - T_t,                 I = m (3 r^2 + L^2) / 12

(the transverse moment of inertia of a solid cylinder of radius r and length L about a vertical
axis through its centre). The paper's Eq. (5) writes the same balance with its own signs and a
separate viscous term, which here is part of the tissue forces.

States are scaled to order 1, because FMU importers derive absolute tolerances from nominal
values of 1: positions in mm (``capsule.x_mm``, ``capsule.delta_mm``), velocities in mm/s, angle
in rad, rate in rad/s; the unit is part of the name. Outputs are the same quantities in SI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
from lapcam.models.base import ComponentModel, Variable, default_experiment
from lapcam.models.errors import ParameterError


@dataclass(frozen=True)
class CapsuleParams:
    """Capsule rigid body (docs/models.md 2.3): mass [kg], length and radius [m], gravity [m/s^2].

    m = 50 g and L = 80 mm are the paper's; r = 12.5 mm is an assumption (no diameter given).
    """

    mass_kg: float = 0.050
    length_m: float = 0.080
    radius_m: float = 0.0125
    g_m_per_s2: float = 9.81

    def __post_init__(self):
        for name in ("mass_kg", "length_m", "radius_m", "g_m_per_s2"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value <= 0:
                raise ParameterError(f"CapsuleParams.{name} must be a finite number > 0, "
                                     f"got {value!r}")
            object.__setattr__(self, name, float(value))

    @property
    def inertia_kg_m2(self) -> float:
        """Yaw moment of inertia I = m (3 r^2 + L^2) / 12 [kg.m^2] (solid cylinder)."""
        return self.mass_kg * (3.0 * self.radius_m ** 2 + self.length_m ** 2) / 12.0

    @property
    def weight_N(self) -> float:
        return self.mass_kg * self.g_m_per_s2


#: (state name, unit, scale to SI, output name, SI unit, bound in SI, description); the
#: bounds are where a capsule inside an insufflated abdomen can physically be: positions within
#: 0.5 m of the port (the cavity is smaller), speeds up to 10 m/s (a 0.5 m free fall reaches
#: 3.1 m/s), the yaw within 1000 rad (the stator's yaw input is limited to 100 rad) and its
#: rate within 100 rad/s (about 1000 rpm).
_STATES = (
    ("capsule.x_mm", "mm", 1e-3, "capsule.x", "m", 0.5,
     "lateral position of the capsule centre"),
    ("capsule.v_x_mm_per_s", "mm/s", 1e-3, "capsule.v_x", "m/s", 10.0, "lateral velocity"),
    ("capsule.delta_mm", "mm", 1e-3, "capsule.delta", "m", 0.5,
     "indentation delta = height y of the capsule top above the undeformed wall surface"),
    ("capsule.v_y_mm_per_s", "mm/s", 1e-3, "capsule.v_y", "m/s", 10.0,
     "vertical velocity (rate of indentation), positive up into the wall"),
    ("capsule.psi_rad", "rad", 1.0, "capsule.psi", "rad", 1e3,
     "yaw angle about the vertical axis (right-handed about +y, up)"),
    ("capsule.omega_rad_per_s", "rad/s", 1.0, "capsule.omega", "rad/s", 100.0, "yaw (pan) rate"),
)
#: Declared input ranges: |force| <= 1 kN, |torque| <= 10 N.m.
F_MAX_N = 1.0e3
T_MAX_NM = 10.0


def build_capsule(params: CapsuleParams | None = None) -> ComponentModel:
    """The "Capsule" rigid-body model (Eq. 5 with yaw), states scaled to mm, mm/s, rad, rad/s.

    Parameters: ``capsule.m`` [kg] and ``capsule.g`` [m/s2]; the inertia is derived from m and
    the build-time geometry (r, L are structural: they must match the tissue's contact mesh).
    """
    params = CapsuleParams() if params is None else params
    if not isinstance(params, CapsuleParams):
        raise ParameterError(f"build_capsule needs CapsuleParams, got {type(params).__name__}")
    xs = ca.SX.sym("capsule_x", len(_STATES))
    x_mm, vx_mm, d_mm, vy_mm, psi, omega = (xs[i] for i in range(len(_STATES)))
    u_names = ("F_mx", "F_my", "T_m", "F_n", "F_x", "T_t")
    u = ca.SX.sym("capsule_u", len(u_names))
    F_mx, F_my, T_m, F_n, F_x, T_t = (u[i] for i in range(len(u_names)))
    m = ca.SX.sym("capsule.m")
    g = ca.SX.sym("capsule.g")
    geometry = (3.0 * params.radius_m ** 2 + params.length_m ** 2) / 12.0  # I / m [m^2]
    inertia = m * geometry

    ode = ca.vertcat(
        vx_mm,                                  # d x_mm / dt = v_x in mm/s
        1e3 * (F_mx - F_x) / m,                 # m x'' = F_mx - F_x, in mm/s^2
        vy_mm,
        1e3 * (F_my - m * g - F_n) / m,         # m y'' = F_my - m g - F_n
        omega,
        (T_m - T_t) / inertia,                  # I psi'' = T_m - T_t
    )
    y = ca.vertcat(*(xs[i] * scale for i, (_, _, scale, *_rest) in enumerate(_STATES)))

    states = tuple(Variable(name, unit, description + f" (state, in {unit})",
                            min=-bound / scale, max=bound / scale, start=0.0, nominal=1.0)
                   for name, unit, scale, _, _, bound, description in _STATES)
    weight = params.weight_N
    inputs = (
        Variable("capsule.F_mx", "N", "lateral magnetic force on the capsule, positive along +x",
                 min=-F_MAX_N, max=F_MAX_N, start=0.0, nominal=weight),
        Variable("capsule.F_my", "N", "vertical magnetic force on the capsule, positive up",
                 min=-F_MAX_N, max=F_MAX_N, start=0.0, nominal=weight),
        Variable("capsule.T_m", "N.m", "magnetic yaw torque on the capsule, positive along +psi",
                 min=-T_MAX_NM, max=T_MAX_NM, start=0.0, nominal=1e-3),
        # a contact force pushes, it cannot pull: F_n >= 0 (the tissue's F_n output is >= 0)
        Variable("capsule.F_n", "N", "tissue normal (contact) force on the capsule, pushing down",
                 min=0.0, max=F_MAX_N, start=0.0, nominal=weight),
        Variable("capsule.F_x", "N", "tissue horizontal resisting force, positive against +x",
                 min=-F_MAX_N, max=F_MAX_N, start=0.0, nominal=weight),
        Variable("capsule.T_t", "N.m", "tissue pan torque, positive against +psi",
                 min=-T_MAX_NM, max=T_MAX_NM, start=0.0, nominal=1e-3),
    )
    parameters = (
        Variable("capsule.m", "kg", "capsule mass", min=1e-4, max=10.0, start=params.mass_kg,
                 nominal=params.mass_kg),
        Variable("capsule.g", "m/s2", "gravitational acceleration", min=0.0, max=100.0,
                 start=params.g_m_per_s2, nominal=params.g_m_per_s2),
    )
    # Output nominal = the state's scale: 1 mm for positions, 1 mm/s for speeds, 1 rad, 1 rad/s.
    outputs = tuple(Variable(out, si_unit, description, min=-bound, max=bound, nominal=scale)
                    for _, _, scale, out, si_unit, bound, description in _STATES)
    return ComponentModel(
        name="Capsule", x=xs, u=u, p=ca.vertcat(m, g), ode=ode, y=y,
        states=states, inputs=inputs, parameters=parameters, outputs=outputs,
        description=("Capsule camera rigid body (paper Eq. 5 with yaw, docs/models.md 2.3): "
                     "m x'' = F_mx - F_x, m y'' = F_my - m g - F_n, I psi'' = T_m - T_t, "
                     f"I = m (3 r^2 + L^2)/12 with r = {params.radius_m} m, "
                     f"L = {params.length_m} m."),
        # at the start values (no force) the capsule falls freely: 0.1 s, 49 mm
        metadata={"radius_m": params.radius_m, "length_m": params.length_m,
                  "inertia_kg_m2": params.inertia_kg_m2,
                  "default_experiment": default_experiment(0.1, 1e-3)},
    )
