"""The FMI 3.0 co-simulation interface of the exported FMUs, on SUNDIALS CVODE.

CasADi 3.8.2 generates model-exchange FMUs only; its wrapper's co-simulation entry points are
stubs (``fmi3InstantiateCoSimulation`` returns NULL, ``fmi3DoStep`` ``fmi3Fatal``).
:func:`add_cosimulation` replaces them by ``cosimulation.c`` (next to this module): the same
instance and the same generated model code, integrated over each communication step by CVODE
(BDF, Newton iteration, dense direct linear solver; relative tolerance a tenth of the one given
to ``fmi3EnterInitializationMode`` - default 1e-6 - and ``rtol x nominal`` per state) with the
exact Jacobian from the generated directional derivatives: forward ones seeded with structurally
orthogonal groups of states (ModelStructure's sparsity), adjoint ones for the rows that depend
on most states where the FMU has them. The FMU then holds both interfaces:
:func:`add_cosimulation_element` declares ``<CoSimulation>`` beside ``<ModelExchange>``.

SUNDIALS comes from Debian's ``libsundials-dev`` (6.x): linked statically, its symbols hidden
(``--exclude-libs``), so the FMU needs nothing on the importing machine and cannot clash with
another SUNDIALS in the same process. :func:`cosimulation_unavailable` says why the interface
cannot be built here (no headers or archives: ``make sundials`` installs them where it can),
and the FMUs are then model exchange only. ``LAPCAM_FMU_COSIMULATION=0`` builds model exchange
only on purpose (to measure what the co-simulation interface costs).
"""

from __future__ import annotations

import functools
import os
import re
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from importlib import resources
from pathlib import Path

from lapcam.models.errors import FmuExportError

#: SUNDIALS archives linked into the FMU, in link order (each needs the ones after it).
LIBRARIES = ("sundials_cvode", "sundials_sunlinsoldense", "sundials_sunmatrixdense",
             "sundials_nvecserial")

_HEADERS = ("cvode/cvode.h", "nvector/nvector_serial.h", "sunlinsol/sunlinsol_dense.h",
            "sunmatrix/sunmatrix_dense.h")


def template() -> str:
    """The C source of the co-simulation interface (``cosimulation.c``)."""
    return (resources.files("lapcam.fmus") / "cosimulation.c").read_text()


@functools.lru_cache(maxsize=None)
def _probe(compiler: str) -> str | None:
    """Why ``compiler`` cannot build the interface (None: it can): headers and static archives
    of SUNDIALS 6 are looked for with a one-line compile and link."""
    if shutil.which(compiler) is None:
        return f"C compiler {compiler!r} not found"
    source = "".join(f"#include <{h}>\n" for h in _HEADERS) + (
        "#if SUNDIALS_VERSION_MAJOR != 6\n#error SUNDIALS 6 needed\n#endif\n"
        "int lapcam_probe(void) { SUNContext c; return SUNContext_Create(NULL, &c); }\n")
    with tempfile.TemporaryDirectory(prefix="lapcam-sundials-") as tmp:
        (Path(tmp) / "probe.c").write_text(source)
        result = subprocess.run([compiler, "-shared", "-fPIC", "probe.c", "-o", "probe.so",
                                 *link_flags()], cwd=tmp, capture_output=True, text=True)
    if result.returncode != 0:
        last = (result.stderr.strip().splitlines() or ["(no message)"])[-1]
        return (f"SUNDIALS 6 headers or static libraries not usable by {compiler} ({last}); "
                f"install Debian's libsundials-dev (make sundials)")
    return None


def cosimulation_unavailable() -> str | None:
    """Why the FMUs are built without the co-simulation interface, or None when it is built."""
    if os.environ.get("LAPCAM_FMU_COSIMULATION", "1").strip() in ("0", "off", "no", "false"):
        return "LAPCAM_FMU_COSIMULATION=0"
    return _probe(os.environ.get("CC", "gcc"))


def link_flags() -> list[str]:
    """The linker arguments that put SUNDIALS into the FMU's shared library (statically; its
    symbols stay local to the FMU)."""
    return ["-Wl,--exclude-libs,ALL", "-Wl,-Bstatic", *[f"-l{lib}" for lib in LIBRARIES],
            "-Wl,-Bdynamic"]


