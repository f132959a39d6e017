"""The paper's interaction experiments on the virtual balance rig (Sections IV-V, Fig. 4).

Stage ``lapcam interaction --out results/interaction [--fmus fmus/] [--experiments DIR]
[--workers N] [--rtol R] [--params params.yaml]``. The runs are independent: they execute on
``interaction.workers`` processes (params.yaml, default 2; spawned, one BLAS thread each), the
longest first; outputs are written in the files' run order.

Each experiment file (``experiments/interaction/*.yaml``, see ``linear_speed.yaml`` for the
keys) lists runs of the balance rig of :mod:`lapcam.models.rig`: a dead weight
``normal_force_N`` presses the capsule into the tissue; the first ``indentation_s`` is
indentation only (the paper's first second), then the tissue is driven underneath at
``speed_m_per_s`` (motion ``linear``) or the capsule turned at ``omega_rad_per_s`` (``pan``) for
``motion_s``; ``creep`` runs keep still. Tissue parameters per run: the row of the run's normal
force (:func:`lapcam.models.parameters.tissue_at_load`: interpolated between rows, the nearest
row's outside them, flagged ``tissue_extrapolated`` in summary.csv) of Table I (read with the
file's ``eta_reading``) or of a fit's parameters.csv, set as start values of the Tissue FMU's
parameters ``tissue.E1..``, ``tissue.eta1..``.

Each run is a :class:`lapcam.pipeline.cosim.System`: the Rig and Tissue FMUs connected
(``rig.delta -> tissue.delta``, ``rig.v -> tissue.v``, ``rig.omega -> tissue.omega``,
``tissue.F_n -> rig.F_n``) and a motion-plan block (:class:`MotionPlan`, sampled at the end of
the indentation phase) that drives ``rig.v_cmd`` and ``rig.omega_cmd``. ``backend="native"``
integrates the same wiring composed symbolically (:func:`lapcam.models.rig.compose_rig_tissue`)
with CasADi's CVODES instead: the reference the master is checked against.

Outputs in ``--out``:
    summary.csv        one row per run: experiment, normal_force_N, speed_m_per_s,
                       omega_rad_per_s, depth_mm, pressure_drag_N, friction_N, viscous_N,
                       horizontal_force_N, torque_Nm, theta_F_deg, theta_B_deg (values at the
                       end of the motion phase: the steady state)
    steady_check.csv   per run and quantity: the simulated value, the independent reference
                       (steady solver :mod:`lapcam.models.tissue_steady` for linear motion and
                       pan, closed-form static depth for creep), the relative deviation, and the
                       relative drift over the last 10 % of the motion phase
    timeseries.h5      /<experiment>/<run>/time_s and every recorded signal (unit attributes)
    <experiment>.png   Fig. 4(a)/(b) layout: horizontal force against time, one line per run;
                       pan: torque against time; creep: indentation against time with references
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lapcam.models.errors import DataError, LapcamError, ParameterError
from lapcam.models.parameters import (
    ETA_READINGS,
    VoigtChain,
    read_fitted_parameters,
    table1,
    tissue_at_load,
    warn_extrapolated,
)
from lapcam.models.rig import (
    RigParams,
    build_rig,
    compose_rig_tissue,
    quasi_static_creep,
    static_depth_m,
)
from lapcam.models.tissue import (
    TISSUE_FMU_GRID,
    TissueParams,
    build_tissue,
    chain_start_values,
    friction_coefficient,
)
from lapcam.models.tissue_steady import delta_for_normal_force, steady_contact
from lapcam.pipeline.files import read_yaml

log = logging.getLogger(__name__)


MOTIONS = ("linear", "pan", "creep")


#: Columns of summary.csv, in order.
SUMMARY_COLUMNS = ("experiment", "normal_force_N", "speed_m_per_s", "omega_rad_per_s",
                   "depth_mm", "pressure_drag_N", "friction_N", "viscous_N",
                   "horizontal_force_N", "torque_Nm", "theta_F_deg", "theta_B_deg",
                   "tissue_extrapolated", "tissue_from_load_N")


#: Signals recorded per run (structured FMU variable names) and their SI units.
RECORDED = {"rig.delta": "m", "rig.v": "m/s", "rig.omega": "rad/s", "rig.v_delta": "m/s",
            "tissue.F_n": "N", "tissue.F_p": "N", "tissue.F_f": "N", "tissue.F_s": "N",
            "tissue.F_x": "N", "tissue.T": "N.m", "tissue.theta_F": "rad",
            "tissue.theta_B": "rad", "tissue.arc": "m"}


#: Wiring of the rig and the tissue (source signal, FMU input).
CONNECTIONS = [("rig.delta", "tissue.delta"), ("rig.v", "tissue.v"),
               ("rig.omega", "tissue.omega"), ("tissue.F_n", "rig.F_n"),
               ("plan.v_cmd", "rig.v_cmd"), ("plan.omega_cmd", "rig.omega_cmd")]


#: Fraction of the motion phase over which the steady-state drift is measured.
DRIFT_WINDOW = 0.1


@dataclass(frozen=True)
class Run:
    """One rig run (SI units). ``label`` names it inside its experiment."""

    experiment: str
    motion: str
    normal_force_N: float
    speed_m_per_s: float
    omega_rad_per_s: float
    indentation_s: float
    motion_s: float
    output_interval_s: float
    chain: VoigtChain
    eta_reading: str
    tissue_extrapolated: bool = False    # the force is outside the parameter table's loads
    tissue_from_load_N: float = math.nan  # the load whose chain is used (models.parameters)

    @property
    def stop_time_s(self) -> float:
        return self.indentation_s + self.motion_s

    @property
    def label(self) -> str:
        def g(x):
            return f"{x:g}".replace(".", "p").replace("-", "m")
        if self.motion == "linear":
            return f"F{g(self.normal_force_N)}N_v{g(self.speed_m_per_s * 1e3)}mm_per_s"
        if self.motion == "pan":
            return f"F{g(self.normal_force_N)}N_omega{g(round(self.omega_rad_per_s, 4))}rad_per_s"
        return f"F{g(self.normal_force_N)}N"


_FILE_KEYS = {"experiment", "motion", "tissue_parameters", "eta_reading", "indentation_s",
              "output_interval_s", "runs"}


_RUN_KEYS = {"normal_force_N", "speed_m_per_s", "omega_rad_per_s", "motion_s"}


def _number(value, file, where, key, low=None, low_inclusive=True):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DataError(f"{where}{key} must be a finite number, got {value!r}", file=file)
    if low is not None and (value < low or (value == low and not low_inclusive)):
        op = ">=" if low_inclusive else ">"
        raise DataError(f"{where}{key} must be {op} {low}, got {value!r}", file=file)
    return float(value)


def load_experiment(path: str | Path) -> list[Run]:
    """The runs of one experiment file; every key checked, errors name the file and the key."""
    path = Path(path)
    data = read_yaml(path, "experiment file")
    if not isinstance(data, dict):
        raise DataError("expected a mapping with keys " + ", ".join(sorted(_FILE_KEYS)), file=path)
    unknown = sorted(set(data) - _FILE_KEYS)
    if unknown:
        raise DataError(f"unknown key(s) {unknown}; expected some of {sorted(_FILE_KEYS)}",
                        file=path)
    for key in ("experiment", "motion", "runs"):
        if key not in data:
            raise DataError(f"missing key '{key}'", file=path)
    name = data["experiment"]
    if not isinstance(name, str) or not name.replace("_", "").isalnum():
        raise DataError(f"experiment must be a name of letters, digits and _, got {name!r}",
                        file=path)
    motion = data["motion"]
    if motion not in MOTIONS:
        raise DataError(f"motion must be one of {MOTIONS}, got {motion!r}", file=path)
    reading = data.get("eta_reading", "kNs_per_m")
    if reading not in ETA_READINGS:
        raise DataError(f"eta_reading must be one of {ETA_READINGS}, got {reading!r}", file=path)
    source = data.get("tissue_parameters", "table1")
    if not isinstance(source, str):
        raise DataError(f"tissue_parameters must be 'table1' or a path, got {source!r}", file=path)
    if source == "table1":
        chains = table1(reading)
    else:
        csv_path = Path(source) if Path(source).is_absolute() else path.parent / source
        if not csv_path.exists() and Path(source).exists():
            csv_path = Path(source)
        if reading != "kNs_per_m":
            raise DataError("eta_reading applies to Table I only; a fit's parameters.csv is in "
                            "SI units already", file=path)
        chains = read_fitted_parameters(csv_path)
    indentation = _number(data.get("indentation_s", 1.0), path, "", "indentation_s", 0.0)
    interval = _number(data.get("output_interval_s", 0.01), path, "", "output_interval_s", 0.0,
                       low_inclusive=False)
    runs_data = data["runs"]
    if not isinstance(runs_data, list) or not runs_data:
        raise DataError("runs must be a non-empty list", file=path)
    runs = []
    for i, entry in enumerate(runs_data, start=1):
        where = f"runs[{i}]."
        if not isinstance(entry, dict):
            raise DataError(f"runs[{i}] must be a mapping", file=path)
        bad = sorted(set(entry) - _RUN_KEYS)
        if bad:
            raise DataError(f"{where} unknown key(s) {bad}; expected some of {sorted(_RUN_KEYS)}",
                            file=path)
        for key in ("normal_force_N", "motion_s"):
            if key not in entry:
                raise DataError(f"{where}{key} is missing", file=path)
        F = _number(entry["normal_force_N"], path, where, "normal_force_N", 0.0,
                    low_inclusive=False)
        T = _number(entry["motion_s"], path, where, "motion_s", 0.0, low_inclusive=False)
        v = _number(entry.get("speed_m_per_s", 0.0), path, where, "speed_m_per_s")
        w = _number(entry.get("omega_rad_per_s", 0.0), path, where, "omega_rad_per_s")
        if motion == "linear" and (v == 0.0 or w != 0.0):
            raise DataError(f"{where}: a linear run needs speed_m_per_s != 0 and no "
                            f"omega_rad_per_s", file=path)
        if motion == "pan" and (w == 0.0 or v != 0.0):
            raise DataError(f"{where}: a pan run needs omega_rad_per_s != 0 and no "
                            f"speed_m_per_s", file=path)
        if motion == "creep" and (v != 0.0 or w != 0.0):
            raise DataError(f"{where}: a creep run has neither speed nor pan rate", file=path)
        if motion != "creep" and indentation <= 0:
            raise DataError("indentation_s must be > 0 before a motion", file=path)
        if not (abs(v) <= 1.0 and abs(w) <= 20.0):
            raise DataError(f"{where}: |speed| <= 1 m/s and |omega| <= 20 rad/s (the Tissue "
                            f"FMU's input ranges), got {v}, {w}", file=path)
        try:
            tissue = tissue_at_load(F, chains)
        except ParameterError as exc:
            raise DataError(f"{where}normal_force_N: {exc}", file=path) from None
        runs.append(Run(name, motion, F, v, w, indentation, T, interval, tissue.chain, reading,
                        tissue.extrapolated, tissue.from_load_N))
    warn_extrapolated(log, str(path), [r.normal_force_N for r in runs], chains)
    labels = [r.label for r in runs]
    if len(set(labels)) != len(labels):
        raise DataError(f"two runs with the same force and speed: {labels}", file=path)
    return runs


class MotionPlan:
    """Discrete block: ``plan.v_cmd`` and ``plan.omega_cmd`` are 0 during the indentation phase
    and the run's speed and pan rate from ``indentation_s`` on (zero-order hold between its
    samples at k * indentation_s; a step, as in the paper's two-step FE simulation)."""

    units = {"plan.v_cmd": "m/s", "plan.omega_cmd": "rad/s"}

    def __init__(self, speed_m_per_s: float, omega_rad_per_s: float, start_s: float):
        self.name = "plan"
        self.sample_time_s = float(start_s)
        self.inputs: tuple[str, ...] = ()
        self.outputs = ("plan.v_cmd", "plan.omega_cmd")
        self.speed, self.omega, self.start_s = float(speed_m_per_s), float(omega_rad_per_s), \
            float(start_s)

    def reset(self) -> None:
        pass

    def value(self, t_s: float) -> tuple[float, float]:
        moving = t_s >= self.start_s * (1 - 1e-12)
        return (self.speed, self.omega) if moving else (0.0, 0.0)

    def step(self, t_s: float, inputs: dict) -> dict:
        v, w = self.value(t_s)
        return {"plan.v_cmd": v, "plan.omega_cmd": w}


