"""The layer model (:mod:`lapcam.models.tissue_layer`) on the FE study's runs (docs/models.md 2.10).

A run of the FE study (:class:`lapcam.models.fe.study.CapsuleRun`) is repeated with the reduced
model: the capsule pressed in by its normal force (a dead weight, the balance rig of
:mod:`lapcam.models.rig`: ``m delta'' = F_load - F_n``, m = 50 g + F/g) for the run's
indentation time, then moved at its speed over its travel; CasADi-native integration (CVODES).
Settled values as the FE's (:func:`lapcam.models.fe.study.steady_values`): the means over the
last 10 % of the travel. Indentation at rest: the same press held, depth against time.

The FE stage (``lapcam fe``) runs the model through :func:`layer_job`, one call per FE run
(a capsule run: :func:`layer_settled_row`; an indentation run: :func:`layer_rest_row`), in the
stage's process or in worker processes beside the FE; the grid is named by ``fe.layer_grid``
(:data:`GRIDS`). The kernels the model is built from are cached per process
(models/layer_kernel.py), so one process builds each grid's kernels once.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
from lapcam.models.base import ComponentModel, simulate
from lapcam.models.rig import RigParams, build_rig
from lapcam.models.errors import LapcamError, ParameterError
from lapcam.models.parameters import VoigtChain
from lapcam.models.tissue_layer import (
    LAYER_FMU_GRID,
    LAYER_PLANT_GRID,
    LayerTissueParams,
    build_tissue_layer,
)

#: The layer model's grids by name (``fe.layer_grid``): the Plant's and the Tissue FMU's.
GRIDS = {"plant": LAYER_PLANT_GRID, "fmu": LAYER_FMU_GRID}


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


#: The tissue models' parameter ranges (models/tissue.py: spring 1-1e9 N/m, dashpot
#: 1e-3-1e9 N s/m); a chain element beyond them cannot be a model parameter.
MODEL_STIFFNESS_MAX_N_PER_M = 1e9
MODEL_VISCOSITY_MAX_NS_PER_M = 1e9

#: An element beyond those ranges is left out of the layer model's chain if its compliance
#: 1/E_i is at most this fraction of the chain's 1/E_1 + ... + 1/E_n (so the creep compliance
#: changes by at most that fraction at any time); otherwise it is an error.
NEGLIGIBLE_COMPLIANCE = 1e-6


def model_chain(chain: VoigtChain) -> tuple[VoigtChain, list[int]]:
    """The chain as the layer model can take it, and the (1-based) elements left out.

    A fitted 4-element row can end with an element that the fit drove to a spring of 1e11 N/m
    or more (the 0.5 N row of the bundled data's fit: 4.4e11 N/m, tau = 200 s, the fit's bound):
    it adds nothing to the creep (1e-8 of the chain's compliance there), and the model's
    parameter ranges refuse it. Such an element is left out (module constants); an element
    that matters is not."""
    E, eta = chain.stiffness_N_per_m, chain.viscosity_Ns_per_m
    total = sum(1.0 / e for e in E)
    out = [i for i, (e, v) in enumerate(zip(E, eta), start=1)
           if e > MODEL_STIFFNESS_MAX_N_PER_M or v > MODEL_VISCOSITY_MAX_NS_PER_M]
    if not out:
        return chain, []
    big = [i for i in out if 1.0 / E[i - 1] > NEGLIGIBLE_COMPLIANCE * total]
    if big or len(out) == len(E):
        i = (big or out)[0]
        raise ParameterError(f"chain element {i} (E {E[i - 1]:.4g} N/m, eta {eta[i - 1]:.4g} "
                             f"N s/m) is outside the tissue model's parameter range (<= "
                             f"{MODEL_STIFFNESS_MAX_N_PER_M:g}) and not negligible")
    keep = [i for i in range(1, len(E) + 1) if i not in out]
    return VoigtChain(tuple(E[i - 1] for i in keep), tuple(eta[i - 1] for i in keep)), out


def layer_params_for(run, **options) -> LayerTissueParams:
    """The layer model of an FE run: its chain (:func:`model_chain`), capsule and friction, one
    slice."""
    chain, _ = model_chain(run.chain)
    base = LayerTissueParams(chain=chain, radius_m=run.radius_m, length_m=run.length_m,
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
                     dt_s: float = 0.01, times_s=None) -> tuple[np.ndarray, np.ndarray]:
    """The layer model pressed at rest by the run's normal force: (time [s], depth [m]), on a
    grid of ``dt_s`` up to ``duration_s``, or at ``times_s`` (increasing, from 0) if given."""
    if times_s is None:
        out = simulate_run(run, params, dt_s=dt_s, speed_m_per_s=0.0, duration_s=duration_s)
        return out["time"], out["rig.delta"]
    t = np.asarray(times_s, dtype=float)
    if t[0] != 0.0 or np.any(np.diff(t) <= 0):
        raise ValueError("indentation_rest: times_s must increase from 0")
    params = layer_params_for(run) if params is None else params
    rig = build_rig(RigParams(radius_m=run.radius_m, load_N=run.normal_force_N))
    model = compose_rig_layer(rig, build_tissue_layer(params))
    out = simulate(model, t, lambda tt: [run.normal_force_N, 0.0, 0.0, run.thickness_m],
                   rtol=1e-7, atol=1e-9)
    return out["time"], out["rig.delta"]


#: The speed ramps of a capsule run's layer model [output steps of 2 ms]: the first, and the
#: one a run is repeated with if CVODES fails where the motion starts (the error test fails
#: repeatedly at t = 1 s with steps of 5e-9 s; whether it does depends on rounding: the 5 N,
#: 10 mm/s run under eta read as tau on the Plant's grid fails with single-threaded BLAS and
#: not with two threads; its 40 ms ramp gives 0.7491 mm and 0.8603 N, a 1 ms output step with
#: its 5 ms ramp the same within 1e-6). 40 ms is gone long before the settled window (the last
#: 10 % of a travel of at least 0.4 s).
RAMP_STEPS = (5, 20)


def layer_settled_row(run, grid: str) -> dict:
    """The layer model on one FE capsule run, run as the FE was (:func:`simulate_run`; on a
    CVODES failure again with the longer ramp of :data:`RAMP_STEPS`): its settled values
    (:func:`settled`) as a row keyed like the FE's summary row, with the ramp used."""
    t0 = time.perf_counter()
    params = layer_params_for(run, **GRIDS[grid])
    dt_s, ramp = 0.002, RAMP_STEPS[0]
    try:
        series = simulate_run(run, params, dt_s=dt_s, ramp_steps=ramp)
    except RuntimeError:          # CVODES stalled where the motion starts: the longer ramp
        ramp = RAMP_STEPS[1]
        series = simulate_run(run, params, dt_s=dt_s, ramp_steps=ramp)
    st = settled(run, series)
    return {"experiment": run.experiment, "normal_force_N": run.normal_force_N,
            "speed_m_per_s": run.speed_m_per_s, "wall_thickness_mm": 1e3 * run.thickness_m,
            "grid": grid, "model_depth_mm": st["depth_mm"],
            "model_horizontal_force_N": st["horizontal_force_N"],
            "model_pressure_drag_N": st["pressure_drag_N"], "model_friction_N": st["friction_N"],
            "model_normal_force_N": st["F_n_N"], "speed_ramp_s": ramp * dt_s,
            "wall_s": time.perf_counter() - t0}


def layer_rest_row(run, grid: str, times_s) -> dict:
    """The layer model pressed at rest by one FE indentation run's force for its press
    (``run.indentation_s``), sampled at ``times_s`` (the FE's samples): {time_s, depth_m}."""
    t0 = time.perf_counter()
    t, d = indentation_rest(run, layer_params_for(run, **GRIDS[grid]), times_s=times_s)
    return {"experiment": run.experiment, "normal_force_N": run.normal_force_N, "grid": grid,
            "time_s": t, "depth_m": d, "wall_s": time.perf_counter() - t0}


def layer_job(run, grid: str, times_s=None) -> dict:
    """One FE run repeated with the layer model (a process pool's task): a capsule run's
    settled row, or with ``times_s`` an indentation run's depth at those times. A failure of
    the integration is a :class:`LapcamError` naming the run."""
    try:
        _, left_out = model_chain(run.chain)
        row = layer_settled_row(run, grid) if times_s is None else \
            layer_rest_row(run, grid, times_s)
    except Exception as exc:     # CVODES or a parameter: name the run, keep the last line
        last = str(exc).strip().splitlines()[-1][:200] if str(exc).strip() else repr(exc)
        raise LapcamError(f"layer model on fe {run.experiment}/{run.label} ({grid} grid): "
                          f"{last}") from None
    row["chain_elements_left_out"] = " ".join(str(i) for i in left_out)
    return row


def fe_indentation_rest(F_N: float, chain, config, duration_s: float = 20.0, kernels=None,
                        thickness_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The FE pressed at rest (the FE stage's indentation run,
    :func:`lapcam.models.fe.experiments.run_indentation`: the capsule run with the press held for
    ``duration_s``; the one motion step after it is not returned): (time [s], depth [m]) at the
    FE's indentation steps."""
    from lapcam.models.fe.experiments import REST_SPEED_M_PER_S, run_indentation
    from lapcam.models.fe.study import CapsuleRun, KernelCache
    run = CapsuleRun("indentation", F_N, REST_SPEED_M_PER_S, chain, "kNs_per_m",
                     thickness_m=config.thickness_m if thickness_m is None else thickness_m,
                     indentation_s=duration_s, travel_m=config.discretisation().travel_step_m,
                     radius_m=config.radius_m, length_m=config.length_m,
                     mu_static=config.mu_static, mu_dynamic=config.mu_dynamic)
    series, _ = run_indentation(run, config, kernels or KernelCache())
    return series["time_s"], series["delta_m"]
