"""Forward directional derivatives from one sparse Jacobian per model point, for FMUs whose
state Jacobian is dense (the layer tissue: every cell's pressure depends on every cell's creep).

CasADi's generated ``fmi3GetDirectionalDerivative`` runs the model's forward-mode code once per
call. An importer that assembles the Jacobian (the co-simulation master, CVODE in the
co-simulation interface) calls it once per group of columns that share no row; on the bed the
groups are few (about 23 for 390 states), on the layer every state column is its own group, so
a Jacobian took 390 forward sweeps of the whole model: 0.21 s, most of a layer run (measured:
docs/benchmarks.md). Here the exported library also holds the model's sparse Jacobian
``d [xdot; y] / d [x; u]`` as one generated CasADi function. It is evaluated once per model point
(the cache is dropped wherever the wrapper marks the model values stale) and every directional
derivative is then the product of that matrix with the seed, on the seeded columns only. The
result is the same derivative (CasADi's symbolic Jacobian and its forward mode are both exact);
calls that seed a parameter or the time keep the generated forward code.

Only FMUs whose state Jacobian has more than :data:`DENSE_FRACTION` of its entries non-zero get
it: on the bed's banded Jacobian the grouped forward sweeps are already cheap, and their FMUs
stay byte for byte as they were.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import casadi as ca
from lapcam.fmus.wrapper import _function_start, _replace_once
from lapcam.models.base import ComponentModel
from lapcam.models.errors import FmuExportError

#: State Jacobians with more than this fraction of their entries non-zero get the cached
#: Jacobian (the layer Plant: 0.41; the bed Plant: 0.02).
DENSE_FRACTION = 0.15


def jacobian_functions(model: ComponentModel) -> ca.Function | None:
    """``<name>_lapcam_jacobian(t, x, z, p, u) -> (J_w, G)`` with the argument list of the
    wrapper's model function, for a model whose state Jacobian is dense and that declares the
    quantities w its dense coupling passes through (``metadata["bottleneck"]``: the equations
    with w as symbols, and w as a function of the states and inputs): J_w = d [ode; y] /
    d [x; u; w] with w held (sparse: the bed's pattern plus one column per deflection), G =
    d w / d [x; u]. The model's Jacobian is ``J_w[:, xu] + J_w[:, w] G``. None for the others."""
    nx = model.x.numel()
    bottleneck = model.metadata.get("bottleneck")
    if nx == 0 or bottleneck is None:
        return None
    if ca.jacobian(model.ode, model.x).nnz() <= DENSE_FRACTION * nx * nx:
        return None
    w, e, xu = bottleneck["w"], bottleneck["e"], ca.vertcat(model.x, model.u)
    e_of, w_of_e = bottleneck["e_of"], bottleneck["w_of_e"]
    w_of = ca.substitute(w_of_e, e, e_of)
    J_w = ca.jacobian(ca.vertcat(bottleneck["ode"], bottleneck["y"]), ca.vertcat(xu, w))
    J_w = ca.substitute(J_w, w, w_of)       # evaluated where w is the model's
    # G by the chain rule through e: the model's dw/de (``dw_de``, w = dw_de e), then the
    # constant map from the states to e; differentiating w(x) directly repeats dw/de for
    # every element of a cell (7 times the code), CasADi's jacobian of w(e) 4 times
    G = ca.mtimes(bottleneck["dw_de"], ca.jacobian(e_of, xu)) + ca.jacobian(w_of_e, xu)
    G = ca.substitute(G, e, e_of)
    t = ca.SX.sym("t")
    z = ca.SX(0, 1)
    return ca.Function(f"{model.name}_lapcam_jacobian", [t, model.x, z, model.p, model.u],
                       [J_w, G], ["t", "x", "z", "p", "u"], ["J_w", "G"])


def source_name(name: str) -> str:
    return f"{name}_jacobian.c"


def write_source(fun: ca.Function, name: str, build: Path) -> Path:
    """The generated C of :func:`jacobian_functions` as ``<name>_jacobian.c`` in ``build``."""
    gen = ca.CodeGenerator(source_name(name), {"with_header": False,
                                               "casadi_int": "long long int"})
    gen.add(fun)
    text = gen.dump()
    path = build / source_name(name)
    path.write_text(text)
    return path


def _c_ints(values) -> str:
    values = [int(v) for v in values]
    lines = []
    for i in range(0, len(values), 24):
        lines.append("  " + ", ".join(str(v) for v in values[i:i + 24]))
    return "{\n" + ",\n".join(lines) + "\n}" if values else "{0}"


def patch_wrapper(text: str, name: str, fun: ca.Function) -> str:
    """The wrapper with the cached Jacobian: instance fields, invalidation wherever the
    generated code marks the model values stale, and ``evaluate_forward`` answering from it:
    ``d = J_w[:, xu] s + J_w[:, w] (G s)`` for a seed s on the states and inputs."""
    sp_j, sp_g = fun.sparsity_out(0), fun.sparsity_out(1)
    n_w = sp_g.size1()
    fields = ("  int up_to_date;\n"
              "  // lapcam: the cached Jacobian factors J_w, G (dense_jacobian.py)\n"
              "  int lapcam_jac_ok;\n"
              f"  double lapcam_jac_J[{max(sp_j.nnz(), 1)}];\n"
              f"  double lapcam_jac_G[{max(sp_g.nnz(), 1)}];\n"
              f"  double lapcam_jac_tw[{max(n_w, 1)}];\n"
              f"  long long int lapcam_jac_iw[{max(fun.sz_iw(), 1)}];\n"
              f"  double lapcam_jac_w[{max(fun.sz_w(), 1)}];\n")
    text = _replace_once(text, "  int up_to_date;\n", fields, "cached Jacobian fields")
    stale = "m->up_to_date = 0;"
    if text.count(stale) < 1:
        raise FmuExportError(f"patching the generated FMI wrapper (cached Jacobian): expected "
                             f"{stale!r} at least once")
    text = text.replace(stale, "m->up_to_date = 0; m->lapcam_jac_ok = 0;")

    start = _function_start(text, "int evaluate_forward(casadi_fmi_memory* m) {")
    helper = (
        "/* lapcam: forward directional derivatives from the cached Jacobian factors "
        "(dense_jacobian.py) */\n"
        f"int {name}_lapcam_jacobian(const double** arg, double** res, long long int* iw, "
        "double* w, int mem);\n"
        f"#define LAPCAM_N_W {n_w}\n"
        f"static const int lapcam_J_colind[{sp_j.size2() + 1}] = {_c_ints(sp_j.colind())};\n"
        f"static const int lapcam_J_row[{max(sp_j.nnz(), 1)}] = {_c_ints(sp_j.row())};\n"
        f"static const int lapcam_G_colind[{sp_g.size2() + 1}] = {_c_ints(sp_g.colind())};\n"
        f"static const int lapcam_G_row[{max(sp_g.nnz(), 1)}] = {_c_ints(sp_g.row())};\n"
        "static void lapcam_jac_column(casadi_fmi_memory* m, int c, double s) {\n"
        "  int k, r;\n"
        "  double v;\n"
        "  for (k = lapcam_J_colind[c]; k < lapcam_J_colind[c + 1]; ++k) {\n"
        "    r = lapcam_J_row[k];\n"
        "    v = m->lapcam_jac_J[k] * s;\n"
        "    if (r < N_X) m->dxdot[r] += v; else m->dy[r - N_X] += v;\n"
        "  }\n"
        "}\n"
        "static int lapcam_jac_forward(casadi_fmi_memory* m) {\n"
        "  size_t i;\n"
        "  int c, k;\n"
        "  double s;\n"
        "  const double* arg[5];\n"
        "  double* res[2];\n"
        "  for (i = 0; i < N_P; ++i) if (m->dp[i] != 0) return -1;  /* a parameter seed */\n"
        "  if (!m->lapcam_jac_ok) {\n"
        "    arg[0] = &m->t; arg[1] = m->x; arg[2] = m->z; arg[3] = m->p; arg[4] = m->u;\n"
        "    res[0] = m->lapcam_jac_J; res[1] = m->lapcam_jac_G;\n"
        f"    if ({name}_lapcam_jacobian(arg, res, m->lapcam_jac_iw, m->lapcam_jac_w, 0)) "
        "return 1;\n"
        "    m->lapcam_jac_ok = 1;\n"
        "  }\n"
        "  for (i = 0; i < N_X; ++i) m->dxdot[i] = 0;\n"
        "  for (i = 0; i < N_Y; ++i) m->dy[i] = 0;\n"
        "  for (k = 0; k < LAPCAM_N_W; ++k) m->lapcam_jac_tw[k] = 0;\n"
        "  for (c = 0; c < N_X + N_U; ++c) {\n"
        "    s = c < N_X ? m->dx[c] : m->du[c - N_X];\n"
        "    if (s == 0) continue;\n"
        "    lapcam_jac_column(m, c, s);\n"
        "    for (k = lapcam_G_colind[c]; k < lapcam_G_colind[c + 1]; ++k)\n"
        "      m->lapcam_jac_tw[lapcam_G_row[k]] += m->lapcam_jac_G[k] * s;\n"
        "  }\n"
        "  for (k = 0; k < LAPCAM_N_W; ++k)\n"
        "    if (m->lapcam_jac_tw[k] != 0) lapcam_jac_column(m, N_X + N_U + k, "
        "m->lapcam_jac_tw[k]);\n"
        "  return 0;\n"
        "}\n")
    text = text[:start] + helper + text[start:]
    start = _function_start(text, "int evaluate_forward(casadi_fmi_memory* m) {")
    old = (f"  mem = fwd1_{name}_checkout();\n"
           f"  flag = fwd1_{name}(m->arg, m->res, m->iw, m->w, mem);\n"
           f"  fwd1_{name}_release(mem);\n")
    new = ("  flag = lapcam_jac_forward(m);\n"
           "  if (flag < 0) {  /* parameter seeds: the generated forward code */\n"
           f"    mem = fwd1_{name}_checkout();\n"
           f"    flag = fwd1_{name}(m->arg, m->res, m->iw, m->w, mem);\n"
           f"    fwd1_{name}_release(mem);\n"
           "  }\n")
    return _replace_once(text, old, new, "evaluate_forward", start)


def add_source(build_description: str, name: str) -> str:
    """buildDescription.xml listing the Jacobian's source beside the generated ones."""
    root = ET.fromstring(build_description)
    files = root.find("BuildConfiguration/SourceFileSet")
    if files is None:
        raise FmuExportError("buildDescription.xml has no BuildConfiguration/SourceFileSet")
    ET.SubElement(files, "SourceFile", {"name": source_name(name)})
    ET.indent(root, space="    ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
