"""One run of the sweep: a patient's system built from a scenario, its closed loop, its estimate; and the plan of all runs.
"""

from __future__ import annotations

import copy
import ctypes
import dataclasses
import functools
import json
import math
import os
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lapcam.models.errors import DataError, LapcamError
from lapcam.models.geometry import stator_gap_m
from lapcam.pipeline.scenarios.closed_loop import ClosedLoopConfig
from lapcam.pipeline.sweep.cohort import Cohort, ScenarioSpec, _hash, _json_default
from lapcam.pipeline.sweep.config import (
    BOOL_COLUMNS,
    DESIGN_KEYS,
    METRIC_COLUMNS,
    SPEC_VERSION,
)
from lapcam.pipeline.sweep.fmu_cache import _worker_fmu_path


def _shifted_wall(spec, wall_m: float, where: str):
    """The ``plant.H`` input spec moved so that H(0) = wall_m (module docstring)."""
    from lapcam.pipeline.cosim import time_function
    if spec is None:
        return float(wall_m)
    d = float(wall_m) - float(time_function(spec, where)(0.0))
    if isinstance(spec, (int, float)):
        return float(wall_m)
    (kind, p), = spec.items()
    p = dict(p)
    if kind == "step":
        p["before"], p["after"] = float(p["before"]) + d, float(p["after"]) + d
    elif kind == "ramp":
        p["initial"] = float(p.get("initial", 0.0)) + d
    elif kind == "table":
        p["value"] = [float(v) + d for v in p["value"]]
    return {kind: p}


def set_point_gap_m(patient, H_m: float, F_N: float, D_range_m=(0.0, 0.06),
                    tissue_model: str = "bed") -> float:
    """Stator gap D [m] at which the patient's capsule rests with contact force ``F_N`` on a
    wall ``H_m``, clipped to the arm's range: the static force of the tissue at indentation
    delta (the bed's closed form ``tissue_steady.static_normal_force_N(delta) = F``; the
    layer's own static state on that wall, :meth:`PlantCase.gap_for_force_m`), the magnet's
    inverse pull (``F_my(h) = F + m g``) and ``D = h - H - e_s - e_r + delta``
    (docs/models.md 2.4)."""
    from dataclasses import replace

    from lapcam.models.magnet_statics import MagnetModel
    from lapcam.models.plant import PlantParams, default_plant_tissue
    from lapcam.models.tissue_steady import static_normal_force_N
    from scipy.optimize import brentq
    if tissue_model != "bed":
        from lapcam.models.plant_statics import PlantCase
        D, _, _ = PlantCase.build(patient.chain(), model=tissue_model).gap_for_force_m(F_N, H_m)
        return float(min(max(D, D_range_m[0]), D_range_m[1]))
    params = PlantParams(tissue=replace(default_plant_tissue(), chain=patient.chain()))
    tp, mp, cp = params.tissue, params.magnet, params.capsule
    delta = brentq(lambda d: static_normal_force_N(tp, d) - F_N, 1e-9, 0.5 * tp.radius_m,
                   xtol=1e-12)
    h = MagnetModel(mp).distance_for_pull_m(F_N + cp.mass_kg * cp.g_m_per_s2)
    D = stator_gap_m(h, H_m, mp.e_s_m, mp.e_r_m, delta)
    return float(min(max(D, D_range_m[0]), D_range_m[1]))


def _tissue_model(system: dict) -> str:
    """The tissue model of the system's FMUs (their model descriptions' annotation)."""
    from lapcam.fmus.model_description import fmu_tissue_model
    models = {fmu_tissue_model(path) for path in system.get("fmus", {}).values()}
    return models.pop() if len(models) == 1 else "bed"


def _set_start_gap(system: dict, loop_block: str, D0_m: float) -> None:
    for block in system.get("blocks") or []:
        if block.get("name") == loop_block:
            block["controller"] = {**(block.get("controller") or {}), "D0_m": float(D0_m)}
            if isinstance(block.get("arm"), dict) and "D0_m" in block["arm"]:
                block["arm"] = {**block["arm"], "D0_m": float(D0_m)}


