"""The composed plant: capsule + tissue + magnet as one explicit ODE (docs/models.md 2.2-2.4).

Inputs are what the robot arm and the patient give it, outputs what the sensors see:

    inputs   plant.D [m]      stator-to-skin gap (the force controller's actuator)
             plant.x_s [m]    stator lateral position
             plant.psi_s [rad] stator yaw
             plant.H [m]      abdominal wall thickness
    outputs  plant.F_c [N]    contact force = tissue normal force F_n (FlexiForce sensors)
             plant.h [m]      stator-rotor centre distance (Hall-effect estimate)
             plant.contact_length [m]  contact arc r (theta_F + theta_B) (ribbon potentiometers)
             plant.x [m], plant.psi [rad], plant.delta [m], plant.F_x [N], plant.F_m [N]

Wiring (the three builders' equations are not rewritten: their CasADi functions are called on
the plant's symbols):

    tissue.delta = capsule.delta            tissue.v = capsule.v_x      tissue.omega = capsule.omega
    magnet.dx = x_s - x     magnet.h = H + D + e_s + e_r - delta     magnet.dpsi = psi_s - psi
    capsule.F_mx = magnet.F_x   capsule.F_my = magnet.F_y   capsule.T_m = magnet.T
    capsule.F_n = tissue.F_n    capsule.F_x = tissue.F_x    capsule.T_t = tissue.T

so ``m x'' = F_mx - F_x``, ``m delta'' = F_my(h) - m g - F_n`` and ``I psi'' = T_m - T_t`` (Eq. 5).
The tissue is fixed in the world and the capsule slides over it at v_x, which is the tissue
model's sliding speed (its frame moves with the capsule). There is no algebraic loop: the
tissue's inputs are capsule states, and the capsule's outputs do not depend on its inputs.
Yaw psi is right-handed about +y (up), so a point of the capsule at axial position l moves
at ``omega * l`` along +x: the tissue's pan slices at ``v + omega * l``. The pan model assumes
the capsule axis stays near perpendicular to x (small psi while sliding).
States: the capsule's six (scaled to mm, mm/s, rad, rad/s) followed by the tissue's. Their
start values are the rest state at the inputs' start values (:func:`rest_state`: D = 10 mm,
H = 26 mm, stator at 0), so an importer starts with the capsule anchored, not hitting the wall.
Parameters: every component's parameters (same names, e.g. ``capsule.m``, ``magnet.m_s``)
plus ``plant.e_s``, ``plant.e_r`` [m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np
from lapcam.models.base import ComponentModel, SymbolicCache, Variable, default_experiment
from lapcam.models.capsule import CapsuleParams, build_capsule
from lapcam.models.errors import ParameterError
from lapcam.models.geometry import centre_distance_m
from lapcam.models.magnet import MagnetParams, build_magnet
from lapcam.models.tissue import TissueParams, build_tissue
from lapcam.models.tissue_models import check_tissue_model
from lapcam.models.tissue_layer import LAYER_PLANT_GRID, LayerTissueParams, build_tissue_layer
from scipy.optimize import brentq

#: Mesh of the plant's default tissue bed, kept small because the plant is exported and
#: integrated in closed loop: 40 cells on [-r, r] (0.625 mm, about 16 cells in contact at
#: 1 mm indentation; the tissue's default outer cells beyond r) and 2 pan slices (l = +-L/4,
#: which makes the Coulomb part of the pan torque exact: the mean of |l| over the slices is
#: L/4, as over the capsule). Measured against the tissue's independent steady solver at
#: delta = 1 mm: F_n within 0.4 % and F_p within 0.9 % at 10-100 mm/s; static F_n within
#: 0.8 % of the closed form for delta = 0.5-1.5 mm.
PLANT_TISSUE_CELLS = 40
PLANT_TISSUE_SLICES = 2

#: Contact smoothing [Pa] of the plant's bed. With the capsule free to move, cells enter and
#: leave contact all the time; smoothed over 1 Pa (gap 3e-10 m at k_pen) the right-hand side is
#: in effect non-smooth there and CVODES at rtol 1e-8 fails ("error test failed repeatedly")
#: when the stator moves. 100 Pa (gap 3e-8 m, 4 % of the mean contact pressure at 2 N) lets it
#: through; it changes F_n by at most eps/2 on one edge cell (<= 0.12 %), typically far less.
PLANT_CONTACT_SMOOTHING_PA = 100.0


def default_plant_tissue(model: str = "bed") -> TissueParams:
    """The tissue's defaults on the plant's mesh with ``PLANT_CONTACT_SMOOTHING_PA`` and
    ``PLANT_TISSUE_SLICES`` pan slices: the bed's ``PLANT_TISSUE_CELLS`` uniform cells under
    the capsule, or the layer's ``LAYER_PLANT_GRID`` (the same number of states)."""
    check_tissue_model(model, "default_plant_tissue(model)")
    if model == "layer":
        return LayerTissueParams(n_slices=PLANT_TISSUE_SLICES,
                                 contact_smoothing_Pa=PLANT_CONTACT_SMOOTHING_PA,
                                 **LAYER_PLANT_GRID)
    return replace(TissueParams(), n_cells=PLANT_TISSUE_CELLS, n_slices=PLANT_TISSUE_SLICES,
                   contact_smoothing_Pa=PLANT_CONTACT_SMOOTHING_PA)


