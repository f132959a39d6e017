"""The paper's closed-form contact model (Section III, Eqs. 2-4 as printed; docs/models.md 2.8).

Geometry as in docs/models.md 2.2: x across the capsule from its axis, positive in the direction of
motion; the undeformed wall is y = 0; the capsule of radius r is pushed into it by the
indentation delta, so its surface at angle theta from the lowest point lies at the depth
``w_c(theta) = delta - r (1 - cos theta)`` below the wall, at ``x = r sin theta``. theta_F is the
front contact angle (x > 0), theta_B the back one (measured backwards, so the back edge is at
``x = -r sin theta_B``), as the bed and the FE report them.

The model, given (theta_F, theta_B, delta, t):

- Eq. (2), membrane ahead of and behind the contact: ``eps(x) = A exp(B (x - C))`` with
  C = r sin theta_F, A the displacement of the contact point and B = -tan(theta_F) / A (so the
  membrane leaves the capsule tangentially). Only the forces below depend on the profile under
  the capsule, where the tissue follows the capsule surface: ``eps(x) = w_c``.
- Eq. (4): ``sigma(x) = eps(x) / J(t)``, J the Eq. (1) compliance;
  ``F_y = L int sigma dx`` over the contact, ``F_x = L int r sigma tan(theta) dtheta`` over
  [-theta_B, theta_F] (positive against the motion: front pressure pushes the capsule back).
- Eq. (3), fluid shear: ``tau = mu_f v cos(theta) / h_f``, ``F_visc,x = L int tau cos(theta)
  r dtheta``, ``F_visc,y = L int tau sin(theta) r dtheta``.

The print is ambiguous in five places; each choice is a field of :class:`Choices` (the first
value is the project's decision) and :func:`choice_effects` shows how much each alternative
changes the forces:

``amplitude`` (Eq. 2's A = r cos(theta_F - Y_center) mixes an angle and a length):
    "geometric": ``A = r cos(theta_F) - Y_center`` with Y_center = r - delta, the height of the
    capsule's centre above the undeformed wall: A is then the contact point's depth w_c, the
    only value for which the membrane meets the capsule; "literal": cos(theta_F - Y_center)
    with Y_center in metres used as radians (A close to r, a membrane as deep as the capsule is
    wide). Under the capsule the profile is w_c for "geometric"; for "literal" the printed
    amplitude replaces w_c at the contact point and the profile is shifted by the difference.
``strain`` (eps read as a displacement or as a strain):
    "displacement": sigma = eps / (A0 J(t)), J of Eq. (1) [m/N] over the specimen area A0
    (the per-area chain of the bed, so sigma is a pressure); "strain": sigma = (eps / H) / D(t),
    D = (A0 / h0) J the uniaxial creep compliance of docs/models.md 2.7 and H the wall thickness
    (identical to "displacement" when H = h0, different for the thickness runs).
``time`` (which t enters J during sliding):
    "since_load": t since the normal force was applied (the clock of Eq. 1, as printed);
    "indentation_end": J frozen at the end of the indentation step; "relaxed": t -> infinity.
``limits`` (Eq. 4's C_B = r theta_B, C_F = r theta_F are arc lengths):
    "projection": x from -r sin theta_B to r sin theta_F (consistent with Eq. 2's C =
    r sin theta_F); "arc": x from -r theta_B to r theta_F as printed.
``x_measure`` (Eq. 4's x-force integrates r sigma tan(theta) dtheta):
    "printed": as printed; "projected": with the Jacobian dx = r cos(theta) dtheta, i.e.
    ``int sigma (dw_c/dx) dx``, the horizontal projection of the pressure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np
from lapcam.models.errors import ParameterError
from lapcam.models.parameters import SPECIMEN_AREA_M2, VoigtChain

CHOICES = {
    "amplitude": ("geometric", "literal"),
    "strain": ("displacement", "strain"),
    "time": ("since_load", "indentation_end", "relaxed"),
    "limits": ("projection", "arc"),
    "x_measure": ("printed", "projected"),
}


@dataclass(frozen=True)
class Choices:
    """How the ambiguous parts of Eqs. 2-4 are read (module docstring); defaults = decisions."""

    amplitude: str = "geometric"
    strain: str = "displacement"
    time: str = "since_load"
    limits: str = "projection"
    x_measure: str = "printed"

    def __post_init__(self):
        for f in fields(self):
            if getattr(self, f.name) not in CHOICES[f.name]:
                raise ParameterError(f"paper_contact.Choices.{f.name} must be one of "
                                     f"{CHOICES[f.name]}, got {getattr(self, f.name)!r}")


@dataclass(frozen=True)
class Geometry:
    """One contact state (SI units, angles in rad)."""

    theta_F_rad: float
    theta_B_rad: float
    delta_m: float
    time_since_load_s: float
    indentation_s: float = 1.0
    speed_m_per_s: float = 0.0
    wall_thickness_m: float = 0.030


@dataclass(frozen=True)
class ClosedFormForces:
    F_stress_x_N: float      #: Eq. 4, x (positive against the motion)
    F_stress_y_N: float      #: Eq. 4, y (the normal force the tissue carries)
    F_viscous_x_N: float     #: Eq. 3, x
    F_viscous_y_N: float     #: Eq. 3, y

    @property
    def horizontal_N(self) -> float:
        return self.F_stress_x_N + self.F_viscous_x_N

    @property
    def normal_N(self) -> float:
        return self.F_stress_y_N + self.F_viscous_y_N


def compliance_m_per_N(chain: VoigtChain, t_s: float) -> float:
    """Eq. (1)'s compliance ``J(t) = sum_i (1/E_i)(1 - exp(-E_i t / eta_i))``; t = inf gives
    the static compliance."""
    if math.isinf(t_s):
        return chain.static_compliance_m_per_N
    return float(chain.creep_m(1.0, t_s))


def membrane_profile(x_m, theta_F_rad: float, delta_m: float, radius_m: float,
                     amplitude: str = "geometric") -> np.ndarray:
    """Eq. (2), front branch: the wall's displacement ahead of the front contact point."""
    A = _amplitude(theta_F_rad, delta_m, radius_m, amplitude)
    C = radius_m * math.sin(theta_F_rad)
    B = -math.tan(theta_F_rad) / A
    return A * np.exp(B * (np.asarray(x_m, float) - C))


