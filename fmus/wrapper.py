"""Patches of the FMI wrapper C file (``<name>_wrap.c``) that CasADi 3.8.2 generates.

Each patch is a textual replacement of a known fragment of the generated code; a fragment that is
not found exactly once is an :class:`FmuExportError` (the generator changed: review the patches).
What they add to the generated wrapper:

* logging: the importer's ``fmi3LogMessageCallback`` and instance environment are kept (the
  generated code discards them) and every error status comes with a log message (category
  ``logStatusError``); the instance name is copied, not borrowed;
* value checks in ``fmi3SetFloat64`` (and so ``fmi3SetContinuousStates``): an unknown value
  reference, a non-finite value, or an input or parameter outside its declared [min, max] is
  refused with ``fmi3Error`` and a message, before anything is stored; ``fmi3GetFloat64`` refuses
  unknown value references instead of reading outside its arrays;
* the independent variable ``time``: CasADi lists it with value reference 4294967295 (outside
  every table) but keeps slot 0 of its variable table for it, unused; the model description
  gives it value reference 0 (:func:`model_description.number_time_variable`),
  ``fmi3GetFloat64`` serves it from the instance's time, ``fmi3SetFloat64`` refuses it (FMI 3.0
  sets the independent variable with ``fmi3SetTime`` only) and ``fmi3Reset`` sets the time to 0
  (the generated code leaves it uninitialised until ``fmi3EnterInitializationMode``);
* a state or output outside its declared [min, max] after a model evaluation is logged with
  status ``fmi3Warning`` and category ``logStatusWarning`` (each variable once each time it
  leaves its range, at most :data:`MAX_RANGE_MESSAGES` messages per evaluation), and that
  ``fmi3GetFloat64`` returns ``fmi3Warning``. A warning, not an error: an importer's solver may
  evaluate trial states outside the range and reject the step itself;
* after each model evaluation, a non-finite state derivative or output is ``fmi3Error`` with a
  message naming the variable and the time;
* defect (e): ``fmi3GetNominalsOfContinuousStates`` returns the states' nominals (the generated
  code returns 1 for every state);
* defect (f): ``fmi3GetEventIndicators`` returns ``fmi3OK`` when there are no event indicators
  (the generated code returns ``fmi3Fatal``, which stops FMPy's Euler solver);
* ``fmi3InstantiateModelExchange`` checks the instantiation token;
* defect (g): ``fmi3GetDirectionalDerivative`` and ``fmi3GetAdjointDerivative`` clear the whole
  derivative buffer after each call. The generated code writes the sensitivities of *every*
  derivative and output (forward) or of every state, input and parameter (adjoint) into that
  buffer and clears only the requested ones; the next call of the other kind reads the rest
  as seeds, so a forward call with a subset of unknowns followed by an adjoint call (or the
  reverse) returned wrong derivatives.
"""

from __future__ import annotations

import math
import re

from lapcam.models.errors import FmuExportError


#: Range messages logged by one model evaluation at most (an unstable explicit step sends every
#: state of the 1088-state Tissue out of range at once); the rest are counted in one message.
MAX_RANGE_MESSAGES = 10


def _c_double(value: float) -> str:
    if math.isnan(value):
        return "NAN"
    if math.isinf(value):
        return "HUGE_VAL" if value > 0 else "-HUGE_VAL"
    return repr(float(value))


def _c_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _replace_once(text: str, old: str, new: str, what: str, start: int = 0) -> str:
    count = text.count(old, start)
    if count < 1 or (start == 0 and count != 1):
        raise FmuExportError(f"patching the generated FMI wrapper ({what}): expected the fragment "
                             f"{old.strip()[:60]!r} once, found it {count} times")
    i = text.index(old, start)
    return text[:i] + new + text[i + len(old):]


def _function_start(text: str, signature: str) -> int:
    i = text.find(signature)
    if i < 0:
        raise FmuExportError(f"patching the generated FMI wrapper: {signature!r} not found")
    return i


def _int_array(text: str, name: str) -> list[int]:
    match = re.search(r"fmi3ValueReference " + re.escape(name) + r"\[[A-Z_]+\] = \{([0-9, ]*)\};",
                      text)
    if match is None:
        raise FmuExportError(f"patching the generated FMI wrapper: array {name} not found")
    return [int(s) for s in match.group(1).replace(" ", "").split(",") if s]


