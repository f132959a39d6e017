"""FMI 3.0 model-exchange FMUs from :class:`ComponentModel` objects, and the `fmus` stage.

:func:`export_fmu` turns any ComponentModel into ``<name>.fmu``:

1. a CasADi ``DaeBuilder`` with one scalar per state (local, continuous), input, parameter
   (tunable) and output, named and described as in the model; the ODE and outputs are the model's
   own SX function, called on the builder's symbols, so the FMU evaluates exactly the equations
   the native integrator (:func:`lapcam.models.base.simulate`) uses;
2. ``DaeBuilder.export_fmu`` (CasADi 3.8.2, experimental) writes the C sources and
   modelDescription.xml into a temporary build directory;
3. the known defects of that output are repaired: the model description by
   :mod:`lapcam.fmus.model_description`, the C wrapper by :mod:`lapcam.fmus.wrapper`;
4. gcc compiles ``binaries/<arch>-linux/<name>.so``; the C sources stay in ``sources/``;
5. FMPy's validation checks the model description (beside the compiler), and the archive is
   zipped and moved into place atomically.

With ``LAPCAM_BUILD_CACHE`` set, steps 4-5's compile and validation are skipped for a build whose
inputs were compiled and validated before (:mod:`lapcam.fmus.build_cache`).

The stage ``lapcam fmus --out DIR [--fit-table parameters.csv] [--params params.yaml]``
exports CreepSpecimen, Tissue, Capsule, Magnet and Plant (the builders that exist) with tissue
parameters from the fit (at ``export_fmus.nominal_load_N``) or from Table I.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import inspect
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import typing
import zipfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import casadi as ca
from lapcam.fmus import build_cache, dense_jacobian
from lapcam.fmus import cosimulation as cs
from lapcam.fmus import model_description as md
from lapcam.fmus.wrapper import adjoint_unoptimised, patch_wrapper, strip_adjoint
from lapcam.models.base import ComponentModel
from lapcam.models.capsule import build_capsule
from lapcam.models.errors import FmuExportError, ParameterError
from lapcam.models.magnet import build_magnet
from lapcam.models.parameters import (
    VoigtChain,
    chain_for_load,
    read_fitted_parameters,
    table1,
    warn_extrapolated,
)
from lapcam.models.plant import PlantParams, build_plant, default_plant_tissue
from lapcam.models.plant_tissue import build_plant_tissue
from lapcam.models.specimen import build_creep_specimen
from lapcam.models.tissue import TISSUE_FMU_GRID, build_tissue
from lapcam.models.tissue_models import check_tissue_model

log = logging.getLogger(__name__)


_CAUSALITY = {"states": ("local", "continuous"), "inputs": ("input", "continuous"),
              "parameters": ("parameter", "tunable"), "outputs": ("output", "continuous")}


def fmi_platform() -> tuple[str, str]:
    """(FMI 3.0 platform tuple, shared-library suffix) of this machine, e.g. x86_64-linux, .so."""
    machine = platform.machine().lower()
    arch = {"x86_64": "x86_64", "amd64": "x86_64", "aarch64": "aarch64", "arm64": "aarch64",
            "i686": "x86", "i386": "x86"}.get(machine)
    system = {"linux": ("linux", ".so"), "darwin": ("darwin", ".dylib")}.get(sys.platform)
    if arch is None or system is None:
        raise FmuExportError(f"building FMU binaries on {machine}/{sys.platform} is not supported "
                             f"(supported: x86_64 or aarch64 on Linux or macOS)")
    return f"{arch}-{system[0]}", system[1]


def fmi_headers_dir() -> Path:
    """The FMI 3.0 headers (fmi3Functions.h ...) that ship with FMPy."""
    path = Path(str(resources.files("fmpy") / "c-code"))
    if not (path / "fmi3Functions.h").exists():
        raise FmuExportError(f"fmi3Functions.h not found in {path}")
    return path


def build_dae(model: ComponentModel) -> ca.DaeBuilder:
    """The model as a DaeBuilder: ``der(x_i) = ode_i(x, u, p)``, ``y_j = g_j(x, u, p)``."""
    dae = ca.DaeBuilder(model.name)
    symbols = {}
    for group, (causality, variability) in _CAUSALITY.items():
        symbols[group] = []
        for var in getattr(model, group):
            opts = {"unit": var.unit, "description": var.description}
            if group != "outputs":
                opts["start"] = md.input_start(var) if group == "inputs" else float(var.start)
            for key in ("min", "max"):
                value = getattr(var, key)
                if value not in (float("inf"), float("-inf")):
                    opts[key] = float(value)
            if var.nominal is not None:
                opts["nominal"] = float(var.nominal)
            symbols[group].append(dae.add(var.name, causality, variability, opts))

    def column(group):
        return ca.vertcat(*symbols[group]) if symbols[group] else ca.MX(0, 1)

    xdot, y = model.function()(column("states"), column("inputs"), column("parameters"))
    for i, x in enumerate(symbols["states"]):
        dae.eq(dae.der(x), xdot[i])
    for j, out in enumerate(symbols["outputs"]):
        dae.eq(out, y[j])
    return dae


_OPTIMISE_BELOW_BYTES = 2_000_000


def _compile_command(sources: list[Path], header_dir: Path, library: Path, cwd: Path,
                     optimised_bytes: int | None = None,
                     link: tuple[str, ...] = ()) -> list[str]:
    """``optimised_bytes``: the size of the code that is compiled with optimisation (default:
    all of ``sources``; less when a section is marked unoptimised, the adjoint); ``link``:
    linker arguments after the sources (libraries)."""
    compiler = os.environ.get("CC", "gcc")
    if shutil.which(compiler) is None:
        raise FmuExportError(f"C compiler {compiler!r} not found (set CC or install gcc)")
    # gcc's time and memory grow faster than linearly with the size of CasADi's straight-line
    # functions: the 1000-state tissue bed's 6 MB source takes about 60 s at -O1 and 15 s at -O0
    # (measured on this project's 2-core machine); large sources are compiled without optimisation.
    if optimised_bytes is None:
        optimised_bytes = sum(s.stat().st_size for s in sources)
    optimisation = "-O1" if optimised_bytes < _OPTIMISE_BELOW_BYTES else "-O0"
    return [compiler, "-shared", "-fPIC", optimisation, "-std=gnu99", f"-I{header_dir}", "-I.",
            *[os.path.relpath(s, cwd) for s in sources], "-o", os.path.relpath(library, cwd),
            *link, "-lm"]


def _compile(command: list[str], library: Path, cwd: Path) -> None:
    result = subprocess.run(command, cwd=cwd, capture_output=True, text=True)
    if result.returncode != 0:
        raise FmuExportError(f"compiling {library.name} failed ({' '.join(command)}):\n"
                             f"{result.stderr[-4000:]}")
    if result.stderr.strip():
        log.debug("compiler messages for %s:\n%s", library.name, result.stderr)


def archive_date() -> tuple[int, int, int, int, int, int]:
    """The date of every FMU archive entry: SOURCE_DATE_EPOCH (UTC) when set, else 1980-01-01
    (the earliest a zip entry can carry), so that an archive is a function of its content."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH", "").strip()
    if epoch:
        try:
            stamp = datetime.datetime.fromtimestamp(int(epoch), datetime.timezone.utc)
        except (ValueError, OverflowError, OSError) as err:
            raise FmuExportError(f"SOURCE_DATE_EPOCH must be whole seconds since 1970, "
                                 f"got {epoch!r}") from err
        if stamp.year >= 1980:
            return (stamp.year, stamp.month, stamp.day, stamp.hour, stamp.minute,
                    stamp.second - stamp.second % 2)
    return (1980, 1, 1, 0, 0, 0)


