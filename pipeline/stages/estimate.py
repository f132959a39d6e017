"""Stage `lapcam estimation`: virtual patients, tissue estimation at insertion, controller retuned and judged.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from lapcam.models.errors import DataError, FitError, LapcamError
from lapcam.pipeline.config import (
    OtherSpelling,
    add_params_argument,
    load_section,
    non_negative_int,
    positive_int,
    tissue_model,
)
from lapcam.pipeline.control.controller_file import read_controller_file
from lapcam.pipeline.cost import add_allow_long_argument, check_work
from lapcam.pipeline.estimation.config import EstimationConfig
from lapcam.pipeline.estimation.estimator import EstimationResult
from lapcam.pipeline.estimation.patients import (
    Patient,
    load_patient,
    load_patients,
    sample_cohort,
    save_patient,
)
from lapcam.pipeline.estimation.results import (
    _json,
    plot_results,
    summary_row,
    timings_doc,
    write_cohort_metrics,
    write_summary,
)
from lapcam.pipeline.estimation.retune import (
    checks_for,
    envelope_verdict,
    estimate_patient,
    judge_on_truth,
    same_model_bed_errors,
    uses_fe_truth,
)
from lapcam.pipeline.files import (
    add_timings_argument,
    all_or_nothing,
    atomic_write,
    check_output_folder,
    check_timings_folder,
    child_path,
    write_timings,
)

log = logging.getLogger(__name__)

#: The stage's wall time per patient of a sampled cohort on the 2-core reference machine, by
#: tissue model, for the cost estimate (docs/benchmarks.md: the pipeline's 20 patients in
#: 80.3 s on the bed with the plant as truth, 319-422 s on the layer with FE truth).
PATIENT_S = {"bed": 4.0, "layer": 21.0}


def run_patient(patient: Patient, config: EstimationConfig, design_config,
                default_controller: dict, fe_config=None) -> tuple[dict, EstimationResult]:
    """Estimate, retune, and judge both controllers on the truth: (summary row, result).

    With the FE as the truth (the layer model), the row also carries the errors of the bed
    estimator on the bed's own simulated truth (``bed_same_model_*``), for comparison."""
    result = estimate_patient(patient, config, design_config, fe_config)
    checks = checks_for(patient, result, config)
    verdicts = judge_on_truth(patient, {"default": default_controller,
                                        "retuned": result.controller}, design_config, config)
    extra = {"truth": "fe" if uses_fe_truth(config) else f"plant_{config.tissue_model}",
             # the default controller's verdict: a physical limit apart from a failure
             **envelope_verdict(patient, verdicts["default"], design_config)}
    if uses_fe_truth(config):
        extra.update(same_model_bed_errors(patient, config, design_config))
    return summary_row(patient, result, checks, verdicts, extra), result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--patient", type=Path, metavar="PATH",
                      help="one patient file (experiments/patients/*.yaml), or a folder of them")
    what.add_argument("--patients", type=Path, dest="patient", action=OtherSpelling,
                      spelling="--patient", help=argparse.SUPPRESS)
    what.add_argument("--cohort", type=positive_int, nargs="?", const=0, metavar="N",
                      help="a sampled cohort of N patients (without N: estimation.cohort_size)")
    parser.add_argument("--seed", type=non_negative_int, default=None,
                        help="cohort seed (default: estimation.cohort_seed)")
    parser.add_argument("--workers", type=positive_int, default=None,
                        help="parallel processes (default: estimation.workers)")
    parser.add_argument("--out", required=True, type=Path,
                        help="output folder: summary.csv, estimation.png, controllers/*.json "
                             "(and patients/*.yaml for a sampled cohort)")
    parser.add_argument("--controller", type=Path,
                        default=Path("results/controller/controller.json"),
                        help="the default controller (lapcam design's controller.json)")
    add_timings_argument(parser, "estimation")
    add_allow_long_argument(parser)
    add_params_argument(parser, "estimation", "design", "fe", "tissue")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _patient_outcome(patient, config, design_config, default, fe_config=None):
    """run_patient, with a LapcamError returned (not raised) so the pool keeps going."""
    try:
        return run_patient(patient, config, design_config, default, fe_config)
    except LapcamError as exc:
        return exc


def _each_patient(patients, config, design_config, default, workers, fe_config=None):
    """(patient, (row, result) or LapcamError) in the patients' order; a process pool if workers > 1.

    Each patient is independent (its own truth simulation, estimate and retune), so the
    cohort splits over processes; results are taken in order, so the summary does not depend
    on the number of workers.
    """
    if workers == 1:
        for p in patients:
            yield p, _patient_outcome(p, config, design_config, default, fe_config)
        return
    from lapcam.pipeline.parallel import process_pool
    with process_pool(workers) as pool:
        futures = [pool.submit(_patient_outcome, p, config, design_config, default, fe_config)
                   for p in patients]
        for p, fut in zip(patients, futures):
            yield p, fut.result()