def tissue_model_of(params: TissueParams) -> str:
    """The name of the tissue model that ``params`` build."""
    return "layer" if isinstance(params, LayerTissueParams) else "bed"


def build_tissue_model(params: TissueParams) -> ComponentModel:
    """The tissue model of ``params``: the layer for LayerTissueParams, else the bed."""
    return build_tissue_layer(params) if isinstance(params, LayerTissueParams) \
        else build_tissue(params)


@dataclass(frozen=True)
class PlantParams:
    """Parameters of the composed plant; the capsule's radius and length must be the tissue's."""

    tissue: TissueParams = field(default_factory=default_plant_tissue)
    capsule: CapsuleParams = field(default_factory=CapsuleParams)
    magnet: MagnetParams = field(default_factory=MagnetParams)

    def __post_init__(self):
        for name, kind in (("tissue", TissueParams), ("capsule", CapsuleParams),
                           ("magnet", MagnetParams)):
            if not isinstance(getattr(self, name), kind):
                raise ParameterError(f"PlantParams.{name} must be a {kind.__name__}, got "
                                     f"{type(getattr(self, name)).__name__}")
        for what in ("radius_m", "length_m"):
            c, t = getattr(self.capsule, what), getattr(self.tissue, what)
            if not math.isclose(c, t, rel_tol=1e-12, abs_tol=0.0):
                raise ParameterError(f"PlantParams: capsule.{what} = {c} but tissue.{what} = {t}; "
                                     f"the tissue's contact geometry must be the capsule's")


def _feels_wall(tissue: ComponentModel) -> bool:
    """Whether the tissue model's response depends on the wall thickness (input tissue.H)."""
    return any(v.name == "tissue.H" for v in tissue.inputs)


def _output(model: ComponentModel, y: ca.SX, name: str) -> ca.SX:
    return y[model.index("outputs", name)]


