"""Stage ``lapcam design``: the contact-force controller, designed on linearised plant models.

Physics (DESIGN.md 2.4-2.6, the paper's Section VI)
----------------------------------------------------
The plant (``lapcam.models.plant.build_plant``: capsule Eq. 5, viscoelastic Winkler bed Eqs.
2-4, dipole coupling) is linearised exactly (CasADi Jacobians) at its static rest state
(``rest_state``): ``dx/dt = A dx + B du``, ``dy = C dx + D du`` with inputs the stator gap D
and the wall thickness H [m] and outputs the contact force F_c [N] and the centre distance h
[m]. At rest ``F_c = F_my(h) - m g`` with ``h = H + D + e_s + e_r - delta``; with the magnet's
negative stiffness ``k_m = -dF_my/dh`` (about 4 F_my / h for a dipole) in series with the
tissue's static stiffness ``k_t = dF_n/d delta`` the static gain is
``dF_c/dD = dF_c/dH = -k_m k_t / (k_t - k_m)`` (checked against a finite difference of
``rest_state``). At high frequency the bed's dashpots lock and only the stiff penalty layer
yields, so ``dF_c/dD -> -k_m``: the creep of the wall (tau up to 10 s) is a slow lag-lead.

Loop (continuous parts discretised with a zero-order hold at the force sensor's rate, 100 Hz)::

    F_ref --(+)--> e = F_meas - F_ref --> C(z) --> z^-n (computation) --> ZOH --> arm --> plant
               ^                                                                          |
               +---- sampler <-- sensor lag 1/(tau_s s + 1) <-------------- F_c ---------+

    arm:   D / D_cmd = w_a^2 / (s^2 + 2 zeta w_a s + w_a^2)    (4 Hz, zeta 0.8; rate <= 30 mm/s)
    C(z):  u = Kp e + Ki Ts / (z - 1) e + Kd (z - 1) / ((Tf + Ts) z - Tf) e
           (forward-Euler integrator, backward-Euler filtered derivative: exactly the law
           ``lapcam.pipeline.controller.PidLaw`` runs).

The plant's gain is negative (a larger gap weakens the pull), so the error is the force
excess ``e = F_meas - F_ref`` and the gains are positive [m/N, m/(N.s), m.s/N]: too much force
opens the gap. The loop transfer function of the negative-feedback convention is
``L = -C z^-n G_d``; margins come from its frequency response on the unit circle. The
disturbance is the wall thickness H (it enters through h exactly like D): a 10 mm step of H
must settle within 1 s (``|F_c - F_ref| <= tolerance`` from then on) without the recovery
overshooting F_max.

Operating points (what "every Table I load row" means for a regulating loop). The loop holds
F_c at the set point whatever the patient, so a Table I row stands for a patient whose wall
behaves like that row's tissue: ``row_<L>N`` is row L's chain AT THE SET POINT on the default
wall, and every spec is judged there. Linearising a row at its own load (the previous reading)
puts the 5 and 6 N rows at or above F_max, where "no overshoot above F_max" cannot hold by
definition, and describes no state the loop regulates to. The loop does pass through the whole
band in transients, so its stability is checked at the band's edges too: ``band_<F>N`` for
F_min and F_max, each with the chain of its own load (quasi-linear viscoelasticity: the row of
the force actually carried), judged on the margins only. The walls: ``wall_<H>mm_default``
(the same point as the set point's row), ``_thinnest`` (18 mm) and ``_thickest`` (46 mm), at
the set point with the set point's row.

D comes from the rest relation (:meth:`PlantCase.gap_for_force_m`): the indentation where the
bed carries F and the distance where the pull is F + m g fix ``D = h - H - e_s - e_r +
delta``. Where that D is outside the arm's range [0, 60] mm the point is taken at the range's
end and flagged: on the 46 mm wall the set point needs D = -10 mm, and at D = 0 the magnet
gives only 0.69 N; the thickest wall with the set point reachable is 36 mm. After the +10 mm
step, the same force needs the same h and delta, so D must move by exactly -10 mm: where that
leaves the range no controller can settle (:func:`step_feasibility`; e.g. the stiff 0.5 N row
needs D = -0.5 mm, and at D = 0 the force stays 0.10 N short). These points are marked
``physically_infeasible`` in controller.json and margins.csv, with the numbers in ``note``;
the gain search judges settling only where it is feasible. A SUDDEN 10 mm thinning raises the
force at once to the pull at h - 10 mm (5.5 N at the default point, above F_max) before any arm
can move: :func:`feasibility_summary` gives the number, and the closed-loop scenarios thin the
wall at a rate the arm can follow.

Settling and overshoot are judged on both the linear sampled loop and the loop with the arm's
rate and range limits (:func:`simulate_rate_limited`); ``settling_s`` is the larger.

Outputs (``--out``, each written atomically): controller.json, margins.csv, bode.png,
nyquist.png, step_response.png, linearisation_check.png.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import casadi as ca
import control as ct
import numpy as np
import pandas as pd
from scipy.optimize import brentq

from lapcam.models.base import ComponentModel, SymbolicCache, simulate
from lapcam.models.magnet import build_magnet
from lapcam.models.parameters import VoigtChain, table1
from lapcam.models.plant import (PlantParams, build_plant, default_plant_tissue, rest_state,
                                 static_bed_force_N)
from lapcam.models.tissue import build_tissue
from lapcam.pipeline.config import load_section
from lapcam.pipeline.files import atomic_write, write_metrics_json
from lapcam.models.errors import FitError, ParameterError

log = logging.getLogger(__name__)

CONTROLLER_TYPES = ("PI", "PID")


@dataclass(frozen=True)
class DesignConfig:
    """The ``design:`` section of params.yaml (SI units; DESIGN.md 2.5-2.6).

    Force band and set point [N]; force-sensor sample time [s] and its first-order lag [s]
    (acquisition filter); computation delay in samples; arm natural frequency [Hz], damping,
    rate limit [m/s] and range [m]; walls [m] (default, thinnest, thickest); the wall-thickness
    disturbance step [m]; the settling band [N] and time [s]; margin specs; the controller type
    ("PI" or "PID") and derivative filter time constant [s]; the gain search grid (log-spaced,
    [m/N] and [m/(N.s)], derivative gain as a fraction ``kd_ratios_s`` of Kp in s); the extra
    margin the design keeps beyond the specs; the length of the step simulations [s].
    """

    set_point_N: float = 2.0
    F_min_N: float = 0.5
    F_max_N: float = 5.0
    sample_time_s: float = 0.01
    force_sensor_lag_s: float = 0.005
    computation_delay_samples: int = 1
    arm_natural_frequency_Hz: float = 4.0
    arm_damping: float = 0.8
    arm_rate_limit_m_per_s: float = 0.030
    D_min_m: float = 0.0
    D_max_m: float = 0.060
    default_wall_m: float = 0.026
    thin_wall_m: float = 0.018
    thick_wall_m: float = 0.046
    disturbance_step_m: float = 0.010
    settling_tolerance_N: float = 0.1
    settling_time_spec_s: float = 1.0
    phase_margin_spec_deg: float = 45.0
    gain_margin_spec_dB: float = 6.0
    controller_type: str = "PI"
    derivative_filter_s: float = 0.02
    kp_min_m_per_N: float = 1e-4
    kp_max_m_per_N: float = 0.05
    ki_min_m_per_Ns: float = 1e-4
    ki_max_m_per_Ns: float = 0.5
    n_grid: int = 40
    kd_ratios_s: tuple = (0.0,)
    margin_buffer_deg: float = 3.0
    margin_buffer_dB: float = 1.0
    step_duration_s: float = 3.0

    def __post_init__(self):
        object.__setattr__(self, "kd_ratios_s", tuple(float(v) for v in self.kd_ratios_s))
        for name, value in asdict(self).items():
            if name in ("controller_type", "kd_ratios_s"):
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value):
                raise ParameterError(f"design.{name} must be a finite number, got {value!r}")
        if self.controller_type not in CONTROLLER_TYPES:
            raise ParameterError(f"design.controller_type must be one of {CONTROLLER_TYPES}, "
                                 f"got {self.controller_type!r}")
        if not 0 < self.F_min_N < self.set_point_N < self.F_max_N:
            raise ParameterError(f"design: need 0 < F_min_N < set_point_N < F_max_N, got "
                                 f"{self.F_min_N}, {self.set_point_N}, {self.F_max_N}")
        if not 0 <= self.D_min_m < self.D_max_m:
            raise ParameterError(f"design: need 0 <= D_min_m < D_max_m, got {self.D_min_m}, "
                                 f"{self.D_max_m}")
        for name in ("sample_time_s", "arm_natural_frequency_Hz", "arm_damping",
                     "arm_rate_limit_m_per_s", "default_wall_m", "thin_wall_m", "thick_wall_m",
                     "disturbance_step_m", "settling_tolerance_N", "settling_time_spec_s",
                     "derivative_filter_s", "kp_min_m_per_N", "kp_max_m_per_N",
                     "ki_min_m_per_Ns", "ki_max_m_per_Ns", "step_duration_s"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"design.{name} must be > 0, got {getattr(self, name)}")
        if self.force_sensor_lag_s < 0:
            raise ParameterError(f"design.force_sensor_lag_s must be >= 0, got "
                                 f"{self.force_sensor_lag_s}")
        if not (float(self.computation_delay_samples).is_integer()
                and self.computation_delay_samples >= 0):
            raise ParameterError(f"design.computation_delay_samples must be an integer >= 0, got "
                                 f"{self.computation_delay_samples}")
        if not (float(self.n_grid).is_integer() and self.n_grid >= 2):
            raise ParameterError(f"design.n_grid must be an integer >= 2, got {self.n_grid}")
        if any(v < 0 or not math.isfinite(v) for v in self.kd_ratios_s):
            raise ParameterError(f"design.kd_ratios_s must be finite and >= 0, got "
                                 f"{self.kd_ratios_s}")

    @property
    def arm_natural_frequency_rad_per_s(self) -> float:
        return 2.0 * math.pi * self.arm_natural_frequency_Hz


# --------------------------------------------------------------------------------------------
# Linearisation
# --------------------------------------------------------------------------------------------

@dataclass
class Linearisation:
    """Exact Jacobians of a ComponentModel at (x, u, p): all inputs, all outputs (SI)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    input_names: tuple
    output_names: tuple

    def ss(self, inputs=("plant.D", "plant.H"), outputs=("plant.F_c", "plant.h")) -> ct.StateSpace:
        """The python-control state-space model from ``inputs`` to ``outputs``."""
        iu = [self.input_names.index(n) for n in inputs]
        iy = [self.output_names.index(n) for n in outputs]
        return ct.ss(self.A, self.B[:, iu], self.C[iy, :], self.D[np.ix_(iy, iu)],
                     inputs=[n.replace("plant.", "") for n in inputs],
                     outputs=[n.replace("plant.", "") for n in outputs], name="plant")


