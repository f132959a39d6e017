"""Stage ``lapcam sweep``: virtual-patient cohort sweeps of the closed loop on dask.distributed.

``lapcam sweep experiments/cohort.yaml --out DIR [--scheduler ADDRESS] [--workers N]``

One *run* is one patient x one closed-loop scenario x one controller variant: the scenario
file (``experiments/closed_loop/*.yaml``: Plant.fmu, the FlexiForce block and the
:class:`~lapcam.pipeline.control.force_control.ForceControlLoop` block) run through
:func:`lapcam.pipeline.scenarios.closed_loop.run_scenario` and summarised by
:func:`~lapcam.pipeline.scenarios.closed_loop.summarise`, with the patient put in:

* tissue: the patient's true chain (``Patient.plant_start_values()``: ``tissue.E1..4``,
  ``tissue.eta1..4``) in ``start_values`` (``run_scenario`` then starts the plant at rest on
  that tissue);
* wall (``wall: shift``, the default): the scenario's ``plant.H`` profile shifted so that
  ``H(0)`` is the patient's wall thickness (a constant wall becomes the patient's; a 10 mm step
  stays a 10 mm step, from the patient's wall); ``wall: scenario`` keeps the scenario's
  profile (a traverse over a given 20 -> 46 mm wall);
* initial gap (``start: set_point``, the default): the loop starts at the gap D0 at which this
  patient's capsule rests at the set point on its wall (:func:`set_point_gap_m`, clipped to
  the arm's range [D_min, D_max]: on a thick wall 2 N may need D < 0, the stator then starts
  on the skin); ``start: scenario`` keeps the scenario's D0 (anchoring from light contact);
* sensors: every ``ForceSensor`` block gets the patient's noise, gain error and hysteresis
  (``noise_sigma_N, gain_error, hysteresis_N``) and seed (``Patient.seed``), the loop's Hall
  sensor the patient's ``hall_noise_m`` and seed + 1: the variants of one patient see the same
  noise, so they are compared on equal terms;
* controller (the loop block's ``controller.design``): ``default`` is the cohort file's
  design (``results/controller/controller.json``), ``retuned`` the controller
  :func:`lapcam.pipeline.estimation.estimate_patient` retunes from the patient's simulated
  insertion measurement, ``open`` the default design with D held (``closed_loop``'s open mode).
  Gains the scenario gives explicitly are dropped so the variant's design is what runs.

Cohort file (YAML; paths relative to the file; unknown keys are errors)::

    description: text
    cohort: {n_patients: 200, seed: 8, config: {...}}   # sample_cohort(n, seed, CohortConfig(..))
    # or: patients: [patients/p01.yaml, ...]           # explicit patient files (load_patient)
    scenarios:
      - closed_loop/thickness_step.yaml                # a scenario file as it is
      - {path: closed_loop/thickness_step.yaml, name: step_short,   # or a template:
         overrides: {run: {stop_time_s: 0.5}},         # merged like an experiment file
         start: set_point, wall: shift}                # (defaults; see above)
    controllers: [default, retuned]                    # any of default, retuned, open
    default_controller: ../results/controller/controller.json

Execution. The client plans every run, skips the finished ones (``DIR/runs/<key>.json`` whose
``spec_sha256`` matches: patient, scenario with its FMUs' hashes, controller, metric settings),
and submits the rest to a dask cluster: a ``LocalCluster`` (processes, one thread each, nannies
that restart a dead worker) or ``Client(--scheduler)``. The FMUs reach the workers as bytes in
a worker plugin (:class:`FmuShipment`: the scheduler hands it to every worker, also to
workers that join or restart later); each worker caches them in a temporary folder under
their SHA-256 and checks the hash of the cached file before every use (:func:`cached_fmu`).
A retuned run depends on its patient's estimation task (one per patient; its controller is
saved to ``DIR/controllers/<patient>.json`` and reused on a rerun). Results are gathered with a
tqdm bar over ``as_completed``; each is written on arrival, atomically, to its own file, by
the client alone. A task whose worker dies is rescheduled by the scheduler
(``allowed_failures`` times); since a run's file is named by its key, a result can be neither
lost (the file is written only from a finished task) nor duplicated. A retuned run whose
controller has the default's gains, set point and limits (:func:`effective_controller_sha256`)
would repeat the default run bit for bit: it takes that run's result instead. A run that cannot
be made (a ``LapcamError``: no rest state at the start, a solver failure) is a row with
``error`` set: counted in ``n_errors``, left out of the rates; a task that raises anything
else (or outlives ``allowed_failures``) is reported and retried on the next rerun.

Outputs in ``DIR``: ``runs/*.json`` (one per run), ``controllers/*.json``, ``runs.h5`` (HDF5,
one row per finished run, units as attributes: :func:`write_runs_table`; rewritten atomically
while results arrive, at most every ``table_interval_s``, attribute ``complete`` False until
the sweep ends) and ``runs.csv`` (the same rows: patient parameters, ``scenario``,
``controller``, ``mode``, the closed-loop metrics), ``summary.csv`` and ``summary.json`` (per controller and scenario, and over all
scenarios: fall, overload and band-violation rates with Wilson intervals, mean time outside the
band with a percentile-bootstrap interval, percentiles; default against retuned, paired by
patient), ``outcome_vs_patient.png`` (outcome against wall thickness and stiffness scale).
:func:`sweep_report_section` turns ``DIR`` into an HTML section for the tuning report.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

from lapcam.pipeline.files import atomic_write
from lapcam.pipeline.scenarios.closed_loop import ClosedLoopConfig
from lapcam.pipeline.sweep.cohort import Cohort, _json_default
from lapcam.pipeline.sweep.config import METRIC_COLUMNS, RUNS_TABLE, SweepConfig
from lapcam.pipeline.sweep.fmu_cache import FmuShipment
from lapcam.pipeline.sweep.outputs import write_outputs
from lapcam.pipeline.sweep.runs import (
    RunSpec,
    _patient_dict,
    _read_json,
    _row,
    estimate_one,
    estimation_sha256,
    finished,
    plan_runs,
    run_one,
    stop_running_tasks,
)
from lapcam.pipeline.sweep.runs_table import _RunsTable

log = logging.getLogger(__name__)


@dataclass
class SweepOutcome:
    rows: list
    n_planned: int
    n_skipped: int
    n_run: int
    n_failed: int
    failures: list = field(default_factory=list)
    wall_time_s: float = math.nan
    n_estimated: int = 0               # estimation tasks run (not reused from controllers/)


def _make_client(scheduler: str | None, workers: int, config: SweepConfig):
    import dask
    from distributed import Client, LocalCluster
    dask.config.set({"distributed.scheduler.allowed-failures": config.allowed_failures})
    if scheduler:
        return Client(scheduler), None
    import signal
    import threading
    # The nannies and workers inherit "ignore SIGINT" (across exec): Ctrl-C, sent to the
    # whole process group, is the client's to handle (one line, cluster closed), not a
    # traceback from every worker process.
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main_thread else None
    try:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=config.threads_per_worker,
                               processes=True, dashboard_address=None,
                               memory_limit=config.worker_memory_limit)
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)
    return Client(cluster), cluster


def run_sweep(cohort: Cohort, out: str | Path, *, config: SweepConfig = SweepConfig(),
              closed_loop: ClosedLoopConfig = ClosedLoopConfig(), estimation_config=None,
              design_config=None, client=None, scheduler: str | None = None,
              workers: int | None = None, progress: bool = True) -> SweepOutcome:
    """Run every unfinished run of ``cohort`` and write ``out`` (module docstring).

    ``estimation_config``/``design_config``: how retuned controllers are made
    (``estimate_patient``; None: their defaults). ``client``: an existing dask Client; else
    ``scheduler`` (address) or a local cluster of ``workers`` processes (default
    ``config.workers``). A cluster is started only if something is left to run.
    """
    import time

    from distributed import as_completed
    from tqdm import tqdm
    t_start = time.perf_counter()
    out = Path(out)
    if estimation_config is None and "retuned" in cohort.controllers:
        from lapcam.pipeline.estimation.config import EstimationConfig
        estimation_config = EstimationConfig()
    runs = plan_runs(cohort, closed_loop, estimation_config, design_config)
    todo = [r for r in runs if not finished(out, r)]
    n_skipped = len(runs) - len(todo)
    if n_skipped:
        log.info("%d of %d runs already finished in %s: skipped", n_skipped, len(runs), out)
    failures, n_estimated = [], 0
    todo_keys = {r.key for r in todo}
    done = [r for r in runs if r.key not in todo_keys]      # their rows start runs.h5
    table = _RunsTable(out / RUNS_TABLE, dict(zip((r.key for r in done), collect_rows(out, done))),
                       len(runs), config.table_interval_s)
    if todo:
        own = client is None
        cluster = None
        if own:
            client, cluster = _make_client(scheduler, workers or config.workers, config)
        try:
            failures, n_estimated = _execute(client, cohort, todo, out, config, closed_loop,
                                             (estimation_config, design_config), progress,
                                             as_completed, tqdm, table)
        except BaseException:
            if cluster is not None:      # our own workers: not another client's on a cluster
                _stop_running_tasks(client)
            raise
        finally:
            if own:
                client.close()
                if cluster is not None:
                    cluster.close()
    rows = collect_rows(out, runs)
    write_outputs(out, rows, cohort, closed_loop, config, n_planned=len(runs))
    run_failures = [f for f in failures if not f[0].startswith("estimate ")]
    return SweepOutcome(rows=rows, n_planned=len(runs), n_skipped=n_skipped,
                        n_run=len(todo) - len(run_failures), n_failed=len(run_failures),
                        failures=failures, wall_time_s=time.perf_counter() - t_start,
                        n_estimated=n_estimated)


def _stop_running_tasks(client) -> None:
    """End the tasks the local workers run (an interrupt, an error), so that the workers close
    at once, their tasks' ``finally`` clauses run (no unzipped FMU left in the temporary
    folder) and no worker is killed past the nanny's timeout."""
    try:
        client.run(stop_running_tasks, on_error="ignore")
    except Exception as exc:         # noqa: BLE001 -- closing the cluster still ends them
        log.debug("stopping the running tasks: %r", exc)