def _replace_function(text: str, signature: str, replacement: str) -> str:
    start = text.find(signature)
    if start < 0 or text.count(signature) != 1:
        raise FmuExportError(f"adding co-simulation: {signature.strip()!r} not found once in the "
                             f"generated wrapper")
    stop = text.index("\n}\n", start) + 3
    return text[:start] + replacement + text[stop:]


def _replace_once(text: str, old: str, new: str) -> str:
    if text.count(old) != 1:
        raise FmuExportError(f"adding co-simulation: expected {old.strip()[:60]!r} once in the "
                             f"generated wrapper, found it {text.count(old)} times")
    return text.replace(old, new)


def _input_nominals(wrapper: str, variables: dict[int, dict]) -> str:
    """``lapcam_u_nominal``: the inputs' nominal values (the scale of an input jump that
    restarts the integrator, ``cosimulation.c``), in the order of the wrapper's ``u_vr``."""
    refs = _value_references(wrapper, "u_vr")
    values = [repr(abs(float(variables[vr]["nominal"])) or 1.0) for vr in refs] + ["1.0"]
    return f"static const double lapcam_u_nominal[N_U + 1] = {{{', '.join(values)}}};\n"


def _value_references(wrapper: str, name: str) -> list[int]:
    match = re.search(r"fmi3ValueReference " + name + r"\[[A-Z_]+\] = \{([0-9, ]*)\};", wrapper)
    if match is None:
        raise FmuExportError(f"adding co-simulation: {name} not found in the generated wrapper")
    return [int(r) for r in match.group(1).replace(" ", "").split(",") if r]


def colour_columns(pattern: list[set[int]], n: int) -> list[int]:
    """Greedy colouring of the ``n`` columns of a sparse Jacobian whose row ``i`` has nonzeros
    in the columns ``pattern[i]``: columns of one colour share no row (structurally
    orthogonal), so one directional derivative seeded with all of them gives each exactly."""
    rows_of = [set() for _ in range(n)]
    for i, columns in enumerate(pattern):
        for j in columns:
            rows_of[j].add(i)
    colour, taken = [0] * n, []   # taken[c]: the rows colour c covers
    for j in range(n):
        c = next((c for c, rows in enumerate(taken) if not rows & rows_of[j]), len(taken))
        if c == len(taken):
            taken.append(set())
        taken[c] |= rows_of[j]
        colour[j] = c
    return colour