def tissue_start_values(chain: VoigtChain) -> dict[str, float]:
    """The Tissue FMU's parameters for a chain: tissue.E1.. [N/m], tissue.eta1.. [N.s/m]."""
    values = chain_start_values(chain)
    return values


def output_grid(run: Run) -> np.ndarray:
    """Recording instants: every output_interval_s, with the end of the indentation included."""
    n = max(1, int(round(run.stop_time_s / run.output_interval_s)))
    t = np.linspace(0.0, run.stop_time_s, n + 1)
    if run.indentation_s > 0 and run.motion != "creep":
        t = np.unique(np.concatenate([t, [run.indentation_s]]))
    return t


def build_system(run: Run, fmus_dir: Path):
    """The run as a co-simulation System (Rig + Tissue FMUs and the motion plan)."""
    from lapcam.pipeline.cosim import System
    paths = {"rig": fmus_dir / "Rig.fmu", "tissue": fmus_dir / "Tissue.fmu"}
    for name, p in paths.items():
        if not p.exists():
            raise DataError(f"{p.name} not found; run `lapcam fmus --out {fmus_dir}`"
                            + (" (the stage exports Rig.fmu itself if missing)" if name == "rig"
                               else ""), file=p)
    start = {"rig.F_load": run.normal_force_N} | tissue_start_values(run.chain)
    plan = MotionPlan(run.speed_m_per_s, run.omega_rad_per_s,
                      run.indentation_s if run.indentation_s > 0 else run.stop_time_s)
    return System(fmus={k: str(v) for k, v in paths.items()}, start_values=start,
                  connections=list(CONNECTIONS), blocks=[plan], inputs={})