_JACOBIANS = SymbolicCache()


def linearise(model: ComponentModel, x, u, p=None) -> Linearisation:
    """``A = df/dx``, ``B = df/du``, ``C = dg/dx``, ``D = dg/du`` by CasADi's algorithmic
    differentiation at (x, u, p). States keep the model's scaling (capsule mm, tissue mm).
    The Jacobian function is built once per model (and its copies with other start values)."""
    p = model.p0() if p is None else np.asarray(p, dtype=float)
    jac = _JACOBIANS.get((model,), None, lambda: ca.Function(
        "jacobians", [model.x, model.u, model.p],
        [ca.jacobian(model.ode, model.x), ca.jacobian(model.ode, model.u),
         ca.jacobian(model.y, model.x), ca.jacobian(model.y, model.u), model.y]))
    A, B, C, D, y = (np.array(m, dtype=float) for m in jac(x, u, p))
    return Linearisation(A, B, C, D, np.asarray(x, float), np.asarray(u, float), y.ravel(),
                         tuple(v.name for v in model.inputs), tuple(v.name for v in model.outputs))


@dataclass
class PlantCase:
    """A plant (one tissue chain) and its components, built once."""

    params: PlantParams
    plant: ComponentModel
    tissue: ComponentModel
    magnet: ComponentModel

    @classmethod
    def build(cls, chain: VoigtChain | None = None) -> "PlantCase":
        tissue_params = default_plant_tissue() if chain is None \
            else replace(default_plant_tissue(), chain=chain)
        params = PlantParams(tissue=tissue_params)
        return cls(params, build_plant(params), build_tissue(params.tissue),
                   build_magnet(params.magnet))

    def inputs(self, D_m: float, H_m: float) -> np.ndarray:
        u = np.array([v.start for v in self.plant.inputs], dtype=float)
        u[self.plant.index("inputs", "plant.D")] = D_m
        u[self.plant.index("inputs", "plant.H")] = H_m
        return u

    def rest(self, D_m: float, H_m: float):
        """(x, outputs) of the rest state at gap D and wall H, or None if the capsule falls."""
        u = self.inputs(D_m, H_m)
        x = rest_state(self.plant, self.tissue, self.magnet, u=u)
        if x is None:
            return None
        y = np.array(self.plant.function()(x, u, self.plant.p0())[1]).ravel()
        return x, y

    def pull_N(self, h_m: float) -> float:
        """Coaxial magnetic pull F_my(h) [N] of the plant's magnet model."""
        um = np.zeros(self.magnet.u.numel())
        um[self.magnet.index("inputs", "magnet.h")] = h_m
        y = self.magnet.function()([], um, self.magnet.p0())[1]
        return float(y[self.magnet.index("outputs", "magnet.F_y")])

    # -- the static bed and the rest relation, without rebuilding solvers ---------------------
    @property
    def weight_N(self) -> float:
        return self.params.capsule.mass_kg * self.params.capsule.g_m_per_s2

    def magnet_model(self):
        """:class:`lapcam.pipeline.controller.MagnetModel` of this plant's magnet (cached)."""
        if getattr(self, "_magnet_model", None) is None:
            from lapcam.pipeline.controller import MagnetModel
            self._magnet_model = MagnetModel(self.params.magnet)
        return self._magnet_model

    def bed_force_N(self, delta_m: float) -> float:
        """Static normal force F_n [N] of the plant's own (discretised) bed at indentation delta:
        the tissue model's ODE solved for its steady state at v = omega = 0 (Newton, the same
        solve ``rest_state`` makes, with its shared rootfinder), its F_n output."""
        return static_bed_force_N(self.plant, self.tissue, delta_m)

    def gap_for_force_m(self, F_target_N: float, H_m: float) -> tuple[float, float, float]:
        """The rest state's gap for a contact force, exactly and with no range limit:
        (D [m], h [m], delta [m]) with ``bed_force(delta) = F``, ``F_my(h) = F + m g`` and
        ``D = h - H - e_s - e_r + delta`` (DESIGN.md 2.4). D may be negative: the force then
        needs the stator closer than the skin allows."""
        tp, mp = self.params.tissue, self.params.magnet
        delta = brentq(lambda dl: self.bed_force_N(dl) - F_target_N, 1e-9, 0.5 * tp.radius_m,
                       xtol=1e-13, rtol=1e-12)
        h = self.magnet_model().distance_for_pull_m(F_target_N + self.weight_N)
        return h - H_m - mp.e_s_m - mp.e_r_m + delta, h, delta

    def static_force_N(self, D_m: float, H_m: float) -> float:
        """Contact force [N] at rest from the rest relation ``F_my(h(delta)) - m g =
        bed_force(delta)`` (brentq on delta): ``rest_force_N`` without building the full
        rest state. 0 if the pull does not exceed the weight at delta = 0 (the capsule falls)."""
        mp = self.params.magnet
        e = mp.e_s_m + mp.e_r_m
        mm = self.magnet_model()

        def residual(dl):
            return mm.pull_N(H_m + D_m + e - dl) - self.weight_N - self.bed_force_N(dl)

        hi = 0.5 * self.params.tissue.radius_m
        if not residual(1e-9) > 0:
            return 0.0
        if residual(hi) > 0:
            return math.inf
        return self.bed_force_N(brentq(residual, 1e-9, hi, xtol=1e-13, rtol=1e-12))

    def rest_force_N(self, D_m: float, H_m: float) -> float:
        """Contact force F_c [N] at rest. Without a rest state: 0 if the pull does not exceed
        the weight at delta = 0 (the capsule falls), +inf if it does (the capsule would sink
        deeper than rest_state's search range r/2: far more force than any limit)."""
        r = self.rest(D_m, H_m)
        if r is not None:
            return float(r[1][self.plant.index("outputs", "plant.F_c")])
        mp = self.params.magnet
        weight = self.params.capsule.mass_kg * self.params.capsule.g_m_per_s2
        return math.inf if self.pull_N(H_m + D_m + mp.e_s_m + mp.e_r_m) > weight else 0.0