_HELPERS = r"""
/* ---- lapcam.fmus.wrapper: logging and value checks ---------------------------------------- */
#include <stdarg.h>
static void lapcam_log(casadi_fmi_memory* m, fmi3Status status, const char* category,
                       const char* format, ...) {
  char message[1024];
  va_list args;
  if (!m || !m->log_message) return;
  va_start(args, format);
  vsnprintf(message, sizeof(message), format, args);
  va_end(args);
  m->log_message(m->instance_environment, status, category, message);
}
static int lapcam_check_set(casadi_fmi_memory* m, const fmi3ValueReference vrs[], size_t n_vr,
                            const fmi3Float64 values[], size_t n_values) {
  size_t i, j, k = 0;
  fmi3ValueReference vr;
  double value;
  for (i = 0; i < n_vr; ++i) {
    vr = vrs[i];
    if (vr >= N_VAR) {
      lapcam_log(m, fmi3Error, "logStatusError", "fmi3SetFloat64: unknown value reference %u",
                 (unsigned)vr);
      return 1;
    }
    if (vr == LAPCAM_VR_TIME) {
      lapcam_log(m, fmi3Error, "logStatusError", "fmi3SetFloat64: time is the independent "
                 "variable (value reference %u); set it with fmi3SetTime", (unsigned)vr);
      return 1;
    }
    for (j = var_offset[vr]; j < var_offset[vr + 1]; ++j, ++k) {
      if (k >= n_values) {
        lapcam_log(m, fmi3Error, "logStatusError", "fmi3SetFloat64: %u values for %u variables",
                   (unsigned)n_values, (unsigned)n_vr);
        return 1;
      }
      value = values[k];
      if (!isfinite(value)) {
        lapcam_log(m, fmi3Error, "logStatusError", "%s: value %g is not finite",
                   lapcam_name[vr], value);
        return 1;
      }
      if (lapcam_checked[vr] && (value < lapcam_min[vr] || value > lapcam_max[vr])) {
        lapcam_log(m, fmi3Error, "logStatusError",
                   "%s = %.17g %s is outside its declared range [%.17g, %.17g]; value refused",
                   lapcam_name[vr], value, lapcam_unit[vr], lapcam_min[vr], lapcam_max[vr]);
        return 1;
      }
    }
  }
  return 0;
}
static int lapcam_check_results(casadi_fmi_memory* m, int flag) {
  size_t i;
  if (flag) {
    lapcam_log(m, fmi3Error, "logStatusError",
               "evaluation of the model equations failed (flag %d) at t = %.17g", flag, m->t);
    return flag;
  }
  for (i = 0; i < N_X; ++i) if (!isfinite(m->xdot[i])) {
    lapcam_log(m, fmi3Error, "logStatusError", "der(%s) = %g is not finite at t = %.17g",
               lapcam_name[x_vr[i]], m->xdot[i], m->t);
    return 1;
  }
  for (i = 0; i < N_Y; ++i) if (!isfinite(m->y[i])) {
    lapcam_log(m, fmi3Error, "logStatusError", "%s = %g is not finite at t = %.17g",
               lapcam_name[y_vr[i]], m->y[i], m->t);
    return 1;
  }
  return 0;
}
/* one state or output against its declared range: a message when it leaves the range */
static void lapcam_check_range(casadi_fmi_memory* m, fmi3ValueReference vr, double value,
                               int* n_logged) {
  int outside = value < lapcam_min[vr] || value > lapcam_max[vr];
  if (outside && !m->out_of_range[vr]) {
    ++*n_logged;
    if (*n_logged <= LAPCAM_MAX_RANGE_MESSAGES)
      lapcam_log(m, fmi3Warning, "logStatusWarning",
                 "%s = %.17g %s is outside its declared range [%.17g, %.17g] at t = %.17g",
                 lapcam_name[vr], value, lapcam_unit[vr], lapcam_min[vr], lapcam_max[vr], m->t);
  }
  m->out_of_range[vr] = (char)outside;
}
static void lapcam_check_ranges(casadi_fmi_memory* m) {
  size_t i;
  int n_logged = 0;
  for (i = 0; i < N_X; ++i) lapcam_check_range(m, x_vr[i], m->x[i], &n_logged);
  for (i = 0; i < N_Y; ++i) lapcam_check_range(m, y_vr[i], m->y[i], &n_logged);
  if (n_logged > LAPCAM_MAX_RANGE_MESSAGES)
    lapcam_log(m, fmi3Warning, "logStatusWarning",
               "%d more states or outputs left their declared ranges at t = %.17g",
               n_logged - LAPCAM_MAX_RANGE_MESSAGES, m->t);
  if (n_logged) m->range_warning = 1;
}
/* ------------------------------------------------------------------------------------------ */
"""