def _plant_variables(capsule: ComponentModel, tissue: ComponentModel, magnet: ComponentModel,
                     e_s_m: float, e_r_m: float, h_min_m: float, h_max_m: float):
    """The Plant's (outputs, inputs, parameters) variables, in the order of its ``y``, ``u``
    and ``p`` (:func:`compose_plant`); ranges come from the components' declarations."""
    def declared(model, name):  # the declared range of a component's output
        v = model.outputs[model.index("outputs", name)]
        return {"min": v.min, "max": v.max}

    outputs = (
        Variable("plant.F_c", "N", "contact force on the capsule (tissue normal force, what the "
                 "FlexiForce sensors measure)", nominal=1.0, **declared(tissue, "tissue.F_n")),
        Variable("plant.h", "m", "stator-rotor magnet centre distance H + D + e_s + e_r - delta "
                 "(Hall-effect estimate); the range is the magnet model's validity",
                 min=h_min_m, max=h_max_m, nominal=0.05),
        Variable("plant.contact_length", "m", "contact arc length r (theta_F + theta_B) "
                 "(ribbon potentiometers)", nominal=0.01, **declared(tissue, "tissue.arc")),
        Variable("plant.x", "m", "capsule lateral position", nominal=1e-3,
                 **declared(capsule, "capsule.x")),
        Variable("plant.psi", "rad", "capsule yaw angle", nominal=1.0,
                 **declared(capsule, "capsule.psi")),
        Variable("plant.delta", "m", "indentation of the capsule into the wall", nominal=1e-3,
                 **declared(capsule, "capsule.delta")),
        Variable("plant.F_x", "N", "tissue horizontal resisting force, positive against +x "
                 "motion", nominal=0.1, **declared(tissue, "tissue.F_x")),
        Variable("plant.F_m", "N", "vertical magnetic pull on the capsule, positive up",
                 nominal=1.0, **declared(magnet, "magnet.F_y")),
    )
    wall = next((v for v in tissue.inputs if v.name == "tissue.H"), None)
    inputs = (
        Variable("plant.D", "m", "stator-to-skin gap set by the robot arm", min=0.0, max=0.060,
                 start=0.010, nominal=0.01),
        Variable("plant.x_s", "m", "stator lateral position", min=-1.0, max=1.0, start=0.0,
                 nominal=0.01),
        Variable("plant.psi_s", "rad", "stator yaw angle", min=-100.0, max=100.0, start=0.0,
                 nominal=1.0),
        Variable("plant.H", "m", "abdominal wall thickness (insufflated)" + (
            ": the tissue layer's thickness (its influence matrices' range)" if wall else ""),
            min=wall.min if wall else 0.0, max=wall.max if wall else 0.2, start=0.026,
            nominal=0.026),
    )
    parameters = capsule.parameters + tissue.parameters + magnet.parameters + (
        Variable("plant.e_s", "m", "depth of the stator magnet's centre in its housing",
                 min=0.0, max=0.1, start=e_s_m, nominal=e_s_m),
        Variable("plant.e_r", "m", "depth of the rotor magnet's centre below the capsule top",
                 min=0.0, max=0.1, start=e_r_m, nominal=e_r_m),
    )
    return outputs, inputs, parameters