@dataclass
class OperatingPoint:
    """A linearisation point: name, tissue chain's load row [N], wall H [m], gap D [m], the
    contact force wanted and obtained [N], and whether D lies in the arm's range.

    ``D_needed_m`` is the gap the wanted force needs (outside the range when not reachable);
    ``judged`` says which specs apply there: "all" (the loop regulates to this force) or
    "margins" (a point the loop passes through, e.g. the band's edges: stability only)."""

    name: str
    load_row_N: float
    wall_m: float
    D_m: float
    target_F_c_N: float
    F_c_N: float
    h_m: float
    delta_m: float
    reachable: bool
    lin: Linearisation = field(repr=False)
    case: PlantCase = field(repr=False)
    D_needed_m: float = math.nan
    judged: str = "all"

    def summary(self) -> dict:
        return {"name": self.name, "load_row_N": self.load_row_N, "wall_m": self.wall_m,
                "D_m": self.D_m, "target_F_c_N": self.target_F_c_N, "F_c_N": self.F_c_N,
                "h_m": self.h_m, "delta_m": self.delta_m, "reachable": self.reachable,
                "D_needed_m": self.D_needed_m, "judged": self.judged}


def _gap_guess_m(case: PlantCase, wall_m: float, F_target_N: float) -> float:
    """D [m] from the closed forms: delta with the static bed force (tissue_steady) equal to
    F_target, h with F_my(h) = F_target + m g, then D = h - H - e_s - e_r + delta."""
    from lapcam.models.tissue_steady import static_normal_force_N
    tp, mp = case.params.tissue, case.params.magnet
    delta = brentq(lambda d: static_normal_force_N(tp, d) - F_target_N, 1e-9,
                   0.5 * tp.radius_m, xtol=1e-12)
    h = case.magnet_model().distance_for_pull_m(F_target_N + case.weight_N)
    return h - wall_m - mp.e_s_m - mp.e_r_m + delta


def _secant_gap_m(name: str, case: PlantCase, wall_m: float, F_target_N: float) -> float:
    """Fallback: secant steps on ``rest_state``'s F_c(D) from the closed-form guess until
    within 1e-7 N of the target."""
    def excess(D):
        return case.rest_force_N(D, wall_m) - F_target_N

    D0 = _gap_guess_m(case, wall_m, F_target_N)
    D1 = D0 + 1e-4
    f0, f1 = excess(D0), excess(D1)
    for _ in range(20):
        if abs(f1) < 1e-7 or not math.isfinite(f1) or f1 == f0:
            break
        D0, D1, f0 = D1, D1 - f1 * (D1 - D0) / (f1 - f0), f1
        f1 = excess(D1)
    if not (math.isfinite(f1) and abs(f1) < 1e-6):
        raise FitError(f"operating point {name}: no gap D gives F_c = {F_target_N} N at H = "
                       f"{wall_m * 1e3:.1f} mm (secant ended at D = {D1 * 1e3:.3f} mm, "
                       f"F_c - target = {f1} N)")
    return D1


def find_operating_point(name: str, case: PlantCase, load_row_N: float, wall_m: float,
                         F_target_N: float, D_min_m: float, D_max_m: float,
                         judged: str = "all") -> OperatingPoint:
    """Rest state with F_c = F_target at wall H, linearised there.

    The gap comes from the rest relation directly (:meth:`PlantCase.gap_for_force_m`: the
    indentation where the plant's own bed carries F, the distance where the pull is F + m g),
    then ``rest_state`` gives the full state there; if its force misses the target by more than
    1e-6 N, secant steps on ``rest_state`` refine D. Outside [D_min, D_max] the nearer end is
    used (``reachable`` False, ``D_needed_m`` keeps the gap the force would need)."""
    if judged not in ("all", "margins"):
        raise ParameterError(f"find_operating_point: judged must be 'all' or 'margins', got "
                             f"{judged!r}")
    try:
        D_needed = case.gap_for_force_m(F_target_N, wall_m)[0]
    except (ValueError, ParameterError):      # no bracket: fall back to the secant
        D_needed = math.nan
    reachable = bool(D_min_m <= D_needed <= D_max_m)
    D = min(max(D_needed, D_min_m), D_max_m) if math.isfinite(D_needed) else D_needed
    rest = case.rest(D, wall_m) if math.isfinite(D) else None
    pl = case.plant
    iF = pl.index("outputs", "plant.F_c")
    if math.isfinite(D_needed) and reachable and (
            rest is None or abs(float(rest[1][iF]) - F_target_N) > 1e-6):
        D_needed = D = _secant_gap_m(name, case, wall_m, F_target_N)
        rest = case.rest(D, wall_m)
    elif not math.isfinite(D_needed):
        D_needed = _secant_gap_m(name, case, wall_m, F_target_N)
        reachable = bool(D_min_m <= D_needed <= D_max_m)
        D = min(max(D_needed, D_min_m), D_max_m)
        rest = case.rest(D, wall_m)
    if rest is None:
        raise FitError(f"operating point {name}: no rest state at D = {D * 1e3:.2f} mm, "
                       f"H = {wall_m * 1e3:.1f} mm (the capsule falls)")
    x, y = rest
    lin = linearise(pl, x, case.inputs(D, wall_m))
    return OperatingPoint(name, load_row_N, wall_m, float(D), F_target_N, float(y[iF]),
                          float(y[pl.index("outputs", "plant.h")]),
                          float(y[pl.index("outputs", "plant.delta")]), reachable, lin, case,
                          float(D_needed), judged)


def operating_points(config: DesignConfig,
                     chains: dict[float, VoigtChain] | None = None) -> list[OperatingPoint]:
    """The operating points of the design (module docstring, "Operating points").

    1. ``row_<L>N``: the tissue of every Table I row L at the set point on the default wall
       (all specs: a patient's wall may be like any row, the loop holds it at the set point);
    2. ``band_<F>N``: the band's edges F_min and F_max, each with the tissue of its own load
       (chain_for_load), default wall: margins only (the loop passes through them);
    3. ``wall_<H>mm_<label>``: the default, thinnest and thickest walls at the set point with
       the set point's tissue row (all specs; the default wall is the same point as the set
       point's row, kept under its own name).

    ``chains``: {load [N]: VoigtChain}, the tissue rows (default Table I; the pipeline passes
    the fit's parameters.csv).
    """
    from lapcam.models.parameters import chain_for_load
    chains = table1() if chains is None else dict(chains)
    cases = {load: PlantCase.build(chain) for load, chain in chains.items()}
    sp = config.set_point_N
    points = []
    for load, case in cases.items():
        points.append(find_operating_point(f"row_{load:g}N", case, load, config.default_wall_m,
                                           sp, config.D_min_m, config.D_max_m))
    for F in (config.F_min_N, config.F_max_N):
        case = cases.get(F) or PlantCase.build(chain_for_load(F, chains))
        points.append(find_operating_point(f"band_{F:g}N", case, F, config.default_wall_m, F,
                                           config.D_min_m, config.D_max_m, judged="margins"))
    row = sp if sp in cases else None
    nominal = cases[row] if row is not None else PlantCase.build(chain_for_load(sp, chains))
    row = sp
    same = next((op for op in points if op.case is nominal and op.judged == "all"), None)
    for label, wall in (("default", config.default_wall_m), ("thinnest", config.thin_wall_m),
                        ("thickest", config.thick_wall_m)):
        name = f"wall_{wall * 1e3:g}mm_{label}"
        if same is not None and wall == config.default_wall_m:
            points.append(replace(same, name=name))
            continue
        points.append(find_operating_point(name, nominal, row, wall, sp, config.D_min_m,
                                           config.D_max_m))
    return points


# --------------------------------------------------------------------------------------------
# Model reduction
# --------------------------------------------------------------------------------------------