def _tables(variables: dict[int, dict], n_var: int, x_vr: list[int], time_vr: int,
            token: str) -> str:
    """The C tables the patches read: names, units, declared ranges and which values are
    checked, by value reference; the states' nominals; the token; the time's reference."""
    def row(key, default, conv):
        return ", ".join(conv(variables[vr][key]) if vr in variables else default
                         for vr in range(n_var))
    checked = ", ".join("1" if vr in variables and variables[vr]["causality"] in ("input", "parameter")
                        else "0" for vr in range(n_var))
    nominals = ", ".join(_c_double(variables[vr]["nominal"]) for vr in x_vr) or "1.0"
    names = row("name", _c_string("(internal)"), _c_string)
    units = row("unit", _c_string(""), _c_string)
    return (
        "\n/* lapcam: names, units and declared ranges by value reference; state nominals */\n"
        f"static const char* lapcam_name[N_VAR] = {{{names}}};\n"
        f"static const char* lapcam_unit[N_VAR] = {{{units}}};\n"
        f"static const int lapcam_checked[N_VAR] = {{{checked}}};\n"
        f"static const double lapcam_min[N_VAR] = {{{row('min', '-HUGE_VAL', _c_double)}}};\n"
        f"static const double lapcam_max[N_VAR] = {{{row('max', 'HUGE_VAL', _c_double)}}};\n"
        f"static const double lapcam_x_nominal[N_X + 1] = {{{nominals}{', 1.0' if x_vr else ''}}};\n"
        f"static const char* lapcam_token = {_c_string(token)};\n"
        f"#define LAPCAM_VR_TIME {time_vr}\n"
        f"#define LAPCAM_MAX_RANGE_MESSAGES {MAX_RANGE_MESSAGES}\n")