def _amplitude(theta, delta, r, amplitude):
    y_center = r - delta
    if amplitude == "geometric":
        return r * math.cos(theta) - y_center
    return r * math.cos(theta - y_center)          # Y_center [m] taken as an angle [rad]


def forces(geometry: Geometry, chain: VoigtChain, choices: Choices = Choices(),
           radius_m: float = 0.0125, length_m: float = 0.080, specimen_height_m: float = 0.030,
           fluid_viscosity_Pa_s: float = 1e-3, fluid_film_m: float = 10e-6,
           n_points: int = 801) -> ClosedFormForces:
    """Eqs. (3)-(4) for one contact state."""
    g, r, L = geometry, radius_m, length_m
    if not 0 < g.delta_m < r:
        raise ParameterError(f"indentation must be in (0, r = {r}) m, got {g.delta_m!r}")
    if not (-math.pi / 2 < g.theta_B_rad < math.pi / 2 and 0 < g.theta_F_rad < math.pi / 2
            and g.theta_F_rad + g.theta_B_rad > 0):
        raise ParameterError(f"contact angles must give a contact: theta_F = {g.theta_F_rad!r}, "
                             f"theta_B = {g.theta_B_rad!r} rad")
    t = {"since_load": g.time_since_load_s, "indentation_end": g.indentation_s,
         "relaxed": math.inf}[choices.time]
    J = compliance_m_per_N(chain, t)
    if choices.strain == "displacement":
        scale = 1.0 / (SPECIMEN_AREA_M2 * J)                          # Pa per m of eps
    else:
        D = SPECIMEN_AREA_M2 / specimen_height_m * J                   # 1/Pa
        scale = 1.0 / (g.wall_thickness_m * D)
    shift = 0.0
    if choices.amplitude == "literal":         # the printed amplitude at the contact point
        shift = _amplitude(g.theta_F_rad, g.delta_m, r, "literal") \
            - _amplitude(g.theta_F_rad, g.delta_m, r, "geometric")

    def depth(theta):                          # eps under the capsule at angle theta
        return g.delta_m - r * (1.0 - np.cos(theta)) + shift

    th = np.linspace(-g.theta_B_rad, g.theta_F_rad, n_points)
    sigma_th = scale * depth(th)
    if choices.limits == "projection":
        x = r * np.sin(th)
    else:                                      # printed limits: arc lengths r theta
        x = np.linspace(-r * g.theta_B_rad, r * g.theta_F_rad, n_points)
    sigma_x = scale * depth(np.arcsin(np.clip(x / r, -1, 1)))
    F_y = L * np.trapezoid(sigma_x, x)
    weight = r * np.tan(th) if choices.x_measure == "printed" else r * np.sin(th)
    F_x = L * np.trapezoid(sigma_th * weight, th)
    tau = fluid_viscosity_Pa_s * g.speed_m_per_s * np.cos(th) / fluid_film_m
    Fv_x = L * np.trapezoid(tau * np.cos(th) * r, th)
    Fv_y = L * np.trapezoid(tau * np.sin(th) * r, th)
    return ClosedFormForces(float(F_x), float(F_y), float(Fv_x), float(Fv_y))


def choice_effects(geometry: Geometry, chain: VoigtChain, **kwargs) -> list[dict]:
    """For each alternative reading: its horizontal and normal force over the decided one's."""
    base = forces(geometry, chain, Choices(), **kwargs)
    rows = []
    for name, options in CHOICES.items():
        for option in options[1:]:
            alt = forces(geometry, chain, replace(Choices(), **{name: option}), **kwargs)
            rows.append({"choice": name, "alternative": option,
                         "horizontal_ratio": alt.horizontal_N / base.horizontal_N,
                         "normal_ratio": alt.normal_N / base.normal_N})
    return rows