def balanced_truncation(sys: ct.StateSpace, rel_tol: float = 1e-9) -> tuple[ct.StateSpace, np.ndarray]:
    """Square-root balanced truncation of a stable continuous system (no slycot needed).

    Gramians from the Lyapunov equations ``A Wc + Wc A^T + B B^T = 0`` and
    ``A^T Wo + Wo A + C^T C = 0``; Hankel singular values sigma_i from the SVD of ``Lo^T Lc``
    (symmetric square-root factors); the states with ``sigma_i / sigma_1 > rel_tol`` are kept.
    The H-infinity error is at most ``2 sum(dropped sigma_i)``. Returns (reduced, sigma).
    """
    import scipy.linalg as sl
    A, B, C, D = (np.asarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D))
    # one real Schur form A = U T U^T serves the stability check (the real parts of the
    # eigenvalues are T's diagonal: LAPACK standardises 2x2 blocks to equal diagonals) and both
    # Lyapunov equations (Bartels-Stewart, as scipy's solve_continuous_lyapunov does per call)
    T, U = sl.schur(A, output="real")
    if np.max(np.diag(T)) >= 0:
        raise FitError("balanced_truncation: the plant linearisation is not stable")

    def lyap(Q, trans):
        """X with op(A) X + X op(A)^T = Q, op(A) = A (trans "N") or A^T ("T")."""
        F = U.T @ Q @ U
        Y, scale, info = sl.lapack.dtrsyl(T, T, F, trana=trans,
                                          tranb="T" if trans == "N" else "N")
        if info < 0:
            raise FitError(f"balanced_truncation: LAPACK dtrsyl failed (info {info})")
        return U @ (Y / scale) @ U.T          # dtrsyl solves for scale * F (overflow guard)

    Wc = lyap(-B @ B.T, "N")
    Wo = lyap(-C.T @ C, "T")

    def factor(W):
        w, V = np.linalg.eigh(0.5 * (W + W.T))
        return V * np.sqrt(np.clip(w, 0.0, None))

    Lc, Lo = factor(Wc), factor(Wo)
    U, sigma, Vt = np.linalg.svd(Lo.T @ Lc)
    r = int(np.sum(sigma / sigma[0] > rel_tol))
    S = np.diag(sigma[:r] ** -0.5)
    T = Lc @ Vt[:r].T @ S
    Ti = S @ U[:, :r].T @ Lo.T
    red = ct.ss(Ti @ A @ T, Ti @ B, C @ T, D, inputs=sys.input_labels,
                outputs=sys.output_labels, name=sys.name)
    return red, sigma


def frequency_response_direct(A, B, C, D, s_values) -> np.ndarray:
    """``C (s I - A)^-1 B + D`` at each complex s, by a dense solve (shape (len(s), ny, nu))."""
    A, B, C, D = (np.asarray(m, dtype=float) for m in (A, B, C, D))
    eye = np.eye(A.shape[0])
    return np.array([C @ np.linalg.solve(s * eye - A, B) + D for s in np.atleast_1d(s_values)])


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------

def actuator_and_sensor(config: DesignConfig) -> tuple[ct.StateSpace, ct.StateSpace]:
    """Arm (D_cmd -> D, D_rate: 2nd order) and force sensor lag (F_c -> F_meas) models."""
    wn, zeta = config.arm_natural_frequency_rad_per_s, config.arm_damping
    arm = ct.ss([[0.0, 1.0], [-wn ** 2, -2 * zeta * wn]], [[0.0], [wn ** 2]], np.eye(2),
                np.zeros((2, 1)), inputs="D_cmd", outputs=["D", "D_rate"], name="arm")
    tau = config.force_sensor_lag_s
    if tau > 0:
        sensor = ct.ss([[-1.0 / tau]], [[1.0 / tau]], [[1.0]], [[0.0]], inputs="F_c",
                       outputs="F_meas", name="sensor")
    else:
        sensor = ct.ss(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), [[1.0]],
                       inputs="F_c", outputs="F_meas", name="sensor")
    return arm, sensor


def discrete_loop_plant(plant: ct.StateSpace, config: DesignConfig) -> ct.StateSpace:
    """The sampled plant seen by the controller: ZOH -> arm -> plant -> sensor lag -> sampler.

    Inputs D_cmd (after the computation delay) and H [m]; outputs F_meas, F_c [N], D [m],
    D_rate [m/s]. ``plant`` has inputs D, H and output F_c (deviation variables).
    """
    arm, sensor = actuator_and_sensor(config)
    G = ct.interconnect([arm, plant[["F_c"], :], sensor], inputs=["D_cmd", "H"],
                        outputs=["F_meas", "F_c", "D", "D_rate"], name="G")
    return ct.c2d(G, config.sample_time_s, method="zoh")


def delay_frequency_response(config: DesignConfig, omega) -> np.ndarray:
    return np.exp(-1j * np.asarray(omega) * config.sample_time_s * config.computation_delay_samples)


def loop_frequency_response(gains, schedule: float, Gd: ct.StateSpace, config: DesignConfig,
                            omega) -> np.ndarray:
    """``L(e^{jwTs}) = -s C z^-n G_d,F_meas<-D_cmd`` (negative-feedback convention)."""
    z = np.exp(1j * np.asarray(omega) * config.sample_time_s)
    G = frequency_response_direct(Gd.A, Gd.B[:, [0]], Gd.C[[0], :], Gd.D[[0], [0]].reshape(1, 1),
                                  z)[:, 0, 0]
    return -schedule * gains.frequency_response(omega) * delay_frequency_response(config, omega) * G


def margins_from_response(omega, L) -> dict:
    """Phase and gain margins of a loop sampled densely at ``omega`` [rad/s] (increasing).

    Gain crossover: where |L| falls through 1 (linear interpolation in log|L|); the phase
    margin is 180 deg + the unwrapped phase there (the least over crossovers). Phase
    crossovers: where the unwrapped phase passes -180 deg (mod 360); the gain margin is
    -20 log10 |L| there (the least over crossovers; +inf if there is none).
    """
    omega = np.asarray(omega, dtype=float)
    mag = np.abs(L)
    logm = np.log(mag)
    phase = np.unwrap(np.angle(L))
    pm, wc = math.inf, math.nan
    for i in np.nonzero((logm[:-1] >= 0) & (logm[1:] < 0))[0]:
        f = logm[i] / (logm[i] - logm[i + 1])
        ph = phase[i] + f * (phase[i + 1] - phase[i])
        w = omega[i] + f * (omega[i + 1] - omega[i])
        margin = math.degrees(ph) + 180.0
        margin = (margin + 180.0) % 360.0 - 180.0
        if margin < pm:
            pm, wc = margin, w
    gm, w180 = math.inf, math.nan
    shifted = (phase + math.pi) / (2 * math.pi)      # integer at every -180 deg (mod 360)
    k = np.floor(shifted)
    for i in np.nonzero(k[1:] != k[:-1])[0]:
        target = max(k[i], k[i + 1])
        f = (target - shifted[i]) / (shifted[i + 1] - shifted[i])
        m = math.exp(logm[i] + f * (logm[i + 1] - logm[i]))
        g = -20.0 * math.log10(m)
        if g < gm:
            gm, w180 = g, omega[i] + f * (omega[i + 1] - omega[i])
    return {"phase_margin_deg": pm, "gain_margin_db": gm, "crossover_rad_per_s": wc,
            "phase_crossover_rad_per_s": w180}


# --------------------------------------------------------------------------------------------
# Closed-loop step responses
# --------------------------------------------------------------------------------------------

def simulate_disturbance(gains, schedule: float, Gd: ct.StateSpace, config: DesignConfig,
                         step_m: float | None = None, duration_s: float | None = None,
                         u_lo_m: float = -math.inf, u_hi_m: float = math.inf) -> dict:
    """Sampled closed loop after a wall-thickness step (deviation variables, exact at samples).

    The controller is :class:`lapcam.pipeline.controller.PidLaw` itself (its rate limit off
    here: the arm's rate limit acts in :func:`simulate_rate_limited`); the command reaches the
    arm ``computation_delay_samples`` later. Returns time [s] and F_c, F_meas [N], D [m].
    """
    from lapcam.pipeline.controller import PidLaw
    step = config.disturbance_step_m if step_m is None else step_m
    n = int(round((config.step_duration_s if duration_s is None else duration_s)
                  / config.sample_time_s)) + 1
    A, B, C, D = (np.asarray(m) for m in (Gd.A, Gd.B, Gd.C, Gd.D))
    law = PidLaw(gains, 0.0, math.inf)
    x = np.zeros(A.shape[0])
    queue = [0.0] * config.computation_delay_samples
    out = np.zeros((n, 3))
    for k in range(n):
        u_applied = queue[0] if queue else None
        if u_applied is None:        # no computation delay: the command acts at once
            y_pre = C @ x + D @ np.array([0.0, step])
            u_applied = law.update(float(y_pre[0]), schedule, u_lo_m, u_hi_m)
        w = np.array([u_applied, step])
        y = C @ x + D @ w
        out[k] = (y[1], y[0], y[2])
        if queue:
            queue = queue[1:] + [law.update(float(y[0]), schedule, u_lo_m, u_hi_m)]
        x = A @ x + B @ w
    t = np.arange(n) * config.sample_time_s
    return {"time_s": t, "F_c_N": out[:, 0], "F_meas_N": out[:, 1], "D_m": out[:, 2]}