def run_master(run: Run, fmus_dir: Path, rtol: float = 1e-6, progress: bool = False) -> dict:
    """Simulate one run through the co-simulation master; {signal: samples} with "time_s"."""
    from lapcam.pipeline.cosim import run as cosim_run
    system = build_system(run, Path(fmus_dir))
    result = cosim_run(system, run.stop_time_s, output_interval_s=run.output_interval_s,
                       rtol=rtol, record=list(RECORDED), progress=progress)
    out = {"time_s": np.asarray(result.time_s, float)}
    for name in RECORDED:
        out[name] = np.asarray(result[name], float)
    return out


def native_model(run: Run, n_slices: int = 4, **tissue_options):
    """Rig and tissue composed symbolically for CasADi-native integration (the reference), on
    the Tissue FMU's grid (``TISSUE_FMU_GRID``) unless ``tissue_options`` say otherwise."""
    options = TISSUE_FMU_GRID | tissue_options
    tissue = build_tissue(TissueParams(chain=run.chain, n_slices=n_slices, **options))
    return compose_rig_tissue(build_rig(RigParams(load_N=run.normal_force_N)), tissue)


def run_native(run: Run, model=None, rtol: float = 1e-8, atol: float = 1e-8,
               t_s=None) -> dict:
    """Simulate one run with CasADi's CVODES on the composed model (zero-order-hold plan)."""
    from lapcam.models.base import simulate
    if model is None:
        model = native_model(run, n_slices=4 if run.motion == "pan" else 1)
    plan = MotionPlan(run.speed_m_per_s, run.omega_rad_per_s,
                      run.indentation_s if run.indentation_s > 0 else run.stop_time_s)
    t = output_grid(run) if t_s is None else np.asarray(t_s, float)
    p = model.p0()
    for name, value in tissue_start_values(run.chain).items():
        p[model.index("parameters", name)] = value
    res = simulate(model, t, lambda tt: [run.normal_force_N, *plan.value(tt)], p=p,
                   rtol=rtol, atol=atol)
    out = {"time_s": res["time"]}
    for name in RECORDED:
        out[name] = np.asarray(res[name], float)
    return out