def run(args: argparse.Namespace) -> int:
    from lapcam.pipeline.control.design_config import load_design
    from tqdm import tqdm
    check_output_folder(args.out)
    check_timings_folder(args.timings)
    from lapcam.models.fe.config import FEConfig
    config = load_section(args.params, "estimation", EstimationConfig, inherited={
        "tissue_model": ("tissue", tissue_model(args.params))})
    design_config = load_design(args.params)
    fe_config = load_section(args.params, "fe", FEConfig)
    if not args.controller.is_file():
        raise DataError("default controller not found; run `lapcam design` first",
                        file=args.controller)
    default = read_controller_file(args.controller)      # its schema: file and key named
    check_work(f"{args.params}: estimation.retune_n_grid = {config.retune_n_grid}",
               "gain sets to judge in each patient's retune", config.retune_n_grid ** 2,
               EstimationConfig().retune_n_grid ** 2, "whose retune is part of a patient's "
               "10-15 s", args.allow_long_run)
    if args.patient is not None:
        patients = load_patients(args.patient) if args.patient.is_dir() else \
            [load_patient(args.patient)]
    else:
        n_patients = args.cohort or config.cohort_size
        check_work(f"--cohort {n_patients}", "patients to sample and estimate", n_patients,
                   EstimationConfig().cohort_size, f"tissue {config.tissue_model}",
                   args.allow_long_run, seconds_per_unit=PATIENT_S[config.tissue_model])
        patients = sample_cohort(n_patients,
                                 config.cohort_seed if args.seed is None else args.seed,
                                 config.cohort_config())
    names = [p.name for p in patients]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:   # each names its output files: one would overwrite another's
        raise DataError(f"patient names must be unique, repeated: {repeated}",
                        file=args.patient)
    started = time.perf_counter()
    rows, results = [], []
    failed = []
    workers = max(1, min(args.workers or config.workers, len(patients)))
    for p, outcome in tqdm(_each_patient(patients, config, design_config, default, workers,
                                         fe_config),
                           total=len(patients), desc="patients", unit="patient",
                           disable=args.no_progress):
        try:
            if isinstance(outcome, BaseException):
                raise outcome
            row, result = outcome
        except LapcamError as exc:      # one patient's failure is a row, not the end of the run
            log.error("%s: %s", p.name, exc)
            failed.append(p.name)
            rows.append({"patient": p.name, "true_stiffness_scale": p.stiffness_scale,
                         "true_time_scale": p.time_scale,
                         "true_wall_thickness_mm": 1e3 * p.wall_thickness_m,
                         "default_meets_specs": False, "retuned_meets_specs": False,
                         "error": str(exc)})
            continue
        row["error"] = ""
        rows.append(row)
        results.append(result)
        log.info("%s: s_E %.3f (true %.3f), s_t %.3f (true %.3f), wall %.1f mm (true %.1f), "
                 "indentation %+.1f %%, drag %+.1f %%, compute %.3f s, default %s (%s: %s), "
                 "retuned %s", p.name, row["est_stiffness_scale"], p.stiffness_scale,
                 row["est_time_scale"], p.time_scale, row["est_wall_thickness_mm"],
                 row["true_wall_thickness_mm"], row["indentation_error_pct"],
                 row["drag_error_pct"], row["compute_s"], row["default_meets_specs"],
                 row["verdict"], row["verdict_reason"], row["retuned_meets_specs"])
    out = Path(args.out)
    # every output new or every one previous (a full disk half-way leaves no mix); when every
    # patient failed, the summary and metrics that say why are written, nothing else
    with all_or_nothing():
        if args.patient is None:   # the sampled patients, as files
            for p in patients:
                save_patient(p, child_path(out / "patients", p.name, ".yaml", "patient name"))
        frame = write_summary(rows, out / "summary.csv")
        write_cohort_metrics(frame, out / "metrics.json")
        if results:
            for r in results:
                atomic_write(child_path(out / "controllers", r.patient, ".json", "patient name"),
                             lambda tmp, r=r: Path(tmp).write_text(
                                 json.dumps(r.controller, indent=2, default=_json) + "\n"))
            example = max(results, key=lambda r: abs(r.stiffness_scale - 1)
                          + abs(r.time_scale - 1)) if len(results) > 1 else results[0]
            atomic_write(out / "estimation.png",
                         lambda tmp: plot_results(frame, example, tmp))
    timing_file = write_timings(args.timings, "estimation",
                                timings_doc(frame, time.perf_counter() - started))
    if not results:
        raise FitError(f"every patient failed ({', '.join(failed)}); see summary.csv")
    log.info("%d patients in %.1f s (tissue %s, truth %s); |indentation error| max %.1f %%, "
             "|drag error| max %.1f %%, compute max %.3f s (limit 0.5 s; %s); default meets "
             "the specs on %d, retuned on %d", len(rows), time.perf_counter() - started,
             config.tissue_model, "FE" if uses_fe_truth(config) else "plant",
             frame["indentation_error_pct"].abs().max(), frame["drag_error_pct"].abs().max(),
             frame["compute_s"].max(), timing_file or "timings not written: no --timings",
             int(frame["default_meets_specs"].sum()), int(frame["retuned_meets_specs"].sum()))
    if "verdict" in frame:
        log.info("default controller's verdicts (operating envelope): %s", ", ".join(
            f"{n} {v}" for v, n in frame["verdict"].value_counts().items()))
    if uses_fe_truth(config):
        log.info("bed estimator on the bed's own truth (for comparison): |indentation error| "
                 "max %.1f %%, |drag error| max %.1f %%",
                 frame["bed_same_model_indentation_error_pct"].abs().max(),
                 frame["bed_same_model_drag_error_pct"].abs().max())
    if failed:
        log.error("%d patient(s) failed: %s", len(failed), ", ".join(failed))
        return 1
    return 0