def settling_time_s(t, dF, tolerance_N: float) -> float:
    """Time after which |dF| stays within the tolerance (inf if it never does by the end)."""
    outside = np.nonzero(np.abs(dF) > tolerance_N)[0]
    if outside.size == 0:
        return 0.0
    if outside[-1] == len(t) - 1:
        return math.inf
    return float(t[outside[-1] + 1])


def simulate_rate_limited(gains, schedule: float, plant: ct.StateSpace, config: DesignConfig,
                          D_op_m: float, dt_s: float = 1e-3) -> dict:
    """Time-domain check with the arm's nonlinearities: 2nd-order arm whose speed is clipped to
    the rate limit and whose position stays in [D_min, D_max], integrated at ``dt_s`` (ZOH-exact
    for the linear plant and sensor), the controller at its sample time with range and rate
    limits (anti-windup), after the wall step. Absolute D; plant in deviation variables."""
    from lapcam.pipeline.controller import PidLaw
    _, sensor = actuator_and_sensor(config)
    ps = ct.c2d(ct.interconnect([plant[["F_c"], :], sensor], inputs=["D", "H"],
                                outputs=["F_meas", "F_c"]), dt_s, method="zoh")
    A, B, C, D = (np.asarray(m) for m in (ps.A, ps.B, ps.C, ps.D))
    wn, zeta = config.arm_natural_frequency_rad_per_s, config.arm_damping
    ratio = int(round(config.sample_time_s / dt_s))
    n = int(round(config.step_duration_s / dt_s)) + 1
    law = PidLaw(gains, D_op_m, config.arm_rate_limit_m_per_s)
    x = np.zeros(A.shape[0])
    D_arm, v_arm = D_op_m, 0.0
    queue = [D_op_m] * config.computation_delay_samples
    cmd = D_op_m
    step = config.disturbance_step_m
    rec = np.zeros((n, 4))
    for k in range(n):
        w = np.array([D_arm - D_op_m, step])
        y = C @ x + D @ w
        if k % ratio == 0:
            new = law.update(float(y[0]), schedule, config.D_min_m, config.D_max_m)
            if queue:
                cmd, queue = queue[0], queue[1:] + [new]
            else:
                cmd = new
        rec[k] = (y[1], D_arm, v_arm, cmd)
        x = A @ x + B @ w
        a = wn ** 2 * (cmd - D_arm) - 2 * zeta * wn * v_arm     # semi-implicit Euler, dt << 1/wn
        v_arm = min(max(v_arm + a * dt_s, -config.arm_rate_limit_m_per_s),
                    config.arm_rate_limit_m_per_s)
        D_arm = min(max(D_arm + v_arm * dt_s, config.D_min_m), config.D_max_m)
        if D_arm in (config.D_min_m, config.D_max_m):
            v_arm = 0.0
    return {"time_s": np.arange(n) * dt_s, "F_c_N": rec[:, 0], "D_m": rec[:, 1],
            "D_rate_m_per_s": rec[:, 2], "D_cmd_m": rec[:, 3]}


# --------------------------------------------------------------------------------------------
# Evaluation of gains at operating points, and the search
# --------------------------------------------------------------------------------------------

@dataclass
class LoopModel:
    """One operating point's loop: reduced plant, sampled plant, schedule factor."""

    op: OperatingPoint
    plant: ct.StateSpace          # reduced, inputs D, H; output F_c
    Gd: ct.StateSpace
    schedule: float
    hankel_sigma: np.ndarray
    reduction_error_rel: float
    step_feasible: bool = True    # can any controller settle here after the wall step


def frequency_grid(config: DesignConfig, n: int = 3000) -> np.ndarray:
    """Log-spaced [rad/s] from 1e-3 rad/s to just below the Nyquist frequency pi/Ts."""
    return np.logspace(-3, math.log10(math.pi / config.sample_time_s * 0.9999), n)


def build_loop(op: OperatingPoint, config: DesignConfig, magnet, h_ref_m: float) -> LoopModel:
    full = op.lin.ss(inputs=("plant.D", "plant.H"), outputs=("plant.F_c",))
    red, sigma = balanced_truncation(full)
    w = np.logspace(-3, math.log10(math.pi / config.sample_time_s), 25)
    Gf = frequency_response_direct(full.A, full.B, full.C, full.D, 1j * w)[:, 0, 0]
    Gr = frequency_response_direct(red.A, red.B, red.C, red.D, 1j * w)[:, 0, 0]
    err = float(np.max(np.abs(Gf - Gr) / np.abs(Gf)))
    schedule = magnet.stiffness_N_per_m(h_ref_m) / magnet.stiffness_N_per_m(op.h_m)
    return LoopModel(op, red, discrete_loop_plant(red, config), schedule, sigma, err)


def evaluate(gains, loop: LoopModel, config: DesignConfig, omega=None) -> dict:
    """Margins (frequency response on the unit circle), settling and overshoot after the wall
    step, and which specs hold, for one operating point."""
    omega = frequency_grid(config) if omega is None else omega
    L = loop_frequency_response(gains, loop.schedule, loop.Gd, config, omega)
    m = margins_from_response(omega, L)
    sim = simulate_disturbance(gains, loop.schedule, loop.Gd, config)
    dF = sim["F_c_N"]
    op = loop.op
    result = {
        "operating_point": op.name,
        "phase_margin_deg": m["phase_margin_deg"],
        "gain_margin_db": m["gain_margin_db"],
        "crossover_hz": m["crossover_rad_per_s"] / (2 * math.pi),
        "phase_crossover_hz": m["phase_crossover_rad_per_s"] / (2 * math.pi),
        "settling_s": settling_time_s(sim["time_s"], dF, config.settling_tolerance_N),
        "overshoot_N": float(max(np.max(dF), 0.0)),
        "peak_drop_N": float(-np.min(dF)),
        "schedule": loop.schedule,
    }
    result["margins_met"] = bool(result["phase_margin_deg"] >= config.phase_margin_spec_deg
                                 and result["gain_margin_db"] >= config.gain_margin_spec_dB)
    result["settling_met"] = bool(result["settling_s"] <= config.settling_time_spec_s)
    result["overshoot_met"] = bool(op.F_c_N + result["overshoot_N"] <= config.F_max_N)
    result["reachable"] = op.reachable
    return result


def gains_from(config: DesignConfig, kp: float, ki: float, kd_ratio: float):
    from lapcam.pipeline.controller import PidGains
    return PidGains(kp, ki, kp * kd_ratio, config.derivative_filter_s, config.sample_time_s)


def design_gains(loops: list[LoopModel], config: DesignConfig):
    """Grid search: the gains meeting the margins (plus the buffer) at every operating point with
    the shortest worst settling time over the reachable points whose force is below F_max (ties:
    larger least phase margin). Margins for the whole grid come from precomputed plant frequency
    responses; settling is simulated for the candidates that pass, best margin-proxy first."""
    omega = frequency_grid(config, 1500)
    z = np.exp(1j * omega * config.sample_time_s)
    plant_fr = []
    for lp in loops:
        Gd = lp.Gd
        G = frequency_response_direct(Gd.A, Gd.B[:, [0]], Gd.C[[0], :],
                                      Gd.D[[0], [0]].reshape(1, 1), z)[:, 0, 0]
        plant_fr.append(-lp.schedule * delay_frequency_response(config, omega) * G)
    kps = np.geomspace(config.kp_min_m_per_N, config.kp_max_m_per_N, int(config.n_grid))
    kis = np.geomspace(config.ki_min_m_per_Ns, config.ki_max_m_per_Ns, int(config.n_grid))
    ratios = config.kd_ratios_s if config.controller_type == "PID" else (0.0,)
    passing = []
    for kd_ratio in ratios:
        for kp in kps:
            for ki in kis:
                g = gains_from(config, kp, ki, kd_ratio)
                C = g.frequency_response(omega)
                worst_pm, worst_gm = math.inf, math.inf
                for P in plant_fr:
                    m = margins_from_response(omega, C * P)
                    worst_pm = min(worst_pm, m["phase_margin_deg"])
                    worst_gm = min(worst_gm, m["gain_margin_db"])
                    if worst_pm < config.phase_margin_spec_deg + config.margin_buffer_deg or \
                            worst_gm < config.gain_margin_spec_dB + config.margin_buffer_dB:
                        break
                else:
                    passing.append((g, worst_pm, worst_gm))
    if not passing:
        raise FitError("design: no gains on the search grid meet the margin specs at every "
                       "operating point; widen the grid or relax design.margin_buffer_*")
    judged = [lp for lp in loops if lp.op.judged == "all" and lp.op.reachable
              and lp.step_feasible]
    best, best_key = None, None
    # most integral action first (disturbance rejection), then judge by settling
    for g, pm, gm in sorted(passing, key=lambda c: -c[0].ki_m_per_Ns)[:400]:
        worst = 0.0
        for lp in judged:
            sim = simulate_disturbance(g, lp.schedule, lp.Gd, config)
            worst = max(worst, settling_time_s(sim["time_s"], sim["F_c_N"],
                                               config.settling_tolerance_N))
            if best_key is not None and worst > best_key[0]:
                break
        key = (worst, -pm)
        if best_key is None or key < best_key:
            best, best_key = g, key
    return best, {"candidates_meeting_margins": len(passing), "worst_settling_s": best_key[0],
                  "grid_points": len(kps) * len(kis) * len(ratios)}


