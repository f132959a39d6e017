"""Stage `lapcam fmus`: the component models and the composed plant as FMI 3.0 FMUs.

The FMUs are one unit (:func:`~lapcam.pipeline.files.all_or_nothing`): a failure at the fifth
(a full disk, a compiler error, an interrupt) leaves the previous six, never new FMUs of one
tissue chain beside old ones of another. No FMU is read back within the command.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import time
from pathlib import Path

from lapcam.fmus.export import (
    ADJOINT_FMUS,
    MODEL_EXCHANGE_ONLY,
    ExportFmusConfig,
    build_components,
    export_fmu,
    tissue_chain,
)
from lapcam.models.errors import FmuExportError, LapcamError
from lapcam.pipeline.config import (
    add_fit_table_argument,
    add_params_argument,
    load_section,
    tissue_model,
)
from lapcam.pipeline.files import all_or_nothing, atomic_write, check_output_folder

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="folder for the .fmu files")
    add_fit_table_argument(parser, "parameters.csv of `lapcam fit` (default: the paper's "
                                   "Table I)")
    add_params_argument(parser, "export_fmus", "tissue")


def run(args: argparse.Namespace) -> int:
    config = load_section(args.params, "export_fmus", ExportFmusConfig)
    model_name = tissue_model(args.params)
    check_output_folder(args.out)
    chain = tissue_chain(args.fit_table, config.nominal_load_N, log)
    source = args.fit_table or "Table I"
    log.info("tissue chain at %g N from %s: E = %s N/m, tau = %s s", config.nominal_load_N,
             source, [round(e, 1) for e in chain.stiffness_N_per_m],
             [round(t, 4) for t in chain.retardation_time_s])
    log.info("tissue model of the Plant and PlantTissue FMUs: %s (tissue.model)", model_name)
    with all_or_nothing():
        for name, model in build_components(chain, model_name).items():
            started = time.perf_counter()
            try:
                path = export_fmu(model, args.out, adjoint_derivatives=name in ADJOINT_FMUS,
                                  cosimulation=name not in MODEL_EXCHANGE_ONLY,
                                  place=_held_back_copy)
            except (LapcamError, OSError):     # OSError: the CLI names the path (a full disk)
                raise
            except Exception as exc:  # CasADi or the compiler failed in an unexpected way
                raise FmuExportError(f"{name}: {exc}") from exc
            print(f"{path}: {model.x.numel()} states, {model.u.numel()} inputs, "
                  f"{model.p.numel()} parameters, {model.y.numel()} outputs, exported in "
                  f"{time.perf_counter() - started:.2f} s")
    return 0


def _held_back_copy(archive: Path, target: Path) -> None:
    """The archive into ``target`` through atomic_write: held back with the other FMUs."""
    atomic_write(target, lambda tmp: shutil.copyfile(archive, tmp))