def patch_wrapper(text: str, name: str, variables: dict[int, dict], token: str) -> str:
    """The patched wrapper source. ``variables`` is :func:`model_description.variable_table`
    of the repaired modelDescription.xml (value reference -> name, causality, min, max, nominal,
    unit); ``token`` its instantiationToken."""
    n_var = int(re.search(r"#define N_VAR ([0-9]+)", text).group(1))
    x_vr = _int_array(text, "x_vr")
    time_vr = _time_reference(text, variables)

    # headers
    text = _replace_once(text, "#include <fmi3Functions.h>\n",
                         "#include <fmi3Functions.h>\n#include <math.h>\n#include <stdio.h>\n"
                         "#include <stdlib.h>\n#include <string.h>\n", "headers")

    # tables indexed by value reference, after the value-reference arrays
    tables = _tables(variables, n_var, x_vr, time_vr, token)
    match = re.search(r"fmi3ValueReference zero_vr\[N_ZERO\] = \{[0-9, ]*\};\n", text)
    if match is None:
        raise FmuExportError("patching the generated FMI wrapper: zero_vr not found")
    text = text[:match.end()] + tables + text[match.end():]

    # memory: callback, environment, a copy of the instance name
    text = _replace_once(text, "  const char* instance_name;\n",
                         "  const char* instance_name;\n  char instance_name_copy[256];\n"
                         "  fmi3LogMessageCallback log_message;\n"
                         "  fmi3InstanceEnvironment instance_environment;\n"
                         "  char out_of_range[N_VAR];\n  int range_warning;\n", "memory")
    text = _replace_once(text, "} casadi_fmi_memory;\n", "} casadi_fmi_memory;\n" + _HELPERS,
                         "helpers")

    # instantiation: token check, keep the callback
    text = _replace_once(
        text, "  // Allocate memory structure\n  m = (casadi_fmi_memory*)malloc",
        "  if (!instantiationToken || strcmp(instantiationToken, lapcam_token) != 0) {\n"
        "    if (logMessage) logMessage(instanceEnvironment, fmi3Error, \"logStatusError\",\n"
        "        \"fmi3InstantiateModelExchange: wrong instantiationToken (not this FMU's)\");\n"
        "    return 0;\n  }\n"
        "  // Allocate memory structure\n  m = (casadi_fmi_memory*)malloc", "instantiate")
    text = _replace_once(
        text, "    m->instance_name = instanceName;\n",
        "    strncpy(m->instance_name_copy, instanceName ? instanceName : \"\",\n"
        "            sizeof(m->instance_name_copy) - 1);\n"
        "    m->instance_name_copy[sizeof(m->instance_name_copy) - 1] = '\\0';\n"
        "    m->instance_name = m->instance_name_copy;\n"
        "    m->log_message = logMessage;\n"
        "    m->instance_environment = instanceEnvironment;\n", "instance name")

    # reset: the time (read as the variable time) and the range flags
    text = _replace_once(
        text, "  for (i = 0; i < SZ_MEM; ++i) m->v[i] = start[i];\n",
        "  for (i = 0; i < SZ_MEM; ++i) m->v[i] = start[i];\n"
        "  // lapcam: the time is readable before fmi3EnterInitializationMode sets it\n"
        "  m->t = 0;\n  memset(m->out_of_range, 0, sizeof(m->out_of_range));\n"
        "  m->range_warning = 0;\n", "reset")

    # fmi3SetFloat64: check everything before storing anything
    start = _function_start(text, "FMI3_Export fmi3Status fmi3SetFloat64(")
    text = _replace_once(
        text, "  // Not evaluated\n  m->up_to_date = 0;\n",
        "  // lapcam: refuse unknown references, non-finite values, inputs/parameters out of range\n"
        "  if (lapcam_check_set(m, valueReferences, nValueReferences, values, nValues))\n"
        "    return fmi3Error;\n"
        "  // Not evaluated\n  m->up_to_date = 0;\n", "fmi3SetFloat64", start)

    # fmi3GetFloat64: unknown value references
    start = _function_start(text, "FMI3_Export fmi3Status fmi3GetFloat64(")
    text = _replace_once(
        text, "    vr = valueReferences[i];\n",
        "    vr = valueReferences[i];\n"
        "    if (vr >= N_VAR) {\n"
        "      lapcam_log(m, fmi3Error, \"logStatusError\",\n"
        "                 \"fmi3GetFloat64: unknown value reference %u\", (unsigned)vr);\n"
        "      return fmi3Error;\n    }\n"
        "    if (vr == LAPCAM_VR_TIME) m->v[var_offset[vr]] = m->t;\n", "fmi3GetFloat64", start)
    text = _replace_once(
        text, "  // Successful return\n  return fmi3OK;\n",
        "  // lapcam: a warning when the evaluation for this call logged a range message\n"
        "  if (m->range_warning) {\n    m->range_warning = 0;\n    return fmi3Warning;\n  }\n"
        "  return fmi3OK;\n", "fmi3GetFloat64 status", start)

    # evaluation: log failures and non-finite results
    start = _function_start(text, "int evaluate(casadi_fmi_memory* m) {")
    text = _replace_once(text, f"  {name}_release(mem);\n",
                         f"  {name}_release(mem);\n  flag = lapcam_check_results(m, flag);\n"
                         f"  if (!flag) lapcam_check_ranges(m);\n",
                         "evaluate", start)

    # defect (e): nominals
    text = _replace_once(
        text, "  // Not implemented: Assume 1 for now\n  size_t i;\n"
              "  for (i = 0; i < nContinuousStates; ++i) nominals[i] = 1;\n",
        "  // lapcam: the states' nominal attributes (1 where none is declared)\n  size_t i;\n"
        "  (void)instance;\n"
        "  for (i = 0; i < nContinuousStates; ++i) nominals[i] = i < N_X ? lapcam_x_nominal[i] : 1;\n",
        "nominals")

    # defect (f): no event indicators is not an error
    text = _replace_once(text, "#else\n  // No zero crossings\n  return fmi3Fatal;\n#endif\n",
                         "#else\n  // lapcam: no event indicators, nothing to do\n"
                         "  (void)instance;\n  (void)eventIndicators;\n  (void)nEventIndicators;\n"
                         "  return fmi3OK;\n#endif\n", "event indicators")

    # defect (g): stale sensitivities in the derivative buffer (module docstring)
    for api in ("fmi3GetDirectionalDerivative", "fmi3GetAdjointDerivative"):
        start = _function_start(text, f"fmi3Status {api}(")
        text = _replace_once(text, "  // Clear derivative seeds\n",
                             "  // lapcam: every sensitivity the evaluation left, not only the "
                             "requested ones\n  memset(m->d, 0, sizeof(m->d));\n"
                             "  // Clear derivative seeds\n", api, start)
    return text