# --------------------------------------------------------------------------------------------
# Checks of the linearisation against the nonlinear model
# --------------------------------------------------------------------------------------------

def dc_gain_check(op: OperatingPoint, dD_m: float = 5e-5) -> dict:
    """Static gain dF_c/dD of the linearisation (``-C A^-1 B + D``, full order) against the
    central finite difference of ``rest_state``'s F_c over D (+-dD) at the operating point."""
    lin = op.lin
    iD = lin.input_names.index("plant.D")
    iF = lin.output_names.index("plant.F_c")
    dc = float(-(lin.C[iF] @ np.linalg.solve(lin.A, lin.B[:, iD])) + lin.D[iF, iD])
    fd = (op.case.rest_force_N(op.D_m + dD_m, op.wall_m)
          - op.case.rest_force_N(op.D_m - dD_m, op.wall_m)) / (2 * dD_m)
    return {"linear_N_per_m": dc, "finite_difference_N_per_m": float(fd),
            "relative_difference": abs(dc - fd) / abs(fd)}


def step_check(op: OperatingPoint, reduced: ct.StateSpace, step_m: float = 1e-4,
               duration_s: float = 1.0, n: int = 101) -> dict:
    """Small step of D (default 0.1 mm) from rest: the nonlinear plant (CVODES via
    ``models.base.simulate``) against the reduced linear model's step response (ct.step_response,
    the same zero-order-held input)."""
    pl = op.case.plant
    t = np.linspace(0.0, duration_s, n)
    u0 = op.case.inputs(op.D_m, op.wall_m)
    u1 = u0.copy()
    u1[pl.index("inputs", "plant.D")] += step_m
    nl = simulate(pl, t, lambda _t: u1, x0=op.lin.x, rtol=1e-8, atol=1e-10)
    dF_nl = nl["plant.F_c"] - op.F_c_N
    lin = ct.step_response(reduced[["F_c"], ["D"]], t).outputs.ravel() * step_m
    return {"time_s": t, "nonlinear_dF_N": dF_nl, "linear_dF_N": lin,
            "max_abs_difference_N": float(np.max(np.abs(dF_nl - lin))),
            "step_amplitude_N": float(np.max(np.abs(lin)))}


# --------------------------------------------------------------------------------------------
# The stage
# --------------------------------------------------------------------------------------------

def _finite(v):
    """JSON-safe number: inf/NaN become strings."""
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, float, np.floating, np.integer)):
        v = float(v)
        return v if math.isfinite(v) else str(v)
    return v


def step_feasibility(op: OperatingPoint, config: DesignConfig) -> dict:
    """Can ANY controller settle at this point after the wall step? After the step the same
    force needs the same h and delta, so the gap must move by exactly minus the step:
    ``D_after = D_needed - step``. If that is outside [D_min, D_max] no controller can bring
    the force back; the force at the range's end on the new wall is given (rest relation)."""
    step = config.disturbance_step_m
    # an OperatingPoint built without D_needed_m (NaN): at a reachable point it is D itself
    D_needed = op.D_needed_m if math.isfinite(op.D_needed_m) else op.D_m
    D_after = D_needed - step
    feasible = bool(op.reachable and config.D_min_m <= D_after <= config.D_max_m)
    out = {"D_after_step_needed_m": float(D_after), "step_feasible": feasible}
    if not feasible:
        D_end = min(max(D_after, config.D_min_m), config.D_max_m)
        out["F_c_at_range_end_after_step_N"] = op.case.static_force_N(D_end, op.wall_m + step)
    return out


def feasibility_summary(points: list[OperatingPoint], config: DesignConfig) -> dict:
    """What the magnet and the arm can reach at all (numbers for controller.json): the force at
    D = D_min on the thickest wall, the thickest wall on which the set point is reachable, and
    the force a SUDDEN wall thinning by the disturbance step gives at the default point before
    anything moves (tissue dashpots locked: the pull at h - step, minus the weight)."""
    ref = next(op for op in points if op.name.endswith("_default"))
    case = ref.case
    thick = next(op for op in points if op.name.endswith("_thickest"))
    sp = config.set_point_N
    e = case.params.magnet.e_s_m + case.params.magnet.e_r_m

    def excess(H):
        return case.static_force_N(config.D_min_m, H) - sp

    lo, hi = config.thin_wall_m * 0.5, 0.2
    H_max = brentq(excess, lo, hi, xtol=1e-7) if excess(lo) > 0 > excess(hi) else math.nan
    step = config.disturbance_step_m
    sudden = case.magnet_model().pull_N(ref.h_m - step) - case.weight_N
    return {
        "set_point_N": sp,
        "thickest_wall_m": thick.wall_m,
        "D_needed_on_thickest_wall_m": thick.D_needed_m,
        "F_c_at_D_min_on_thickest_wall_N": case.static_force_N(config.D_min_m, thick.wall_m),
        "thickest_wall_with_set_point_reachable_m": H_max,
        "sudden_thinning_step_m": step,
        "F_c_right_after_sudden_thinning_N": sudden,
        "sudden_thinning_overloads": bool(sudden > config.F_max_N),
        "h_at_default_point_m": ref.h_m,
        "e_s_plus_e_r_m": e,
        "note": ("a wall thinning faster than the arm (rate limit) cannot be followed by any "
                 "controller: the pull rises as (h/(h - dH))^4 at once; the closed-loop "
                 "scenarios thin the wall at a rate the arm can follow"),
    }


def judge(gains, lp: LoopModel, config: DesignConfig, feas: dict | None = None) -> dict:
    """Everything the design reports for one operating point, and whether its specs hold:
    :func:`evaluate` (margins, linear settling and overshoot), the loop with the arm's rate and
    range limits (:func:`simulate_rate_limited`; settling and overshoot judged on the worse of
    the two), :func:`step_feasibility`, and the notes where no controller can meet a spec.
    ``feas``: a precomputed :func:`step_feasibility` result."""
    op = lp.op
    feas = step_feasibility(op, config) if feas is None else feas
    r = evaluate(gains, lp, config)
    rl = simulate_rate_limited(gains, lp.schedule, lp.plant, config, op.D_m)
    dF = rl["F_c_N"]
    r["settling_linear_s"] = r["settling_s"]
    r["overshoot_linear_N"] = r["overshoot_N"]
    r["settling_rate_limited_s"] = settling_time_s(rl["time_s"], dF,
                                                   config.settling_tolerance_N)
    r["overshoot_rate_limited_N"] = float(max(np.max(dF), 0.0))
    # judged on the arm as it is (rate and range limits) and on the linear loop
    r["settling_s"] = max(r["settling_linear_s"], r["settling_rate_limited_s"])
    r["overshoot_N"] = max(r["overshoot_linear_N"], r["overshoot_rate_limited_N"])
    r["settling_met"] = bool(r["settling_s"] <= config.settling_time_spec_s)
    r["overshoot_met"] = bool(op.F_c_N + r["overshoot_N"] <= config.F_max_N)
    r["max_arm_speed_m_per_s"] = float(np.max(np.abs(rl["D_rate_m_per_s"])))
    r["D_range_m"] = [float(np.min(rl["D_m"])), float(np.max(rl["D_m"]))]
    r.update(feas)
    r["specs_judged"] = op.judged
    r["physically_infeasible"] = False
    notes = []
    if not op.reachable:
        r["settling_met"] = False
        r["physically_infeasible"] = True
        notes.append(f"set point {op.target_F_c_N:g} N needs D = {op.D_needed_m * 1e3:.2f} mm,"
                     f" outside the arm's range [{config.D_min_m * 1e3:g}, "
                     f"{config.D_max_m * 1e3:g}] mm; at D = {op.D_m * 1e3:g} mm the magnet "
                     f"gives {op.F_c_N:.3f} N (the loop saturates there; margins are those "
                     f"of the unsaturated linear loop at that D)")
    elif not r["step_feasible"]:
        r["physically_infeasible"] = not r["settling_met"]
        notes.append(f"after the +{config.disturbance_step_m * 1e3:g} mm wall step "
                     f"{op.target_F_c_N:g} N needs D = "
                     f"{r['D_after_step_needed_m'] * 1e3:.2f} mm; at the "
                     f"range's end the force is {r['F_c_at_range_end_after_step_N']:.3f} N")
    if op.judged == "margins":
        r["physically_infeasible"] = False     # settling/overshoot are not specs here
        notes.append("band edge: the loop passes through this force but does not regulate "
                     "to it; only the margins are specs here (settling and overshoot shown "
                     "for information)")
        r["all_met"] = bool(r["margins_met"])
    else:
        r["all_met"] = bool(r["margins_met"] and r["settling_met"] and r["overshoot_met"])
    if notes:
        r["note"] = "; ".join(notes)
    r.update({"op": op.summary(), "reduced_order": lp.plant.nstates,
              "reduction_error_rel": lp.reduction_error_rel,
              "dc_gain_N_per_m": float(ct.dcgain(lp.plant[["F_c"], ["D"]]))})
    return r