def patient_system(system: dict, patient, design: str | dict, loop_block: str,
                   D0_m: float | None = None, wall: str = "shift") -> dict:
    """The flattened scenario with the patient's tissue, wall (``wall``: "shift" the profile
    to start at the patient's wall, or keep the "scenario"'s), sensors and the controller;
    ``D0_m``: the initial gap (None: the scenario's)."""
    s = copy.deepcopy(system)
    sv = dict(s.get("start_values") or {})
    sv.update({k: float(v) for k, v in patient.plant_start_values().items()})
    s["start_values"] = sv
    inputs = dict(s.get("inputs") or {})
    if wall == "shift":
        inputs["plant.H"] = _shifted_wall(inputs.get("plant.H"), patient.wall_thickness_m,
                                          "inputs.plant.H")
    elif "plant.H" not in inputs:
        inputs["plant.H"] = float(sv.get("plant.H", 0.026))
    s["inputs"] = inputs
    found = False
    for block in s.get("blocks") or []:
        if block.get("type") == "force_sensor":
            block["noise_sigma_N"] = float(patient.force_noise_N)
            block["seed"] = int(patient.seed)
            block["gain_error"] = getattr(patient, "force_gain_error", None)
            if getattr(patient, "force_hysteresis_N", None) is not None:
                block["hysteresis_N"] = float(patient.force_hysteresis_N)
        if block.get("name") == loop_block:
            found = True
            hall = dict(block.get("hall") or {})
            if getattr(patient, "hall_noise_m", None) is not None:
                hall["noise_sigma_m"] = float(patient.hall_noise_m)
            hall["seed"] = int(patient.seed) + 1
            block["hall"] = hall
            ctl = {k: v for k, v in (block.get("controller") or {}).items()
                   if k not in DESIGN_KEYS}
            ctl["design"] = design
            block["controller"] = ctl
    if not found:
        raise DataError(f"scenario has no block named {loop_block!r} (closed_loop.loop_block)")
    if D0_m is not None:
        _set_start_gap(s, loop_block, D0_m)
    return s


def effective_controller_sha256(doc: dict | None) -> str | None:
    """Hash of what the loop block reads from a design document (ForceController: the
    ``controller`` gains and schedule, ``set_point_N``, ``limits``): equal hashes, equal runs."""
    if not isinstance(doc, dict):
        return None
    return _hash({k: doc.get(k) for k in ("controller", "set_point_N", "limits")})


class WorkerClosing(BaseException):
    """Raised by :func:`stop_running_tasks` in a worker thread that runs a sweep task. A
    BaseException, so that no ``except Exception`` on the way keeps the run going; the task's
    ``finally`` clauses run (the master removes its unzipped FMU folder)."""


#: Worker threads running a :func:`stoppable` task in this process.
_running: set[int] = set()
_running_lock = threading.Lock()


def stoppable(task):
    """A sweep task that :func:`stop_running_tasks` can end. dask runs a task in a worker
    thread that closing the worker does not stop: a worker busy in a 10-minute run outlives
    the nanny's close timeout and is killed, and a killed process runs no ``finally`` (its
    unzipped FMUs would stay in the temporary folder). Ended so, the task returns None."""
    @functools.wraps(task)
    def wrapper(*args, **kwargs):
        thread = threading.get_ident()
        with _running_lock:
            _running.add(thread)
        try:
            try:
                return task(*args, **kwargs)
            finally:
                with _running_lock:
                    _running.discard(thread)
        except WorkerClosing:       # also one that arrives just after the task returned
            return None
    return wrapper


async def stop_running_tasks(dask_worker=None, timeout_s: float = 10.0) -> int:
    """On a worker (``Client.run``): raise :class:`WorkerClosing` in every thread that runs a
    :func:`stoppable` task, and wait up to ``timeout_s`` for them and the worker's executing
    tasks to end (the exception arrives when the thread next runs Python code: between two
    FMU calls, not inside one). Returns the number of tasks stopped."""
    import asyncio
    import time
    with _running_lock:
        threads = sorted(_running)
        for thread in threads:
            ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread),
                                                       ctypes.py_object(WorkerClosing))
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with _running_lock:
            busy = bool(_running)
        if not busy and not getattr(getattr(dask_worker, "state", None), "executing", ()):
            break
        await asyncio.sleep(0.05)
    return len(threads)