def summary_row(run: Run, series: dict) -> dict:
    """The steady values of a run: its last sample (the end of the motion phase)."""
    last = {name: float(values[-1]) for name, values in series.items()}
    return {"experiment": run.experiment, "normal_force_N": run.normal_force_N,
            "speed_m_per_s": run.speed_m_per_s, "omega_rad_per_s": run.omega_rad_per_s,
            "depth_mm": 1e3 * last["rig.delta"], "pressure_drag_N": last["tissue.F_p"],
            "friction_N": last["tissue.F_f"], "viscous_N": last["tissue.F_s"],
            "horizontal_force_N": last["tissue.F_x"], "torque_Nm": last["tissue.T"],
            "theta_F_deg": math.degrees(last["tissue.theta_F"]),
            "theta_B_deg": math.degrees(last["tissue.theta_B"]),
            "tissue_extrapolated": "true" if run.tissue_extrapolated else "false",
            "tissue_from_load_N": run.tissue_from_load_N}


def drift(run: Run, series: dict, name: str) -> float:
    """Relative change of a signal over the last DRIFT_WINDOW of the motion phase."""
    t, y = series["time_s"], series[name]
    i = int(np.searchsorted(t, run.stop_time_s - DRIFT_WINDOW * run.motion_s))
    scale = max(abs(y[-1]), 1e-12)
    return float((y[-1] - y[min(i, len(y) - 1)]) / scale)