def _time_reference(text: str, variables: dict[int, dict]) -> int:
    """The value reference of the independent variable in the repaired description, checked
    against the generated tables: a one-element slot that no state, input, parameter, output
    or derivative uses."""
    independent = [vr for vr, v in variables.items() if v["causality"] == "independent"]
    if len(independent) != 1:
        raise FmuExportError(f"patching the generated FMI wrapper: expected one independent "
                             f"variable, found value references {independent}")
    vr = independent[0]
    offsets = re.search(r"const size_t var_offset\[N_VAR \+ 1\] = \{([0-9, ]*)\};", text)
    if offsets is None:
        raise FmuExportError("patching the generated FMI wrapper: var_offset not found")
    offset = [int(s) for s in offsets.group(1).replace(" ", "").split(",") if s]
    used = set()
    for array in ("x_vr", "u_vr", "p_vr", "y_vr", "xdot_vr"):
        used.update(_int_array(text, array))
    if not 0 <= vr < len(offset) - 1 or offset[vr + 1] - offset[vr] != 1 or vr in used:
        raise FmuExportError(f"patching the generated FMI wrapper: value reference {vr} of "
                             f"time is not a free one-element slot of the generated table")
    return vr


def _adjoint_section(model_c: str, name: str) -> tuple[int, int]:
    """(begin, end) of the adjoint code (``adj1_<name>`` and its helpers) in ``<name>.c``: from
    the end of the fwd1_<name> API to the closing extern "C"."""
    anchor = model_c.find(f"CASADI_SYMBOL_EXPORT int fwd1_{name}_work_bytes(")
    begin = model_c.find("\n}\n", anchor) + 3 if anchor >= 0 else -1
    end = model_c.rfind('\n#ifdef __cplusplus\n} /* extern "C" */')
    if anchor < 0 or end < begin:
        raise FmuExportError(f"locating the adjoint in {name}.c: generated layout not recognised")
    removed, kept = model_c[begin:end], model_c[:begin] + model_c[end:]
    kept_code = "\n".join(line for line in kept.splitlines() if not line.startswith("#define "))
    defined = set(re.findall(r"static int (casadi_f[0-9]+)\(", removed))
    if (f"adj1_{name}(" not in removed or f"fwd1_{name}" in removed or f"adj1_{name}" in kept
            or any(re.search(rf"\b{f}\b", kept_code) for f in defined)):
        raise FmuExportError(f"locating the adjoint in {name}.c: adjoint code is not a "
                             f"separate section of the generated file")
    return begin, end


def adjoint_unoptimised(model_c: str, name: str) -> tuple[str, int]:
    """``<name>.c`` with its adjoint section compiled without optimisation, and the size of
    that section in bytes (GCC's
    ``optimize`` pragma; clang ignores it and optimises everything): the adjoint is about as
    large as the model and its forward derivatives together, and gcc's optimisation time
    grows faster than linearly with such straight-line code (PlantTissue: 36 s at -O1 for
    everything, 15 s with the adjoint at -O0, 8 s without it). The adjoint is used for a few
    rows of the master's Jacobian (dense output rows: one call per row instead of one forward
    call per state), so its speed matters little."""
    begin, end = _adjoint_section(model_c, name)
    return (model_c[:begin] + "\n#pragma GCC push_options\n#pragma GCC optimize (\"O0\")\n"
            + model_c[begin:end] + "\n#pragma GCC pop_options\n" + model_c[end:],
            len(model_c[begin:end].encode()))


def strip_adjoint(model_c: str, wrapper_c: str, name: str) -> tuple[str, str]:
    """Drop the adjoint derivative code (``adj1_<name>``) from the generated sources.

    CasADi writes forward and adjoint directional derivatives of the model equations; for the
    method-of-lines tissue bed (about 1000 states) the adjoint alone is about 170 000 lines of C
    that gcc needs minutes and gigabytes to compile. The FMU then declares
    ``providesAdjointDerivatives="false"`` and ``fmi3GetAdjointDerivative`` returns ``fmi3Error``
    with a log message; forward directional derivatives are kept.
    """
    begin, end = _adjoint_section(model_c, name)
    model_c = model_c[:begin] + "\n/* lapcam.fmus.wrapper: adjoint derivatives removed */\n" + model_c[end:]
    start = _function_start(wrapper_c, "int evaluate_adjoint(casadi_fmi_memory* m) {")
    stop = wrapper_c.index("\n}\n", start) + 3
    wrapper_c = (wrapper_c[:start] +
                 "int evaluate_adjoint(casadi_fmi_memory* m) {\n"
                 "  // lapcam: adjoint derivatives are not part of this FMU\n"
                 "  lapcam_log(m, fmi3Error, \"logStatusError\", \"fmi3GetAdjointDerivative: this \"\n"
                 "             \"FMU provides no adjoint derivatives (providesAdjointDerivatives=false)\");\n"
                 "  return 1;\n}\n" + wrapper_c[stop:])
    if f"adj1_{name}" in wrapper_c:
        raise FmuExportError(f"stripping the adjoint: {name}_wrap.c still calls adj1_{name}")
    return model_c, wrapper_c