@stoppable
def run_one(patient, scenario: ScenarioSpec, variant: str, controller: dict | None,
            closed_loop: ClosedLoopConfig, cache_dir: str, estimate: dict | None = None,
            same_doc: dict | None = None, same_result: dict | None = None) -> dict:
    """One run (on a worker): the row, or a row with ``error`` set if the run cannot be made.

    ``controller``: the design document; ``estimate``: the result of :func:`estimate_one`,
    whose controller is used instead when given (a retuned run depending on its estimation).
    ``same_doc``/``same_result``: another run of this patient and scenario (the default
    controller's) and its result: if this run's controller has the same effective content
    (:func:`effective_controller_sha256`), the simulation would be the same, bit for bit, and
    that result is returned instead of simulating again.
    """
    import time

    from lapcam.pipeline.cosim import System, time_function
    from lapcam.pipeline.scenarios.closed_loop import run_scenario
    row = {"error": ""}
    t0, c0 = time.perf_counter(), time.process_time()
    if estimate is not None:
        controller = estimate["controller"]
    if controller is None:
        why = (estimate or {}).get("error") or "the estimation failed"
        row["error"] = f"no retuned controller: {why}"
        return {"row": row, "wall_time_s": time.perf_counter() - t0, "pid": os.getpid()}
    if same_result is not None and effective_controller_sha256(controller) == \
            effective_controller_sha256(same_doc):
        return {"row": dict(same_result["row"]), "wall_time_s": time.perf_counter() - t0,
                "pid": os.getpid(), "reused": True}
    system = dict(scenario.system)
    system["fmus"] = {k: str(_worker_fmu_path(sha, cache_dir))
                      for k, sha in scenario.system["fmus"].items()}
    if system.get("initial_states_from"):
        system["initial_states_from"] = str(_worker_fmu_path(system["initial_states_from"],
                                                             cache_dir))
    psys = patient_system(system, patient, controller, closed_loop.loop_block,
                          wall=scenario.wall)
    if scenario.start == "set_point":
        H0 = float(time_function(psys["inputs"]["plant.H"], "plant.H")(0.0))
        lim = controller.get("limits", {})
        D0 = set_point_gap_m(patient, H0, closed_loop.set_point_N,
                             (float(lim.get("D_min_m", 0.0)),
                              float(lim.get("D_max_m", 0.06))), _tissue_model(system))
        _set_start_gap(psys, closed_loop.loop_block, D0)
    loop = next(b for b in psys["blocks"] if b.get("name") == closed_loop.loop_block)
    row["D0_m"] = float(loop["controller"].get("D0_m", 0.010))   # ForceControlLoop's default
    try:
        _, metrics = run_scenario(System.from_document(psys, scenario.name),
                                  "open" if variant == "open" else "closed", closed_loop)
        row.update({k: metrics[k] for k in METRIC_COLUMNS})
    except LapcamError as exc:       # e.g. no rest state: the capsule cannot anchor
        row["error"] = str(exc)
    return {"row": row, "wall_time_s": time.perf_counter() - t0,
            "cpu_time_s": time.process_time() - c0, "pid": os.getpid()}


@stoppable
def estimate_one(patient, estimation_config, design_config=None) -> dict:
    """Insertion test, estimation and retune for one patient (on a worker):
    ``{"controller": controller.json-style dict or None, "error", "estimate": {...}}``."""
    import time

    from lapcam.pipeline.estimation.retune import estimate_patient
    t0 = time.perf_counter()
    try:
        res = estimate_patient(patient, estimation_config, design_config)
    except LapcamError as exc:
        return {"controller": None, "error": str(exc), "estimate": {},
                "wall_time_s": time.perf_counter() - t0}
    error = "" if res.controller is not None else "the retune gave no controller"
    return {"controller": res.controller, "error": error, "estimate": _estimate_fields(res),
            "wall_time_s": time.perf_counter() - t0, "compute_s": getattr(res, "compute_s", None),
            "retune_s": getattr(res, "retune_s", None)}