def compose_plant(capsule: ComponentModel, tissue: ComponentModel, magnet: ComponentModel,
                  e_s_m: float, e_r_m: float, h_min_m: float = 0.0,
                  h_max_m: float = 1.0, description: str = "") -> ComponentModel:
    """Wire three component models into the "Plant" ODE (see the module docstring).

    The components are used only through their interfaces (variable names and
    ``ComponentModel.function()``), so any tissue model with the documented inputs and outputs
    composes. ``e_s_m``/``e_r_m`` [m] are the start values of ``plant.e_s``/``plant.e_r``;
    ``h_min_m``/``h_max_m`` the validity range of the magnet model, declared on ``plant.h``.
    """
    if magnet.x.numel():
        raise ParameterError("compose_plant: the magnet model must be static (no states)")
    cap_f, tis_f, mag_f = capsule.function(), tissue.function(), magnet.function()
    xc = ca.SX.sym("plant_xc", capsule.x.numel())
    xt = ca.SX.sym("plant_xt", tissue.x.numel())
    pc = ca.SX.sym("plant_pc", capsule.p.numel())
    pt = ca.SX.sym("plant_pt", tissue.p.numel())
    pm = ca.SX.sym("plant_pm", magnet.p.numel())
    e_s, e_r = ca.SX.sym("plant.e_s"), ca.SX.sym("plant.e_r")
    D, x_s, psi_s, H = (ca.SX.sym(n) for n in ("plant.D", "plant.x_s", "plant.psi_s", "plant.H"))

    # Capsule outputs are functions of its states only (checked), so evaluate them first.
    if ca.depends_on(capsule.y, capsule.u):
        raise ParameterError("compose_plant: capsule outputs must not depend on its inputs")
    _, yc = cap_f(xc, ca.SX.zeros(capsule.u.numel()), pc)
    x, v_x = _output(capsule, yc, "capsule.x"), _output(capsule, yc, "capsule.v_x")
    delta = _output(capsule, yc, "capsule.delta")
    psi, omega = _output(capsule, yc, "capsule.psi"), _output(capsule, yc, "capsule.omega")

    ut = ca.SX.zeros(tissue.u.numel())
    ut[tissue.index("inputs", "tissue.delta")] = delta
    ut[tissue.index("inputs", "tissue.v")] = v_x
    ut[tissue.index("inputs", "tissue.omega")] = omega
    if _feels_wall(tissue):
        ut[tissue.index("inputs", "tissue.H")] = H
    bottleneck = tissue.metadata.get("bottleneck")
    if bottleneck is None:
        xdot_t, yt = tis_f(xt, ut, pt)
    else:   # kept apart here too, put in at the end (see build_tissue_layer)
        w = ca.SX.sym("plant_w", bottleneck["w"].numel())
        xdot_t, yt = ca.Function("tissue_w", [tissue.x, tissue.u, tissue.p, bottleneck["w"]],
                                 [bottleneck["ode"], bottleneck["y"]])(xt, ut, pt, w)
        e = ca.SX.sym("plant_e", bottleneck["e"].numel())
        e_of_x = ca.Function("tissue_e_of", [tissue.x, tissue.u, tissue.p],
                             [bottleneck["e_of"]])(xt, ut, pt)
        w_of_e = ca.Function("tissue_w_of_e", [tissue.u, tissue.p, bottleneck["e"]],
                             [bottleneck["w_of_e"]])(ut, pt, e)
        dw_de = ca.Function("tissue_dw_de", [tissue.u, tissue.p],
                            [bottleneck["dw_de"]])(ut, pt)
        w_of_x = ca.substitute(w_of_e, e, e_of_x)

    h = centre_distance_m(H, D, e_s, e_r, delta)
    um = ca.SX.zeros(magnet.u.numel())
    um[magnet.index("inputs", "magnet.dx")] = x_s - x
    um[magnet.index("inputs", "magnet.h")] = h
    um[magnet.index("inputs", "magnet.dpsi")] = psi_s - psi
    _, ym = mag_f(ca.SX(0, 1), um, pm)

    wires = {"capsule.F_mx": _output(magnet, ym, "magnet.F_x"),
             "capsule.F_my": _output(magnet, ym, "magnet.F_y"),
             "capsule.T_m": _output(magnet, ym, "magnet.T"),
             "capsule.F_n": _output(tissue, yt, "tissue.F_n"),
             "capsule.F_x": _output(tissue, yt, "tissue.F_x"),
             "capsule.T_t": _output(tissue, yt, "tissue.T")}
    uc = ca.SX.zeros(capsule.u.numel())
    for name, value in wires.items():
        uc[capsule.index("inputs", name)] = value
    xdot_c, _ = cap_f(xc, uc, pc)

    F_c = _output(tissue, yt, "tissue.F_n")
    y = ca.vertcat(F_c, h, _output(tissue, yt, "tissue.arc"), x, psi, delta,
                   _output(tissue, yt, "tissue.F_x"), wires["capsule.F_my"])
    outputs, inputs, parameters = _plant_variables(capsule, tissue, magnet, e_s_m, e_r_m,
                                                   h_min_m, h_max_m)
    ode = ca.vertcat(xdot_c, xdot_t)
    extra = {}
    if bottleneck is not None:
        extra = {"bottleneck": {"w": w, "ode": ode, "y": y, "e": e, "e_of": e_of_x,
                                "w_of_e": w_of_e, "dw_de": dw_de}}
        ode, y = ca.substitute([ode, y], [w], [w_of_x])
    plant = ComponentModel(
        name="Plant",
        x=ca.vertcat(xc, xt), u=ca.vertcat(D, x_s, psi_s, H),
        p=ca.vertcat(pc, pt, pm, e_s, e_r), ode=ode, y=y,
        states=capsule.states + tissue.states, inputs=inputs, parameters=parameters,
        outputs=outputs,
        description=description or "Capsule, tissue and magnet composed (docs/models.md 2.2-2.4)",
        # the rest at the inputs' start values, held for 2 s (the README's gap step runs 2 s)
        metadata={"components": [capsule.name, tissue.name, magnet.name],
                  "tissue_model": tissue.metadata.get("tissue_model", "bed"),
                  "default_experiment": default_experiment(2.0, 0.01), **extra},
    )
    x_rest = rest_state(plant, tissue, magnet)
    if x_rest is None:
        return replace(plant, metadata={**plant.metadata, "start": "zero (no rest state: the "
                                        "pull does not exceed the weight)"})
    states = tuple(replace(v, start=float(value)) for v, value in zip(plant.states, x_rest))
    return replace(plant, states=states,
                   metadata={**plant.metadata, "start": "rest at the inputs' start values"})