def _pan_slices(params: TissueParams) -> np.ndarray:
    return params.slice_positions_m()


def reference(run: Run, tissue_params: TissueParams | None = None) -> dict:
    """Independent reference of a run's steady values (SI), not using the time-domain model.

    linear: :func:`delta_for_normal_force` (depth where the steady F_n equals the load) and its
    pressure drag; friction mu_d-law * F_n. pan: the rigid capsule has one depth for all slices
    (slice m at axial position l_m slides at omega * l_m and carries 1/n_slices of the length):
    brentq on delta for sum_m F_n,m = F_load, then T = sum_m l_m (F_p,m + mu(v_m) F_n,m).
    creep: the closed-form static depth (:func:`static_depth_m`) and the quasi-static
    rigid-contact creep at the run's end (:func:`quasi_static_creep`).
    Fluid shear (Eq. 3, ~1e-4 N) is left out of the horizontal force and torque.
    """
    from scipy.optimize import brentq
    base = TissueParams(chain=run.chain) if tissue_params is None else \
        dataclasses.replace(tissue_params, chain=run.chain)
    F = run.normal_force_N
    mu = (lambda v: float(friction_coefficient(v, base.mu_static, base.mu_dynamic,
                                               base.friction_smoothing_speed_m_per_s)))
    if run.motion == "linear":
        ref = delta_for_normal_force(base, F, run.speed_m_per_s)
        return {"depth_m": ref.delta_m, "pressure_drag_N": ref.F_p_N,
                "horizontal_force_N": ref.F_p_N + mu(run.speed_m_per_s) * F}
    if run.motion == "pan":
        ls = _pan_slices(base)
        n = len(ls)

        def contacts(delta):
            return [steady_contact(base, delta, run.omega_rad_per_s * l) for l in ls]

        def residual(delta):
            return sum(c.F_n_N for c in contacts(delta)) / n - F
        d0 = static_depth_m(base, F)
        delta = brentq(residual, 0.3 * d0, 1.2 * d0, xtol=1e-14, rtol=1e-12)
        cs = contacts(delta)
        T = sum(l * (c.F_p_N + mu(run.omega_rad_per_s * l) * c.F_n_N) for l, c in zip(ls, cs)) / n
        return {"depth_m": delta, "torque_Nm": T}
    t = np.array([0.0, run.stop_time_s])
    return {"depth_m": float(quasi_static_creep(base, F, t)[-1]),
            "static_depth_m": static_depth_m(base, F)}