def _execute(client, cohort, todo, out, config, closed_loop, retune_configs, progress,
             as_completed, tqdm, table: _RunsTable) -> tuple[list, int]:
    estimation_config, design_config = retune_configs
    shipment = FmuShipment({sha: Path(p).read_bytes() for sha, p in cohort.fmus.items()},
                           str(config.cache_dir()))
    client.register_plugin(shipment, name=FmuShipment.name)
    cache_dir = str(config.cache_dir())
    est_futures, controllers, estimates = {}, {}, {}
    futures, by_run = {}, {}
    # non-retuned runs first: a retuned run whose controller turns out to be the default one
    # takes the default run's result (run_one's same_doc/same_result) instead of simulating
    for r in sorted(todo, key=lambda r: r.variant == "retuned"):
        p = r.patient
        ctl, est = cohort.default_controller, None
        same = None
        if r.variant == "retuned" and "default" in cohort.controllers:
            key = (p.name, r.scenario.name, "default")
            same = by_run.get(key)
            if same is None:
                done = _read_json(out / "runs" / f"{p.name}__{r.scenario.name}__default.json")
                if isinstance(done, dict) and isinstance(done.get("row"), dict):  # finished
                    same = {"row": {k: done["row"].get(k) for k in
                                    METRIC_COLUMNS + ["error", "D0_m"]}}
        if r.variant == "retuned":
            if p.name not in controllers and p.name not in est_futures:
                est_sha = estimation_sha256(p, estimation_config, design_config)
                doc = _read_json(out / "controllers" / f"{p.name}.json")
                if isinstance(doc, dict) and doc.get("estimation_sha256") == est_sha:
                    controllers[p.name], estimates[p.name] = doc["controller"], doc["estimate"]
                else:
                    est_futures[p.name] = client.submit(
                        estimate_one, p, estimation_config, design_config, pure=False,
                        key=f"lapcam-estimate-{p.name}-{est_sha[:16]}")
            ctl = controllers.get(p.name)
            est = est_futures.get(p.name)       # a future: dask passes its result
        fut = client.submit(run_one, p, r.scenario, r.variant, ctl, closed_loop, cache_dir, est,
                            cohort.default_controller if same is not None else None, same,
                            pure=False, key=f"lapcam-run-{r.spec_sha256[:24]}")
        futures[fut] = r
        by_run[(p.name, r.scenario.name, r.variant)] = fut
    by_future = dict(futures)
    est_by_future = {f: name for name, f in est_futures.items()}
    failures = []
    bar = tqdm(total=len(futures), desc="sweep runs", unit="run", disable=not progress)
    pending_rows = []                     # retuned runs done before their estimate was saved
    try:
        for fut in as_completed(list(futures) + list(est_futures.values())):
            if fut in est_by_future:
                name = est_by_future[fut]
                try:
                    res = fut.result()
                except Exception as exc:   # noqa: BLE001 -- a worker crash or a bug: reported
                    failures.append((f"estimate {name}", repr(exc)))
                    continue
                patient = next(r.patient for r in todo if r.patient.name == name)
                est_sha = estimation_sha256(patient, estimation_config, design_config)
                if res["controller"] is not None:
                    atomic_write(out / "controllers" / f"{name}.json", lambda tmp: Path(tmp)
                                 .write_text(json.dumps({"estimation_sha256": est_sha,
                                                         "patient": _patient_dict(patient),
                                                         **res}, indent=1,
                                                        default=_json_default)))
                controllers[name], estimates[name] = res["controller"], res["estimate"]
                continue
            r = by_future[fut]
            try:
                res = fut.result()
            except Exception as exc:       # noqa: BLE001 -- KilledWorker after allowed_failures
                failures.append((r.key, repr(exc)))
                bar.update(1)
                continue
            if r.variant == "retuned" and r.patient.name not in controllers:
                pending_rows.append((r, res))
            else:
                table.add(r.key, _save_run(out, r, res, controllers, estimates, cohort))
            bar.update(1)
        for r, res in pending_rows:
            table.add(r.key, _save_run(out, r, res, controllers, estimates, cohort))
    finally:
        bar.close()
        table.flush()
    for key, msg in failures:
        log.error("%s failed: %s", key, msg)
    return failures, len(est_futures)


def _save_run(out, r: RunSpec, res: dict, controllers, estimates, cohort) -> dict:
    """Write the run's file (atomically) and return its row."""
    ctl = controllers.get(r.patient.name) if r.variant == "retuned" else cohort.default_controller
    est = estimates.get(r.patient.name) if r.variant == "retuned" else None
    doc = {"spec_sha256": r.spec_sha256,
           "row": _row(r, res["row"], est, ctl or {}, cohort.default_controller),
           "wall_time_s": res["wall_time_s"], "cpu_time_s": res.get("cpu_time_s"),
           "pid": res["pid"],
           "reused_default_run": bool(res.get("reused", False))}
    atomic_write(Path(out) / "runs" / f"{r.key}.json",
                 lambda tmp: Path(tmp).write_text(json.dumps(doc, indent=1,
                                                             default=_json_default)))
    return doc["row"]


def collect_rows(out: str | Path, runs: list[RunSpec]) -> list[dict]:
    """The rows of the planned runs that have finished (one per key, in plan order)."""
    rows = []
    for r in runs:
        doc = _read_json(Path(out) / "runs" / f"{r.key}.json")
        if isinstance(doc, dict) and doc.get("spec_sha256") == r.spec_sha256:
            rows.append(doc["row"])
    return rows