def _jacobian_tables(wrapper: str, root: ET.Element) -> str:
    """C tables of the state Jacobian's sparsity (from ModelStructure's
    ContinuousStateDerivative dependencies; none listed = every state), its column colours
    and its dense rows (taken by adjoint derivatives, when the FMU has them)."""
    x_vr, xdot_vr = _value_references(wrapper, "x_vr"), _value_references(wrapper, "xdot_vr")
    column_of = {vr: j for j, vr in enumerate(x_vr)}
    dependencies = {int(e.get("valueReference")): e.get("dependencies")
                    for e in root.iterfind("ModelStructure/ContinuousStateDerivative")}
    pattern = []
    for vr in xdot_vr:
        if vr not in dependencies:
            raise FmuExportError(f"adding co-simulation: no ContinuousStateDerivative for "
                                 f"value reference {vr}")
        listed = dependencies[vr]
        pattern.append(set(range(len(x_vr))) if listed is None else
                       {column_of[int(d)] for d in listed.split() if int(d) in column_of})
    # with adjoint derivatives, the rows that depend on most states are taken by one adjoint
    # call each, and the columns are coloured for the other rows only
    n = len(x_vr)
    adjoint = root.find("ModelExchange").get("providesAdjointDerivatives") == "true"
    dense = [i for i, cols in enumerate(pattern) if adjoint and len(cols) > max(8, n // 8)]
    pattern = [set() if i in dense else cols for i, cols in enumerate(pattern)]
    colour = colour_columns(pattern, len(x_vr))
    n_colours = max(colour, default=-1) + 1
    by_colour = sorted(range(len(x_vr)), key=lambda j: (colour[j], j))
    starts = [sum(1 for j in by_colour if colour[j] < c) for c in range(n_colours + 1)]
    rows_of = [sorted(i for i, cols in enumerate(pattern) if j in cols) for j in range(len(x_vr))]
    pattern_start = [0]
    for rows in rows_of:
        pattern_start.append(pattern_start[-1] + len(rows))

    def array(kind, name, values):
        return f"static const {kind} {name}[] = {{{', '.join(map(str, values or [0]))}}};\n"
    return (f"#define LAPCAM_N_COLOURS {n_colours}\n#define LAPCAM_N_DENSE {len(dense)}\n"
            + array("size_t", "lapcam_dense_row", dense)
            + array("size_t", "lapcam_colour_start", starts)
            + array("size_t", "lapcam_colour_column", by_colour)
            + array("size_t", "lapcam_pattern_start", pattern_start)
            + array("size_t", "lapcam_pattern_row", [i for rows in rows_of for i in rows]))


def add_cosimulation(wrapper: str, variables: dict[int, dict], root: ET.Element) -> str:
    """The (already patched, :func:`lapcam.fmus.wrapper.patch_wrapper`) wrapper source with the
    co-simulation interface of ``cosimulation.c`` in place of CasADi's stubs. ``variables``:
    :func:`lapcam.fmus.model_description.variable_table` of the FMU, ``root`` its repaired
    modelDescription.xml (the Jacobian's sparsity)."""
    # the instance gets a pointer to its integrator, zeroed for model-exchange instances
    text = _replace_once(wrapper, "} casadi_fmi_memory;\n",
                         "  void* cs;  /* lapcam: co-simulation integrator, or NULL */\n"
                         "} casadi_fmi_memory;\n")
    text = _replace_once(text, "m = (casadi_fmi_memory*)malloc(sizeof(casadi_fmi_memory));",
                         "m = (casadi_fmi_memory*)calloc(1, sizeof(casadi_fmi_memory));")
    for signature in ("FMI3_Export fmi3Instance fmi3InstantiateCoSimulation(",
                      "FMI3_Export fmi3Status fmi3EnterStepMode(",
                      "FMI3_Export fmi3Status fmi3DoStep("):
        text = _replace_function(text, signature, "")
    text = _replace_once(text, "FMI3_Export fmi3Status fmi3Reset(",
                         _input_nominals(wrapper, variables) + _jacobian_tables(wrapper, root)
                         + template()
                         + "FMI3_Export fmi3Status fmi3Reset(")
    text = _replace_once(text, "  m->t = startTime;\n",
                         "  m->t = startTime;\n"
                         "  lapcam_cs_tolerance(m, toleranceDefined, tolerance);\n")
    text = _replace_once(text, "    // Free memory structure\n    free(instance);\n",
                         "    lapcam_cs_free((casadi_fmi_memory*)instance);\n"
                         "    // Free memory structure\n    free(instance);\n")
    return text


def add_cosimulation_element(root: ET.Element) -> None:
    """``<CoSimulation>`` with the attributes of ``<ModelExchange>`` (identifier, derivatives)
    and what :func:`add_cosimulation` implements: any communication step, no event mode, no
    intermediate update, no FMU state; right after ``<ModelExchange>`` (the schema's order)."""
    me = root.find("ModelExchange")
    if me is None:
        raise FmuExportError("modelDescription.xml has no ModelExchange element")
    attributes = {k: v for k, v in me.attrib.items()
                  if k in ("modelIdentifier", "providesDirectionalDerivatives",
                           "providesAdjointDerivatives")}
    attributes.update({"canHandleVariableCommunicationStepSize": "true",
                       "hasEventMode": "false", "canReturnEarlyAfterIntermediateUpdate": "false",
                       "providesIntermediateUpdate": "false"})
    if root.find("CoSimulation") is not None:
        raise FmuExportError("modelDescription.xml already has a CoSimulation element")
    root.insert(list(root).index(me) + 1, ET.Element("CoSimulation", attributes))


def add_libraries(build_description: str) -> str:
    """buildDescription.xml naming the SUNDIALS libraries the sources link against."""
    root = ET.fromstring(build_description)
    configuration = root.find("BuildConfiguration")
    if configuration is None:
        raise FmuExportError("buildDescription.xml has no BuildConfiguration")
    for library in LIBRARIES:
        # external: not in the FMU's sources (a system library, linked into the binary)
        ET.SubElement(configuration, "Library",
                      {"name": library, "version": "6", "external": "true",
                       "description": "SUNDIALS (Debian libsundials-dev), linked statically"})
    ET.indent(root, space="    ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