def check_rows(run: Run, row: dict, series: dict, tissue_params=None) -> list[dict]:
    """Rows of steady_check.csv for one run: simulated value, reference, deviation, drift."""
    ref = reference(run, tissue_params)
    sim = {"depth_m": row["depth_mm"] * 1e-3, "pressure_drag_N": row["pressure_drag_N"],
           "horizontal_force_N": row["horizontal_force_N"] - row["viscous_N"],
           "torque_Nm": row["torque_Nm"], "static_depth_m": row["depth_mm"] * 1e-3}
    signal = {"depth_m": "rig.delta", "static_depth_m": "rig.delta",
              "pressure_drag_N": "tissue.F_p", "horizontal_force_N": "tissue.F_x",
              "torque_Nm": "tissue.T"}
    rows = []
    for quantity, value in ref.items():
        rows.append({"experiment": run.experiment, "run": run.label, "quantity": quantity,
                     "simulated": sim[quantity], "reference": value,
                     "relative_deviation": sim[quantity] / value - 1,
                     "relative_drift_last_10pct": drift(run, series, signal[quantity])})
    return rows


@dataclass(frozen=True)
class InteractionConfig:
    """The ``interaction:`` section of params.yaml.

    ``workers``: processes running the runs in parallel (spawned, one BLAS thread each;
    1 = in this process); ``rtol``: relative tolerance of the master's solver (absolute: rtol
    x each state's nominal); ``native_rtol``: CVODES tolerances (relative and absolute) of
    ``--backend native``.
    """

    workers: int = 2
    rtol: float = 1.0e-6
    native_rtol: float = 1.0e-8

    def __post_init__(self):
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) \
                or self.workers < 1:
            raise ParameterError(f"interaction.workers must be a whole number >= 1, got "
                                 f"{self.workers!r}")
        for key in ("rtol", "native_rtol"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not 0 < value < 1:
                raise ParameterError(f"interaction.{key} must be a number in (0, 1), got "
                                     f"{value!r}")


def experiment_files(paths) -> list[Path]:
    files = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            files += sorted(p.glob("*.yaml"))
        elif p.exists():
            files.append(p)
        else:
            raise DataError("experiment file or folder not found", file=p)
    if not files:
        raise DataError("no experiment files (*.yaml) found", file=", ".join(map(str, paths)))
    return files


def simulate_run(run_: Run, backend: str, fmus_dir, rtol: float, native_rtol: float):
    """One run (in a worker process or here): (series, wall time [s]); a failure of the
    solver or an FMU becomes a LapcamError naming the run."""
    t0 = time.perf_counter()
    try:
        if backend == "master":
            series = run_master(run_, Path(fmus_dir), rtol=rtol)
        else:
            series = run_native(run_, rtol=native_rtol, atol=native_rtol)
    except Exception as exc:  # name the run
        raise LapcamError(f"{run_.experiment}/{run_.label}: {exc}") from exc
    return series, time.perf_counter() - t0


def simulate_all(runs: list[Run], backend: str, fmus_dir, rtol: float, native_rtol: float,
                 workers: int, progress: bool = True) -> list[dict]:
    """The series of every run, in the order of ``runs``, on ``workers`` processes (spawned,
    one BLAS thread each; the longest runs first, so that the pool ends together)."""
    from tqdm import tqdm
    results: list = [None] * len(runs)
    bar = tqdm(total=len(runs), desc="interaction runs", unit="run", disable=not progress)

    def done(i, series, wall):
        results[i] = series
        log.info("%s/%s: %.1f s simulated in %.1f s wall", runs[i].experiment, runs[i].label,
                 runs[i].stop_time_s, wall)
        bar.update(1)

    order = sorted(range(len(runs)), key=lambda i: -runs[i].stop_time_s)
    try:
        if workers <= 1 or len(runs) == 1:
            for i in order:
                done(i, *simulate_run(runs[i], backend, fmus_dir, rtol, native_rtol))
        else:
            from concurrent.futures import as_completed

            from lapcam.pipeline.parallel import process_pool
            with process_pool(min(workers, len(runs))) as pool:
                futures = {pool.submit(simulate_run, runs[i], backend,
                                       None if fmus_dir is None else str(fmus_dir), rtol,
                                       native_rtol): i for i in order}
                try:
                    for fut in as_completed(futures):
                        done(futures[fut], *fut.result())
                except BaseException:
                    for fut in futures:
                        fut.cancel()
                    raise
    finally:
        bar.close()
    return results