#: EstimationResult fields copied into the retuned rows as ``est_<field>`` (deterministic ones:
#: no compute times, so rows do not depend on the machine)
ESTIMATE_FIELDS = ("stiffness_scale", "time_scale", "wall_thickness_m", "set_point_N",
                   "set_point_feasible", "force_offset_N", "residual_rms_m", "window_s",
                   "D_hold_m")


def _estimate_fields(res) -> dict:
    out = {}
    for k in ESTIMATE_FIELDS:
        v = getattr(res, k, None)
        if isinstance(v, (bool, np.bool_)):
            out[f"est_{k}"] = bool(v)
        elif isinstance(v, (int, float, np.floating, np.integer)):
            out[f"est_{k}"] = float(v)
    return out


@dataclass(frozen=True)
class RunSpec:
    key: str
    patient: object
    scenario: ScenarioSpec
    variant: str
    spec_sha256: str


def _patient_dict(patient) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(patient), default=_json_default))


def estimation_sha256(patient, estimation_config, design_config=None) -> str:
    est = None if estimation_config is None else dataclasses.asdict(estimation_config)
    des = None if design_config is None else dataclasses.asdict(design_config)
    return _hash({"v": SPEC_VERSION, "patient": _patient_dict(patient), "estimation": est,
                  "design": des})


def plan_runs(cohort: Cohort, closed_loop: ClosedLoopConfig, estimation_config,
              design_config=None) -> list[RunSpec]:
    """Every patient x scenario x controller, with a hash of everything the run depends on."""
    default_sha = _hash(cohort.default_controller)
    runs = []
    for p in cohort.patients:
        est_sha = estimation_sha256(p, estimation_config, design_config)
        for s in cohort.scenarios:
            for v in cohort.controllers:
                ctl = est_sha if v == "retuned" else default_sha
                sha = _hash({"v": SPEC_VERSION, "patient": _patient_dict(p),
                             "scenario": s.name, "system": s.system, "start": s.start,
                             "wall": s.wall,
                             "variant": v,
                             "controller": ctl, "closed_loop": dataclasses.asdict(closed_loop)})
                runs.append(RunSpec(f"{p.name}__{s.name}__{v}", p, s, v, sha))
    return runs


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None                    # unreadable: treated as not done (rewritten atomically)


def finished(out: Path, run: RunSpec) -> bool:
    doc = _read_json(Path(out) / "runs" / f"{run.key}.json")
    return isinstance(doc, dict) and doc.get("spec_sha256") == run.spec_sha256


def _row(run: RunSpec, result_row: dict, estimate: dict | None, controller: dict,
         default_controller: dict) -> dict:
    row = {"key": run.key, "patient": run.patient.name, "scenario": run.scenario.name,
           "controller": run.variant, "mode": "open" if run.variant == "open" else "closed"}
    for k, v in _patient_dict(run.patient).items():        # the patient's fields, SI units
        if k == "name":
            continue
        if isinstance(v, list):
            stem = k[:-1] if k.endswith("s") else k            # element_stiffness_scale1..4
            row.update({f"{stem}{i}": float(x) for i, x in enumerate(v, start=1)})
        elif k == "seed":
            row["patient_seed"] = int(v)
        else:
            row[k] = math.nan if v is None else v
    c = controller.get("controller", {}) if isinstance(controller, dict) else {}
    row["controller_is_default"] = effective_controller_sha256(controller) == \
        effective_controller_sha256(default_controller)
    row["kp_m_per_N"] = float(c.get("kp_m_per_N", math.nan))
    row["ki_m_per_Ns"] = float(c.get("ki_m_per_Ns", math.nan))
    row["D0_m"] = float(result_row.get("D0_m", math.nan))
    row.update({k: result_row.get(k, math.nan) for k in METRIC_COLUMNS})
    for k in BOOL_COLUMNS:
        if isinstance(row[k], float) and math.isnan(row[k]):
            row[k] = None
    row["error"] = result_row.get("error", "")
    if estimate:
        row.update(estimate)
    return row

