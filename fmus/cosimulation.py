"""The FMI 3.0 co-simulation interface of the exported FMUs, on SUNDIALS CVODE.

CasADi 3.8.2 generates model-exchange FMUs only; its wrapper's co-simulation entry points are
stubs (``fmi3InstantiateCoSimulation`` returns NULL, ``fmi3DoStep`` ``fmi3Fatal``).
:func:`add_cosimulation` replaces them by ``cosimulation.c`` (next to this module): the same
instance and the same generated model code, integrated over each communication step by CVODE
(BDF, Newton iteration, sparse direct linear solver KLU on the Jacobian's pattern; relative
tolerance a tenth of the one given to ``fmi3EnterInitializationMode`` - default 1e-6 - and
``rtol x nominal`` per state) with the exact Jacobian from the generated directional
derivatives: forward ones seeded with structurally orthogonal groups of states (ModelStructure's
sparsity), adjoint ones for the rows that depend on most states where the FMU has them. CVODE
restarts on every change the importer makes to an input, state, parameter or the time.
The FMU then holds both interfaces:
:func:`add_cosimulation_element` declares ``<CoSimulation>`` beside ``<ModelExchange>``.

SUNDIALS comes from Debian's ``libsundials-dev`` (6.x), KLU from SuiteSparse (Debian's
``libsuitesparse-dev``): linked statically, their symbols hidden (``--exclude-libs``), so the
FMU needs nothing on the importing machine and cannot clash with another SUNDIALS or KLU in the
same process. :func:`cosimulation_unavailable` says why the interface cannot be built here
(no headers or archives: ``make sundials`` installs them where it can), and the FMUs are then
model exchange only. ``LAPCAM_FMU_COSIMULATION=0`` builds model exchange only on purpose (to
measure what the co-simulation interface costs).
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

#: SUNDIALS archives linked into the FMU, in link order (each needs the ones after it), then
#: the sparse direct solver KLU that SUNDIALS' KLU linear solver calls (SuiteSparse, Debian's
#: libsuitesparse-dev) and KLU's orderings.
LIBRARIES = ("sundials_cvode", "sundials_sunlinsolklu", "sundials_sunmatrixsparse",
             "sundials_nvecserial", "klu", "amd", "colamd", "btf", "suitesparseconfig")

_HEADERS = ("cvode/cvode.h", "nvector/nvector_serial.h", "sunlinsol/sunlinsol_klu.h",
            "sunmatrix/sunmatrix_sparse.h")

#: where Debian keeps klu.h, which sunlinsol_klu.h includes
SUITESPARSE_INCLUDE = "/usr/include/suitesparse"


#: the line of ``cosimulation.c`` that the Jacobian's tables replace (after the includes)
_TABLES = "/* lapcam: the Jacobian's tables (lapcam.fmus.cosimulation._jacobian_tables) */\n"


def template() -> str:
    """The C source of the co-simulation interface (``cosimulation.c``)."""
    return (resources.files("lapcam.fmus") / "cosimulation.c").read_text()


@functools.lru_cache(maxsize=None)
def _probe(compiler: str) -> str | None:
    """Why ``compiler`` cannot build the interface (None: it can): headers and static archives
    of SUNDIALS 6 and KLU are looked for with a small compile and link."""
    if shutil.which(compiler) is None:
        return f"C compiler {compiler!r} not found"
    source = "".join(f"#include <{h}>\n" for h in _HEADERS) + (
        "#if SUNDIALS_VERSION_MAJOR != 6\n#error SUNDIALS 6 needed\n#endif\n"
        "int lapcam_probe(void) { SUNContext c; return SUNContext_Create(NULL, &c) ||\n"
        "  SUNLinSol_KLU(NULL, NULL, c) != NULL; }\n")   # links KLU's archives too
    with tempfile.TemporaryDirectory(prefix="lapcam-sundials-") as tmp:
        (Path(tmp) / "probe.c").write_text(source)
        result = subprocess.run([compiler, "-shared", "-fPIC", "probe.c", "-o", "probe.so",
                                 *link_flags()], cwd=tmp, capture_output=True, text=True)
    if result.returncode != 0:
        last = (result.stderr.strip().splitlines() or ["(no message)"])[-1]
        return (f"SUNDIALS 6 or KLU headers or static libraries not usable by {compiler} "
                f"({last}); install Debian's libsundials-dev and libsuitesparse-dev "
                f"(make sundials)")
    return None


def cosimulation_unavailable() -> str | None:
    """Why the FMUs are built without the co-simulation interface, or None when it is built."""
    if os.environ.get("LAPCAM_FMU_COSIMULATION", "1").strip() in ("0", "off", "no", "false"):
        return "LAPCAM_FMU_COSIMULATION=0"
    return _probe(os.environ.get("CC", "gcc"))


def link_flags() -> list[str]:
    """The compiler and linker arguments that put SUNDIALS and KLU into the FMU's shared library
    (statically; their symbols stay local to the FMU)."""
    return [f"-I{SUITESPARSE_INCLUDE}", "-Wl,--exclude-libs,ALL", "-Wl,-Bstatic",
            *[f"-l{lib}" for lib in LIBRARIES], "-Wl,-Bdynamic"]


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
    # the sparse Newton matrix, column-compressed: each column's pattern rows, the dense rows
    # and the diagonal (I - gamma J), rows ascending; kind 1 of an entry: from the forward
    # derivative of the column's colour, 2: from a dense row's adjoint, 0: a structural zero
    csc_start, csc_row, csc_kind, dense_position = [0], [], [], [[0] * n for _ in dense]
    dense_index = {i: k for k, i in enumerate(dense)}
    for j, rows in enumerate(map(set, rows_of)):
        for i in sorted(rows | set(dense) | {j}):
            if i in dense_index:
                dense_position[dense_index[i]][j] = len(csc_row)
            csc_kind.append(1 if i in rows else 2 if i in dense_index else 0)
            csc_row.append(i)
        csc_start.append(len(csc_row))

    def array(kind, name, values):
        return f"static const {kind} {name}[] = {{{', '.join(map(str, values or [0]))}}};\n"
    return (f"#define LAPCAM_N_COLOURS {n_colours}\n#define LAPCAM_N_DENSE {len(dense)}\n"
            f"#define LAPCAM_NNZ {len(csc_row)}\n"
            + array("size_t", "lapcam_dense_row", dense)
            + array("size_t", "lapcam_colour_start", starts)
            + array("size_t", "lapcam_colour_column", by_colour)
            + array("sunindextype", "lapcam_csc_start", csc_start)
            + array("sunindextype", "lapcam_csc_row", csc_row)
            + array("unsigned char", "lapcam_csc_kind", csc_kind)
            + array("sunindextype", "lapcam_dense_position",
                    [k for row in dense_position for k in row]))


def add_cosimulation(wrapper: str, root: ET.Element) -> str:
    """The (already patched, :func:`lapcam.fmus.wrapper.patch_wrapper`) wrapper source with the
    co-simulation interface of ``cosimulation.c`` in place of CasADi's stubs; ``root``: the
    FMU's repaired modelDescription.xml (the Jacobian's sparsity)."""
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
                         _replace_once(template(), _TABLES, _jacobian_tables(wrapper, root))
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
    """buildDescription.xml naming the SUNDIALS and SuiteSparse libraries the sources link
    against."""
    root = ET.fromstring(build_description)
    configuration = root.find("BuildConfiguration")
    if configuration is None:
        raise FmuExportError("buildDescription.xml has no BuildConfiguration")
    for library in LIBRARIES:
        # external: not in the FMU's sources (a system library, linked into the binary)
        if library.startswith("sundials_"):
            attributes = {"version": "6",
                          "description": "SUNDIALS (Debian libsundials-dev), linked statically"}
        else:   # each SuiteSparse library has its own version: the package's is named
            attributes = {"description": "SuiteSparse 5 (Debian libsuitesparse-dev; KLU and BTF "
                                         "LGPL-2.1+, AMD and COLAMD BSD-3), linked statically"}
        ET.SubElement(configuration, "Library",
                      {"name": library, "external": "true", **attributes})
    ET.indent(root, space="    ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