def write_archive(path: Path, entries: dict[str, Path]) -> None:
    """A zip of ``entries`` (name in the archive -> file): sorted by name, each with the
    :func:`archive_date`, mode 0644 (0755 under binaries/) and deflated, so that equal files
    give equal bytes."""
    date = archive_date()
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        for name in sorted(entries):
            info = zipfile.ZipInfo(name, date_time=date)
            info.compress_type = zipfile.ZIP_DEFLATED
            mode = 0o100755 if name.startswith("binaries/") else 0o100644
            info.external_attr = mode << 16
            info.create_system = 3
            archive.writestr(info, Path(entries[name]).read_bytes())


def export_fmu(model: ComponentModel, out_dir: str | Path, adjoint_derivatives: bool = False,
               cosimulation: bool = True, place=None) -> Path:
    """Write ``out_dir/<model.name>.fmu``, an FMI 3.0 model-exchange FMU; returns its path.
    With ``cosimulation`` it is also a co-simulation FMU (:mod:`lapcam.fmus.cosimulation`)
    unless :func:`~lapcam.fmus.cosimulation.cosimulation_unavailable` says why not (logged).

    ``adjoint_derivatives=False`` leaves CasADi's adjoint derivative code out (see
    :func:`lapcam.fmus.wrapper.strip_adjoint`: it dominates the compile time of large models);
    ``True`` keeps it, compiled without optimisation
    (:func:`lapcam.fmus.wrapper.adjoint_unoptimised`), except in a model whose Jacobian is
    dense and comes from one cached matrix (:mod:`lapcam.fmus.dense_jacobian`); forward
    directional derivatives are always included.

    ``place(archive, target)`` puts the finished archive (a file in a temporary folder) at
    ``target``; the default copies it beside ``target`` and renames it there. The pipeline
    passes its own atomic writer, so that several FMUs land as one unit.

    Raises :class:`FmuExportError` when generation, compilation or FMPy's validation of the
    result fails; nothing is written to ``out_dir`` then.
    """
    if not isinstance(model, ComponentModel):
        raise FmuExportError(f"export_fmu needs a ComponentModel, got {type(model).__name__}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{model.name}.fmu"
    platform_tuple, suffix = fmi_platform()
    with tempfile.TemporaryDirectory(prefix=f"lapcam-fmu-{model.name}-") as tmp:
        build = Path(tmp) / "build"
        build.mkdir()
        dae = build_dae(model)
        with contextlib.chdir(build):  # export_fmu writes into the working directory
            files = dae.export_fmu({"no_warning": True, "with_serialization": False})
        name = model.name
        expected = {f"{name}.c", f"{name}.h", f"{name}_wrap.c", "buildDescription.xml",
                    "modelDescription.xml"}
        if set(files) != expected:
            raise FmuExportError(f"{name}: CasADi generated {sorted(files)}, expected "
                                 f"{sorted(expected)}")
        root = md.repair((build / "modelDescription.xml").read_text(), model)
        # a dense Jacobian: directional derivatives from one cached matrix (dense_jacobian),
        # which answer an importer's forward calls faster than the adjoint code answers its
        # adjoint ones, so that code is left out
        jacobian = dense_jacobian.jacobian_functions(model)
        adjoint_derivatives = adjoint_derivatives and jacobian is None
        root.find("ModelExchange").set("providesAdjointDerivatives",
                                       "true" if adjoint_derivatives else "false")
        without_cs = cs.cosimulation_unavailable() if cosimulation else "not requested"
        if without_cs is None:
            cs.add_cosimulation_element(root)
        elif cosimulation:
            log.warning("%s: model exchange only, no co-simulation interface: %s", name,
                        without_cs)
        # a token derived from the content (CasADi's is random), no generation date
        md.set_content_token(root)
        wrap, model_c = build / f"{name}_wrap.c", build / f"{name}.c"
        wrapper_text = patch_wrapper(wrap.read_text(), name, md.variable_table(root),
                                     root.get("instantiationToken"))
        model_text, unoptimised = model_c.read_text(), 0
        if adjoint_derivatives:
            model_text, unoptimised = adjoint_unoptimised(model_text, name)
        else:
            model_text, wrapper_text = strip_adjoint(model_text, wrapper_text, name)
        if without_cs is None:
            wrapper_text = cs.add_cosimulation(wrapper_text, root)
            build_xml = build / "buildDescription.xml"
            build_xml.write_text(cs.add_libraries(build_xml.read_text()))
        sources = [model_c, wrap]
        if jacobian is not None:
            wrapper_text = dense_jacobian.patch_wrapper(wrapper_text, name, jacobian)
            sources.append(dense_jacobian.write_source(jacobian, name, build))
            build_xml = build / "buildDescription.xml"
            build_xml.write_text(dense_jacobian.add_source(build_xml.read_text(), name))
        model_c.write_text(model_text)
        wrap.write_text(wrapper_text)
        # the code compiled with optimisation: all but the unoptimised adjoint section
        optimised = sum(s.stat().st_size for s in sources) - unoptimised
        (build / "modelDescription.xml").write_text(md.to_text(root))
        library = build / f"{name}{suffix}"
        command = _compile_command(sources, fmi_headers_dir(), library, build, optimised,
                                   tuple(cs.link_flags()) if without_cs is None else ())
        key = build_cache.build_key(command, [build / "modelDescription.xml", *sources])
        if not build_cache.fetch(key, library):
            _compile_and_validate(command, library, build)
            build_cache.store(key, library)

        staged = Path(tmp) / f"{name}.fmu"
        entries = {"modelDescription.xml": build / "modelDescription.xml",
                   f"binaries/{platform_tuple}/{name}{suffix}": library}
        for local in (f"{name}.c", f"{name}.h", f"{name}_wrap.c", "buildDescription.xml",
                      *([dense_jacobian.source_name(name)] if jacobian is not None else [])):
            entries[f"sources/{local}"] = build / local
        write_archive(staged, entries)
        (place or _copy_into_place)(staged, target)
    return target


def _copy_into_place(archive: Path, target: Path) -> None:
    """Copy ``archive`` to a partial file beside ``target``, then rename it onto ``target``
    (a reader never sees half an FMU)."""
    fd, partial = tempfile.mkstemp(prefix=f".{target.stem}.", suffix=".fmu.part",
                                   dir=target.parent)
    os.close(fd)
    try:
        shutil.copyfile(archive, partial)
        os.replace(partial, target)
    except BaseException:
        Path(partial).unlink(missing_ok=True)
        raise


def _compile_and_validate(command: list[str], library: Path, build: Path) -> None:
    """Compile ``library`` in ``build`` and check the model description there with FMPy.

    The validation reads only the model description, and on the large models its check of every
    structured variable name takes as long as gcc: it runs beside the compiler (gcc is a
    subprocess, so the thread is not held back by the GIL)."""
    with ThreadPoolExecutor(max_workers=1) as pool:
        problems = pool.submit(validation_problems, build)
        _compile(command, library, build)
        if problems.result():
            raise FmuExportError(f"{library.stem}.fmu fails FMPy's validation: "
                                 + "; ".join(problems.result()))


def validation_problems(fmu: str | Path) -> list[str]:
    """FMPy's validation of an FMU (archive or extracted folder): the problems it reports."""
    from fmpy.validation import validate_fmu
    return validate_fmu(str(fmu))


@dataclass(frozen=True)
class ExportFmusConfig:
    """params.yaml section ``export_fmus``."""

    nominal_load_N: float = 2.0  # tissue parameters are taken at this normal force [N]

    def __post_init__(self):
        if not (isinstance(self.nominal_load_N, (int, float)) and self.nominal_load_N > 0):
            raise ParameterError(f"export_fmus.nominal_load_N must be a positive number of N, "
                                 f"got {self.nominal_load_N!r}")


#: (FMU name, builder): exported in this order. Imported statically, so that the stage's DVC
#: dependencies (computed from imports) include every model module the FMUs are built from.
COMPONENTS = (
    ("CreepSpecimen", build_creep_specimen),
    ("Tissue", build_tissue),
    ("Capsule", build_capsule),
    ("Magnet", build_magnet),
    ("Plant", build_plant),
    # the Plant's tissue bed as its own FMU, for the co-simulation master
    ("PlantTissue", build_plant_tissue),
)


#: FMUs exported with adjoint derivatives (the others without: see :func:`export_fmu`): the
#: plant's tissue beds, whose force outputs (and the Plant's capsule rows) depend on every cell,
#: so that the co-simulation master takes those Jacobian rows with one adjoint call each
#: instead of one forward call per state. Not the Tissue FMU of the interaction
#: experiments: with its 1088 states the adjoint took 114 s and 10 GB to build (measured),
#: against 16 s for PlantTissue (export with adjoint, in the pipeline's fmus stage).
ADJOINT_FMUS = frozenset({"Plant", "PlantTissue"})


#: FMUs exported for model exchange only: the interaction experiments' Tissue bed, whose 1088
#: states make the co-simulation interface's dense CVODE Newton matrix slow (`fmpy simulate`
#: of its README example: 30 s of CPU against 0.3 s through model exchange, measured); the
#: co-simulation systems use PlantTissue.
MODEL_EXCHANGE_ONLY = frozenset({"Tissue"})


#: Fields of a builder's parameter dataclass that one FMU sets away from the defaults (FMU name
#: -> {field: value}): the Tissue FMU's stretched grid (the 1 N contacts of the interaction
#: experiments). The Plant's and PlantTissue's beds keep their own uniform meshes.
PARAMETER_OVERRIDES = {"Tissue": TISSUE_FMU_GRID}


def tissue_chain(parameters_csv: str | Path | None, nominal_load_N: float,
                 logger=None) -> VoigtChain:
    """The four-element chain at the nominal load: from a fit's parameters.csv, else Table I
    (outside the file's loads: the nearest row's, said at WARNING on ``logger``)."""
    chains = read_fitted_parameters(parameters_csv) if parameters_csv else table1()
    if logger is not None:
        warn_extrapolated(logger, "the FMUs' tissue (export_fmus.nominal_load_N)",
                          [nominal_load_N], chains)
    return chain_for_load(nominal_load_N, chains)


def with_chain(params, chain: VoigtChain):
    """``params`` with every (nested) dataclass field ``chain`` holding a VoigtChain set to
    ``chain``: how the tissue parameters reach the Tissue model and the Plant's tissue."""
    if not dataclasses.is_dataclass(params) or isinstance(params, type):
        return params
    changes = {}
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if f.name == "chain" and isinstance(value, VoigtChain):
            changes[f.name] = chain
        else:
            new = with_chain(value, chain)
            if new is not value:
                changes[f.name] = new
    return dataclasses.replace(params, **changes) if changes else params


def builder_arguments(fn, chain: VoigtChain) -> tuple:
    """What a component builder is called with, found from its first parameter's annotation:
    the chain itself (``build_creep_specimen(chain: VoigtChain)``), or the builder's parameter
    dataclass with its defaults and the chain put in (``build_tissue(params: TissueParams)``)."""
    parameters = list(inspect.signature(fn).parameters.values())
    if not parameters:
        return ()
    hint = typing.get_type_hints(fn).get(parameters[0].name)
    candidates = typing.get_args(hint) or (hint,)
    if VoigtChain in candidates:
        return (chain,)
    for candidate in candidates:
        if inspect.isclass(candidate) and dataclasses.is_dataclass(candidate):
            return (with_chain(candidate(), chain),)
    raise FmuExportError(f"{fn.__module__}.{fn.__name__}: cannot tell what to call it with "
                         f"(first parameter annotated {hint!r}; expected VoigtChain or a "
                         f"parameter dataclass)")


def tissue_model_arguments(fmu_name: str, chain: VoigtChain, tissue_model: str):
    """The builder arguments of the FMUs whose tissue is the loop's (``tissue.model``): the
    Plant's and PlantTissue's; None for the others and for the bed (their defaults). The
    Tissue FMU of the interaction experiments stays the bed (docs/models.md 2.10, "Where the
    layer is used")."""
    if tissue_model == "bed":
        return None
    if fmu_name == "Plant":
        return (with_chain(PlantParams(tissue=default_plant_tissue(tissue_model)), chain),)
    if fmu_name == "PlantTissue":
        return (chain, tissue_model)
    return None


def build_components(chain: VoigtChain, tissue_model: str = "bed") -> dict[str, ComponentModel]:
    """{FMU name: model} of every component, with the tissue chain put in and the loop's FMUs
    on ``tissue_model``."""
    check_tissue_model(tissue_model, "build_components(tissue_model)")
    models = {}
    for fmu_name, fn in COMPONENTS:
        args = tissue_model_arguments(fmu_name, chain, tissue_model) or \
            builder_arguments(fn, chain)
        if fmu_name in PARAMETER_OVERRIDES:
            args = (dataclasses.replace(args[0], **PARAMETER_OVERRIDES[fmu_name]),)
        model = fn(*args)
        if model.name != fmu_name:
            raise FmuExportError(f"{fn.__module__}.{fn.__name__}() returned a model named "
                                 f"{model.name!r}, expected {fmu_name!r}")
        models[fmu_name] = model
    return models