def design(config: DesignConfig, chains: dict[float, VoigtChain] | None = None) -> dict:
    """Operating points, loops, gains and their evaluation (everything the outputs show);
    ``chains`` as in :func:`operating_points` (default Table I)."""
    from lapcam.pipeline.controller import MagnetModel
    magnet = MagnetModel()
    points = operating_points(config, chains)
    ref = next(op for op in points if op.name.endswith("_default"))
    loops, built = [], {}
    for op in points:                  # an alias point (same linearisation) reuses its loop
        lp = built.get(id(op.lin))
        lp = build_loop(op, config, magnet, ref.h_m) if lp is None else replace(lp, op=op)
        built[id(op.lin)] = lp
        loops.append(lp)
    feas = {}
    for lp in loops:
        feas[lp.op.name] = step_feasibility(lp.op, config)
        lp.step_feasible = feas[lp.op.name]["step_feasible"]
        log.info("%s: D = %.3f mm (needed %.3f), F_c = %.3f N, h = %.2f mm, reduced to %d states "
                 "(rel. error %.1e), schedule %.3f, step feasible %s", lp.op.name,
                 lp.op.D_m * 1e3, lp.op.D_needed_m * 1e3, lp.op.F_c_N, lp.op.h_m * 1e3,
                 lp.plant.nstates, lp.reduction_error_rel, lp.schedule, lp.step_feasible)
    gains, search = design_gains(loops, config)
    rows = [judge(gains, lp, config, feas[lp.op.name]) for lp in loops]
    return {"gains": gains, "loops": loops, "rows": rows, "search": search, "ref": ref,
            "magnet": magnet, "feasibility": feasibility_summary(points, config)}


def controller_json(result: dict, config: DesignConfig, checks: dict) -> dict:
    g, ref = result["gains"], result["ref"]
    rows = result["rows"]
    magnet = result["magnet"]
    return {
        "controller": {
            "type": config.controller_type, "form": "velocity (incremental) PID, "
            "u_k = sat(u_{k-1} + clip(s_k (v_k - v_{k-1}), rate Ts)), error e = F_meas - F_ref",
            "kp_m_per_N": g.kp_m_per_N, "ki_m_per_Ns": g.ki_m_per_Ns,
            "kd_m_s_per_N": g.kd_m_s_per_N, "derivative_filter_s": g.derivative_filter_s,
            "sample_time_s": g.sample_time_s,
            "computation_delay_samples": config.computation_delay_samples,
            "gain_schedule": {"kind": "magnet_stiffness",
                              "formula": "s = k_m(h_ref) / k_m(h_meas), k_m = -dF_my/dh",
                              "h_ref_m": ref.h_m,
                              "k_m_ref_N_per_m": magnet.stiffness_N_per_m(ref.h_m)},
        },
        "set_point_N": config.set_point_N,
        "limits": {"F_min_N": config.F_min_N, "F_max_N": config.F_max_N,
                   "D_min_m": config.D_min_m, "D_max_m": config.D_max_m,
                   "arm_rate_limit_m_per_s": config.arm_rate_limit_m_per_s},
        "loop": {"arm_natural_frequency_Hz": config.arm_natural_frequency_Hz,
                 "arm_damping": config.arm_damping,
                 "force_sensor_lag_s": config.force_sensor_lag_s,
                 "disturbance_step_m": config.disturbance_step_m},
        "specs": {"phase_margin_deg_min": config.phase_margin_spec_deg,
                  "gain_margin_db_min": config.gain_margin_spec_dB,
                  "settling_time_s_max": config.settling_time_spec_s,
                  "settling_tolerance_N": config.settling_tolerance_N,
                  "peak_force_after_step_N_max": config.F_max_N},
        "achieved": {
            "all_met": all(r["all_met"] for r in rows),
            "met_at": [r["operating_point"] for r in rows if r["all_met"]],
            "not_met_at": [r["operating_point"] for r in rows if not r["all_met"]],
            "worst_phase_margin_deg": min(r["phase_margin_deg"] for r in rows),
            "worst_gain_margin_db": min(r["gain_margin_db"] for r in rows),
            "operating_points": [{k: _finite(v) if not isinstance(v, (dict, list)) else v
                                  for k, v in r.items()} for r in rows],
        },
        "tissue_parameters": result.get("tissue_parameters", "Table I"),
        "feasibility": result.get("feasibility", {}),
        "operating_point_reading": (
            "row_<L>N: the tissue of Table I row L at the set point (the loop regulates every "
            "patient to the set point); band_<F>N: the band's edges with their own rows, margins "
            "only; wall_<H>mm: walls at the set point. physically_infeasible marks a spec no "
            "controller can meet with this magnet and arm (see note)"),
        "linearisation_checks": checks,
        "design_search": result["search"],
    }


MARGIN_COLUMNS = ["operating_point", "phase_margin_deg", "gain_margin_db", "crossover_hz",
                  "settling_s", "overshoot_N"]
# after the columns: which specs apply, whether they hold, and what no controller can do
MARGIN_FLAG_COLUMNS = ["specs_judged", "all_met", "physically_infeasible", "note"]