def rest_state(plant: ComponentModel, tissue: ComponentModel, magnet: ComponentModel,
               u=None, p=None) -> np.ndarray | None:
    """The plant's static equilibrium (all velocities 0, the bed relaxed) at inputs ``u``.

    The capsule sits under the stator (x = x_s, psi = psi_s) at the indentation delta where
    ``F_my(h(delta)) - m g = F_n(delta)``: brentq on delta in (0, r/2), with F_n from the
    tissue model's own static state at that delta (Newton on its ODE, v = omega = 0), then a
    Newton polish on the whole plant. ``u``, ``p`` default to the start values. None when the
    pull does not exceed the weight even at delta = 0 (no rest state: the capsule falls).
    This is the default start of the plant's states, so an importer starts at rest instead
    of with the capsule hitting the wall.
    """
    u = np.array([v.start for v in plant.inputs], dtype=float) if u is None else np.asarray(u)
    p = plant.p0() if p is None else np.asarray(p, dtype=float)
    nc = plant.x.numel() - tissue.x.numel()
    # parameter layout of compose_plant: capsule, tissue, magnet, then plant.e_s, plant.e_r
    n_pt, n_pm = tissue.p.numel(), magnet.p.numel()
    n_pc = plant.p.numel() - n_pt - n_pm - 2
    pt, pm = p[n_pc:n_pc + n_pt], p[n_pc + n_pt:n_pc + n_pt + n_pm]
    m = p[plant.index("parameters", "capsule.m")]
    g = p[plant.index("parameters", "capsule.g")]
    e_s = p[plant.index("parameters", "plant.e_s")]
    e_r = p[plant.index("parameters", "plant.e_r")]
    D, x_s, psi_s, H = (u[plant.index("inputs", n)] for n in
                        ("plant.D", "plant.x_s", "plant.psi_s", "plant.H"))

    bed, normal_force, polish, f = _rest_solvers(plant, tissue)
    i_delta = tissue.index("inputs", "tissue.delta")
    mag_f = magnet.function()
    i_h, i_Fy = magnet.index("inputs", "magnet.h"), magnet.index("outputs", "magnet.F_y")

    def pull(delta):
        um = np.zeros(magnet.u.numel())
        um[i_h] = H + D + e_s + e_r - delta
        return float(mag_f([], um, pm)[1][i_Fy])

    def bed_state(delta):
        return np.array(bed(np.zeros(tissue.x.numel()), np.r_[delta, H, pt])).ravel()

    def residual(delta):
        return pull(delta) - m * g - float(normal_force(bed_state(delta), delta, H, pt))

    r = float(tissue.inputs[i_delta].max) if math.isfinite(tissue.inputs[i_delta].max) \
        else 0.0125
    lo, hi = 1e-9, 0.5 * r
    try:
        if not residual(lo) > 0 or not residual(hi) < 0:
            return None
        delta = brentq(residual, lo, hi, xtol=1e-12, rtol=1e-10)  # then polished
    except (RuntimeError, ValueError):  # NaN outside a force table, a failed bed solve
        return None
    x0 = np.zeros(plant.x.numel())
    x0[plant.index("states", "capsule.x_mm")] = 1e3 * x_s
    x0[plant.index("states", "capsule.delta_mm")] = 1e3 * delta
    x0[plant.index("states", "capsule.psi_rad")] = psi_s
    x0[nc:] = bed_state(delta)
    x = np.array(polish(x0, np.concatenate([u, p]))).ravel()
    if not np.all(np.isfinite(x)) or np.max(np.abs(np.array(f(x, u, p)[0]))) > 1e-6:
        return None
    return x


