"""The layer model (:mod:`lapcam.models.tissue_layer`) on the FE study's runs (docs/models.md 2.10).

A run of the FE study (:class:`lapcam.models.fe.study.CapsuleRun`) is repeated with the reduced
model: the capsule pressed in by its normal force (a dead weight, the balance rig of
:mod:`lapcam.models.rig`: ``m delta'' = F_load - F_n``, m = 50 g + F/g) for the run's
indentation time, then moved at its speed over its travel; CasADi-native integration (CVODES).
Settled values as the FE's (:func:`lapcam.models.fe.study.steady_values`): the means over the
last 10 % of the travel. Indentation at rest: the same press held, depth against time.
"""

from __future__ import annotations

import csv
import math
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
from lapcam.models.base import ComponentModel, simulate
from lapcam.models.rig import RigParams, build_rig
from lapcam.models.tissue_layer import LayerTissueParams, build_tissue_layer


def compose_rig_layer(rig: ComponentModel, tissue: ComponentModel) -> ComponentModel:
    """Rig and layer as one ODE: tissue.delta/v/omega from the rig, rig.F_n = tissue.F_n,
    tissue.H an input. Inputs: rig.F_load, rig.v_cmd, rig.omega_cmd, tissue.H."""
    rf, tf = rig.function(), tissue.function()
    xr = ca.SX.sym("xr", rig.x.numel())
    xt = ca.SX.sym("xt", tissue.x.numel())
    pr = ca.SX.sym("pr", rig.p.numel())
    pt = ca.SX.sym("pt", tissue.p.numel())
    ext = ca.SX.sym("u", 4)
    _, yr = rf(xr, ca.vertcat(ext[:3], 0), pr)
    ut = ca.SX.zeros(tissue.u.numel())
    for t_in, r_out in (("tissue.delta", "rig.delta"), ("tissue.v", "rig.v"),
                        ("tissue.omega", "rig.omega")):
        ut[tissue.index("inputs", t_in)] = yr[rig.index("outputs", r_out)]
    ut[tissue.index("inputs", "tissue.H")] = ext[3]
    xdot_t, yt = tf(xt, ut, pt)
    xdot_r, yr = rf(xr, ca.vertcat(ext[:3], yt[tissue.index("outputs", "tissue.F_n")]), pr)
    return ComponentModel(
        name="RigLayer", x=ca.vertcat(xr, xt), u=ext, p=ca.vertcat(pr, pt),
        ode=ca.vertcat(xdot_r, xdot_t), y=ca.vertcat(yr, yt), states=rig.states + tissue.states,
        inputs=rig.inputs[:3] + (tissue.inputs[tissue.index("inputs", "tissue.H")],),
        parameters=rig.parameters + tissue.parameters, outputs=rig.outputs + tissue.outputs,
        description="Rig and layer composed", metadata={"tissue": tissue.metadata})


def layer_params_for(run, **options) -> LayerTissueParams:
    """The layer model of an FE run: its chain, capsule and friction, one slice."""
    base = LayerTissueParams(chain=run.chain, radius_m=run.radius_m, length_m=run.length_m,
                             mu_static=run.mu_static, mu_dynamic=run.mu_dynamic, n_slices=1)
    return replace(base, **options)


def simulate_run(run, params: LayerTissueParams | None = None, dt_s: float = 0.002,
                 speed_m_per_s: float | None = None, duration_s: float | None = None,
                 rtol: float = 1e-7, atol: float = 1e-9, ramp_steps: int = 5) -> dict:
    """Time series of the layer model on one FE run (module doc). ``speed_m_per_s`` = 0 and
    ``duration_s`` give a press at rest. The speed rises to v over ``ramp_steps`` output
    steps (the FE's is a step; a step into the stiff penalty contact stalls CVODES now and
    then, and the ramp's 10 ms are gone long before the settled window)."""
    params = layer_params_for(run) if params is None else params
    v = run.speed_m_per_s if speed_m_per_s is None else speed_m_per_s
    t_end = run.indentation_s + (run.travel_m / v if v > 0 else 0.0) \
        if duration_s is None else duration_s
    rig = build_rig(RigParams(radius_m=run.radius_m, load_N=run.normal_force_N))
    model = compose_rig_layer(rig, build_tissue_layer(params))
    n = int(round(t_end / dt_s))
    t = np.linspace(0.0, n * dt_s, n + 1)
    H = run.thickness_m

    def u_of_t(tt):
        k = math.floor((tt - run.indentation_s) / dt_s + 1e-9) + 1
        moving = v * min(1.0, max(0, k) / ramp_steps) if ramp_steps > 0 else \
            (v if k > 0 else 0.0)
        return [run.normal_force_N, moving, 0.0, H]

    return simulate(model, t, u_of_t, rtol=rtol, atol=atol)


def settled(run, series: dict, window_fraction: float = 0.1) -> dict:
    """Means over the last ``window_fraction`` of the travel, as the FE's steady values."""
    t = series["time"]
    T = t[-1] - run.indentation_s
    last = t >= t[-1] - window_fraction * T - 1e-12
    out = {"depth_mm": 1e3 * float(np.mean(series["rig.delta"][last])),
           "F_n_N": float(np.mean(series["tissue.F_n"][last])),
           "pressure_drag_N": float(np.mean(series["tissue.F_p"][last])),
           "friction_N": float(np.mean(series["tissue.F_f"][last])),
           "horizontal_force_N": float(np.mean(series["tissue.F_x"][last]))}
    return out


def read_fe_summary(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def fe_row(rows, experiment, F, v, H_mm=None):
    for row in rows:
        if row["experiment"] == experiment and math.isclose(float(row["normal_force_N"]), F) \
                and math.isclose(float(row["speed_m_per_s"]), v) and \
                (H_mm is None or math.isclose(float(row["wall_thickness_mm"]), H_mm)):
            return row
    raise KeyError((experiment, F, v, H_mm))


def indentation_rest(run, params: LayerTissueParams | None = None, duration_s: float = 20.0,
                     dt_s: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """The layer model pressed at rest by the run's normal force: (time [s], depth [m])."""
    out = simulate_run(run, params, dt_s=dt_s, speed_m_per_s=0.0, duration_s=duration_s)
    return out["time"], out["rig.delta"]


def fe_indentation_rest(F_N: float, chain, config, duration_s: float = 20.0, kernels=None,
                        thickness_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The FE pressed at rest (:func:`lapcam.models.fe.study.simulate_capsule` with the press
    held for ``duration_s`` and one motion step of ``fe.travel_step_m`` after it, which is not
    returned): (time [s], depth [m]) at the FE's indentation steps."""
    from lapcam.models.fe.material import ContinuumChain
    from lapcam.models.fe.study import CapsuleRun, KernelCache, simulate_capsule
    disc = config.discretisation()
    run = CapsuleRun("indentation", F_N, 1.0, chain, "kNs_per_m",
                     thickness_m=config.thickness_m if thickness_m is None else thickness_m,
                     indentation_s=duration_s, travel_m=disc.travel_step_m,
                     radius_m=config.radius_m, length_m=config.length_m,
                     mu_static=config.mu_static, mu_dynamic=config.mu_dynamic)
    material = ContinuumChain.from_specimen(chain, config.specimen_height_m, config.nu)
    series = simulate_capsule(run, material, disc, kernels or KernelCache())
    keep = series["time_s"] <= duration_s * (1 + 1e-12)
    return series["time_s"][keep], series["delta_m"][keep]