def plot_bode_nyquist(result: dict, config: DesignConfig, bode_path, nyquist_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    omega = frequency_grid(config, 1500)
    f = omega / (2 * math.pi)
    fig, (am, ap) = plt.subplots(2, 1, figsize=(8, 7), dpi=110, sharex=True)
    fig2, ax = plt.subplots(figsize=(6.5, 6.5), dpi=110)
    colours = plt.cm.viridis(np.linspace(0, 0.95, len(result["loops"])))
    for c, lp in zip(colours, result["loops"]):
        L = loop_frequency_response(result["gains"], lp.schedule, lp.Gd, config, omega)
        am.semilogx(f, 20 * np.log10(np.abs(L)), color=c, lw=1, label=lp.op.name)
        ap.semilogx(f, np.degrees(np.unwrap(np.angle(L))), color=c, lw=1)
        ax.plot(L.real, L.imag, color=c, lw=1, label=lp.op.name)
        ax.plot(L.real, -L.imag, color=c, lw=0.6, ls=":")
    am.axhline(0, color="k", lw=0.6)
    am.axhline(-config.gain_margin_spec_dB, color="r", lw=0.6, ls="--")
    ap.axhline(-180, color="k", lw=0.6)
    ap.axhline(-180 + config.phase_margin_spec_deg, color="r", lw=0.6, ls="--")
    am.set_ylabel("|L| [dB]")
    ap.set_ylabel("phase L [deg]")
    ap.set_xlabel("frequency [Hz]")
    am.set_ylim(-60, 60)
    am.legend(fontsize=6, ncol=2)
    for a in (am, ap):
        a.grid(alpha=0.3, which="both")
    am.set_title("Loop transfer L = -s C(z) z^-n G(z) at every operating point "
                 "(red: spec limits)", fontsize=9)
    fig.tight_layout()
    fig.savefig(bode_path, format="png")
    th = np.linspace(0, 2 * math.pi, 200)
    ax.plot(np.cos(th), np.sin(th), color="grey", lw=0.5)
    pm = math.radians(config.phase_margin_spec_deg)
    ax.plot([0, -math.cos(pm)], [0, -math.sin(pm)], color="r", lw=0.6, ls="--")
    gm = 10 ** (-config.gain_margin_spec_dB / 20)
    ax.plot([-gm], [0], "r|", ms=12)
    ax.plot([-1], [0], "k+", ms=10)
    ax.set_xlim(-2, 1)
    ax.set_ylim(-2, 1)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    ax.set_xlabel("Re L")
    ax.set_ylabel("Im L")
    ax.set_title("Nyquist (zoom on -1; red: PM and GM spec limits)", fontsize=9)
    fig2.tight_layout()
    fig2.savefig(nyquist_path, format="png")
    plt.close(fig)
    plt.close(fig2)


def plot_steps(result: dict, config: DesignConfig, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (af, ad) = plt.subplots(2, 1, figsize=(8, 7), dpi=110, sharex=True)
    colours = plt.cm.viridis(np.linspace(0, 0.95, len(result["loops"])))
    for c, lp in zip(colours, result["loops"]):
        lin = simulate_disturbance(result["gains"], lp.schedule, lp.Gd, config)
        rl = simulate_rate_limited(result["gains"], lp.schedule, lp.plant, config, lp.op.D_m)
        af.plot(lin["time_s"], lp.op.F_c_N + lin["F_c_N"], color=c, lw=0.8, ls="--")
        af.plot(rl["time_s"], lp.op.F_c_N + rl["F_c_N"], color=c, lw=1.0, label=lp.op.name)
        ad.plot(rl["time_s"], rl["D_m"] * 1e3, color=c, lw=1.0)
    af.axhspan(config.F_min_N, config.F_max_N, color="g", alpha=0.08)
    af.axhline(config.F_min_N, color="r", lw=0.6)
    af.axhline(config.F_max_N, color="r", lw=0.6)
    af.axvline(config.settling_time_spec_s, color="k", lw=0.5, ls=":")
    af.set_ylabel("contact force F_c [N]")
    ad.set_ylabel("stator gap D [mm]")
    ad.set_xlabel("time after the wall-thickness step [s]")
    af.legend(fontsize=6, ncol=2)
    af.set_title(f"+{config.disturbance_step_m * 1e3:g} mm wall step: linear sampled loop "
                 "(dashed), arm rate/range limited (solid); band [F_min, F_max]", fontsize=9)
    for a in (af, ad):
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)


def plot_linearisation(check: dict, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    t = check["time_s"]
    ax.plot(t, check["nonlinear_dF_N"] * 1e3, label="nonlinear plant (CVODES)")
    ax.plot(t, check["linear_dF_N"] * 1e3, "--", label="reduced linearisation")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("change of F_c [mN]")
    ax.set_title("Small step of D (+0.1 mm) at the default operating point", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)


def write_outputs(result: dict, config: DesignConfig, out_dir: Path) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ref_loop = next(lp for lp in result["loops"] if lp.op is result["ref"])
    dc = dc_gain_check(result["ref"])
    step = step_check(result["ref"], ref_loop.plant)
    checks = {"operating_point": result["ref"].name, "dc_gain": dc,
              "small_step": {"step_m": 1e-4,
                             "max_abs_difference_N": step["max_abs_difference_N"],
                             "step_amplitude_N": step["step_amplitude_N"]}}
    doc = controller_json(result, config, checks)
    cols = MARGIN_COLUMNS + MARGIN_FLAG_COLUMNS
    frame = pd.DataFrame([{k: r.get(k, "") for k in cols} for r in result["rows"]], columns=cols)
    for c in ("all_met", "physically_infeasible"):
        frame[c] = frame[c].map(lambda b: "true" if b else "false")
    atomic_write(out_dir / "margins.csv",
                 lambda tmp: frame.to_csv(tmp, index=False, float_format="%.6g"))
    # The same table for `dvc metrics show/diff` (DVC reads JSON, not CSV).
    write_metrics_json(out_dir / "margins.json", result["rows"], ["operating_point"],
                       [c for c in MARGIN_COLUMNS if c != "operating_point"] + ["all_met"])
    atomic_write(out_dir / "controller.json",
                 lambda tmp: Path(tmp).write_text(json.dumps(doc, indent=2, default=_finite)
                                                   + "\n"))
    tmp_b, tmp_n = out_dir / ".bode.png.tmp", out_dir / ".nyquist.png.tmp"
    try:
        plot_bode_nyquist(result, config, tmp_b, tmp_n)
        os.replace(tmp_b, out_dir / "bode.png")
        os.replace(tmp_n, out_dir / "nyquist.png")
    finally:
        tmp_b.unlink(missing_ok=True)
        tmp_n.unlink(missing_ok=True)
    atomic_write(out_dir / "step_response.png", lambda tmp: plot_steps(result, config, tmp))
    atomic_write(out_dir / "linearisation_check.png",
                  lambda tmp: plot_linearisation(step, tmp))
    return doc


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path,
                        help="output folder (created): controller.json, margins.csv, bode.png, "
                             "nyquist.png, step_response.png, linearisation_check.png")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"),
                        help="parameter file; its `design:` section (default: params.yaml)")
    parser.add_argument("--parameters", type=Path, default=None,
                        help="fitted tissue parameters (`lapcam fit`'s parameters.csv, its "
                             "4-element rows per load) for the load rows; default: Table I")


def within_model_range(chains: dict[float, VoigtChain]) -> tuple[dict, list[str]]:
    """Fitted chains made valid for the tissue model's declared parameter ranges.

    A 4-element fit where the data support 3 elements holds one very stiff element (README,
    "How many elements?": E up to about 1e12 N/m); the model declares E_i, eta_i in
    [min, max]. Such an element is effectively rigid: it is replaced by E = E_max with
    eta = min(E_max tau, eta_max), which changes the chain's static compliance by 1/E_max
    (1e-9 m/N against about 1e-4 m/N: 1e-5 relative). Returns (chains, messages)."""
    t = build_tissue(default_plant_tissue())
    rng = {v.name: (v.min, v.max) for v in t.parameters}
    out, notes = {}, []
    for load, c in chains.items():
        E, eta = list(c.stiffness_N_per_m), list(c.viscosity_Ns_per_m)
        for i in range(len(E)):
            (E_lo, E_hi), (n_lo, n_hi) = rng[f"tissue.E{i + 1}"], rng[f"tissue.eta{i + 1}"]
            if not (E_lo <= E[i] <= E_hi and n_lo <= eta[i] <= n_hi):
                tau = eta[i] / E[i]
                newE = min(max(E[i], E_lo), E_hi)
                newEta = min(max(newE * tau, n_lo), n_hi)
                notes.append(f"{load:g} N row, element {i + 1}: E {E[i]:.4g} N/m, eta "
                             f"{eta[i]:.4g} N.s/m outside the model's range; set to "
                             f"{newE:.4g} N/m, {newEta:.4g} N.s/m (compliance change "
                             f"{abs(1 / newE - 1 / E[i]):.2g} m/N of {sum(1 / e for e in E):.3g})")
                E[i], eta[i] = newE, newEta
        out[load] = VoigtChain(tuple(E), tuple(eta))
    return out, notes


def run(args: argparse.Namespace) -> int:
    from lapcam.models.parameters import read_fitted_parameters
    config = load_section(args.params, "design", DesignConfig)
    chains = None
    if args.parameters:
        chains, notes = within_model_range(read_fitted_parameters(args.parameters))
        for n in notes:
            log.warning("%s: %s", args.parameters, n)
    result = design(config, chains)
    result["tissue_parameters"] = str(args.parameters) if args.parameters else "Table I"
    doc = write_outputs(result, config, args.out)
    g = result["gains"]
    log.info("gains: Kp = %.4g m/N, Ki = %.4g m/(N.s), Kd = %.4g m.s/N (%s, Ts = %g s)",
             g.kp_m_per_N, g.ki_m_per_Ns, g.kd_m_s_per_N, config.controller_type,
             g.sample_time_s)
    for r in result["rows"]:
        log.info("%-22s PM %6.1f deg  GM %5.1f dB  fc %5.2f Hz  settle %.2f s (rate-limited "
                 "%.2f s)  overshoot %.3f N  %s", r["operating_point"], r["phase_margin_deg"],
                 r["gain_margin_db"], r["crossover_hz"], r["settling_s"],
                 r["settling_rate_limited_s"], r["overshoot_N"],
                 "met" if r["all_met"] else "NOT met")
    log.info("all specs met: %s; wrote %s", doc["achieved"]["all_met"], args.out)
    return 0