def _rest_solvers(plant: ComponentModel, tissue: ComponentModel) -> tuple:
    """rest_state's CasADi functions for this plant: the bed's static state (Newton on the
    tissue ODE at v = omega = 0) and its F_n, both with delta and the tissue parameters as
    arguments, the Newton polish of the whole plant and the plant's function. Building the two
    rootfinders costs ~0.3-0.6 s, more than solving them, and a sweep or a design asks for
    rest states of one plant many times with other parameter values: built once per plant
    (and shared by its copies with other start values)."""
    def build():
        i_delta = tissue.index("inputs", "tissue.delta")
        i_Fn = tissue.index("outputs", "tissue.F_n")
        d_sym, H_sym = ca.SX.sym("delta"), ca.SX.sym("H")
        pt_sym = ca.SX.sym("p_tissue", tissue.p.numel())
        ut = ca.SX.zeros(tissue.u.numel())
        ut[i_delta] = d_sym
        if _feels_wall(tissue):
            ut[tissue.index("inputs", "tissue.H")] = H_sym
        xdot_t, y_t = tissue.function()(tissue.x, ut, pt_sym)
        bed = ca.rootfinder("plant_rest_bed", "newton",
                            ca.Function("bed", [tissue.x, ca.vertcat(d_sym, H_sym, pt_sym)],
                                        [xdot_t]),
                            {"abstol": 1e-12, "max_iter": 50, "error_on_fail": False})
        normal_force = ca.Function("F_n", [tissue.x, d_sym, H_sym, pt_sym], [y_t[i_Fn]])
        polish = ca.rootfinder("plant_rest", "newton",
                               ca.Function("rest", [plant.x, ca.vertcat(plant.u, plant.p)],
                                           [plant.ode]),
                               {"abstol": 1e-12, "max_iter": 20, "error_on_fail": False})
        return bed, normal_force, polish, plant.function()
    return _REST_SOLVERS.get((plant, tissue), None, build)


_REST_SOLVERS = SymbolicCache()


def static_bed_force_N(plant: ComponentModel, tissue: ComponentModel, delta_m: float,
                       p_tissue=None, H_m: float = 0.026) -> float:
    """Static normal force F_n [N] of the plant's (discretised) tissue at indentation delta
    (on a wall ``H_m`` thick, for a tissue that feels it): the tissue ODE solved for its steady
    state at v = omega = 0, the solve :func:`rest_state` makes (the same shared rootfinder).
    ``p_tissue`` defaults to the tissue's start values."""
    bed, normal_force, _, _ = _rest_solvers(plant, tissue)
    pt = tissue.p0() if p_tissue is None else np.asarray(p_tissue, dtype=float)
    x = bed(np.zeros(tissue.x.numel()), np.r_[delta_m, H_m, pt])
    return float(normal_force(x, delta_m, H_m, pt))


def build_plant(params: PlantParams | None = None) -> ComponentModel:
    """The "Plant" model from the capsule, tissue and magnet builders (module docstring)."""
    params = PlantParams() if params is None else params
    if not isinstance(params, PlantParams):
        raise ParameterError(f"build_plant needs PlantParams, got {type(params).__name__}")
    mp = params.magnet
    tissue = ("viscoelastic bonded layer tissue of thickness H (docs/models.md 2.10)"
              if tissue_model_of(params.tissue) == "layer" else
              "viscoelastic Winkler bed tissue (Eqs. 2-4)")
    return compose_plant(
        build_capsule(params.capsule), build_tissue_model(params.tissue), build_magnet(mp),
        e_s_m=mp.e_s_m, e_r_m=mp.e_r_m, h_min_m=mp.h_min_m, h_max_m=mp.h_max_m,
        description=("Magnetically anchored capsule camera on the abdominal wall: capsule rigid "
                     f"body (Eq. 5), {tissue} with "
                     f"{params.tissue.n_cells} cells x {params.tissue.n_slices} slices, "
                     "stator-rotor magnetic coupling (docs/models.md 2.2-2.4). Inputs: stator gap D, "
                     "stator x and yaw, wall thickness H."))
