"""System and experiment files (YAML) for the co-simulation master, and the functions of
time they give external inputs.

Format (every key but ``fmus`` optional; paths relative to the file)::

    format: 1                  # the file format's version (absent: 1)
    fmus:                      # instance name -> FMU
      plant: ../../fmus/Plant.fmu
    initial_states_from: ../../fmus/Plant.fmu   # start the states at another FMU's start values
                                                # (states of the same name), e.g. the Plant's rest
    start_values:              # FMU variable -> value (parameters, input starts, states)
      plant.H: 0.030
    inputs:                    # external signals: functions of time [s]
      plant.x_s: {ramp: {start_s: 0.2, slope_per_s: 0.01, initial: 0.0}}
      plant.H: 0.026                               # a constant
      stator.D: {step: {time_s: 0.1, before: 0.010, after: 0.012}}
      plant.psi_s: {table: {time_s: [0, 1, 2], value: [0, 0.5, 0.5]}}   # linear interpolation
    connections:               # [source, FMU input]; source: a signal or a linear combination
      - [controller.D, plant.D]
      - [stator.H + stator.D + 0.016 - capsule.delta, magnet.h]
    blocks:                    # discrete blocks: a registered type plus keyword parameters
      - type: proportional_force_controller     # (docs/block_types.md)
        name: controller
        sample_time_s: 0.01
        force_input: plant.F_c
    run:                       # defaults of lapcam.pipeline.cosim.run
      stop_time_s: 10.0
      output_interval_s: 0.01
      rtol: 1.0e-6
    record: [plant.F_c, controller.D]   # the signals to record (default: the connected
                                        # signals, and with `lapcam cosim` every FMU output)

An *experiment* file names a system file (``system: ../systems/plant.yaml``) and adds or
overrides any of the keys above (mappings merged, lists appended). A system file may also be
an SSP 1.0 ``.ssp`` archive or ``.ssd`` file (:mod:`lapcam.pipeline.cosim.ssp`).
"""

from __future__ import annotations

import copy
import importlib
import logging
import math
from pathlib import Path

import numpy as np
from lapcam.models.errors import DataError, LapcamError, close_matches, unknown_name
from lapcam.pipeline.cosim import ssp
from lapcam.pipeline.cosim.block_types import (
    ALLOW_OPTION,
    BLOCK_TYPES,
    FORMAT_VERSION,
    resolve_type,
    snake_case,
    types_text,
)
from lapcam.pipeline.files import read_yaml

log = logging.getLogger(__name__)

KEYS = {"format", "fmus", "initial_states_from", "start_values", "inputs", "connections",
        "blocks", "run", "system", "description", "record"}
RUN_KEYS = {"stop_time_s", "output_interval_s", "rtol"}


def _read(path: Path) -> dict:
    if path.suffix.lower() in ssp.SUFFIXES:
        document = ssp.read_document(path)
        if document.get("blocks"):
            document["blocks"] = check_registered_blocks(
                document["blocks"], str(path), f"an SSP archive's annotation {ssp.ANNOTATION_TYPE}")
        return document
    data = read_yaml(path, "system file")
    if not isinstance(data, dict):
        raise DataError("a system file must be a mapping with at least 'fmus'", file=str(path))
    unknown = set(data) - KEYS
    if unknown:
        raise DataError(f"unknown keys {sorted(unknown)}; expected some of {sorted(KEYS)}",
                        file=str(path))
    check_format(data.pop("format", FORMAT_VERSION), str(path))
    if isinstance(data.get("blocks"), list):
        data["blocks"] = canonical_blocks(data["blocks"], str(path))
    return data


def check_format(version, file: str) -> None:
    """A file's ``format:`` is a version this package reads (:data:`FORMAT_VERSION`)."""
    if isinstance(version, bool) or version != FORMAT_VERSION:
        raise DataError(f"format: {version!r} is not a file format this lapcam reads (it reads "
                        f"'format: {FORMAT_VERSION}'; a newer lapcam may read this file)",
                        file=file)


#: The notices given in this process (each once: a file is read once per run it serves).
_NOTICES: set[str] = set()


def _notice(text: str) -> None:
    if text not in _NOTICES:
        _NOTICES.add(text)
        log.warning(text)


def canonical_block(spec, where: str) -> dict:
    """A ``blocks:`` entry with its type under ``type:`` as the registered name
    (:func:`~lapcam.pipeline.cosim.block_types.resolve_type`): another spelling of a
    registered type (its class name, a ``lapcam`` import path, the ``class:`` key) is read as
    that type with a one-line notice naming the line to write. A name that is no registered
    type stays as written (:func:`block_class` judges it)."""
    if not isinstance(spec, dict) or not ({"type", "class"} & set(spec)):
        raise DataError(f"{where}: a block needs 'type: <block type>' (one of {types_text()}) "
                        f"and its parameters")
    if "type" in spec and "class" in spec:
        raise DataError(f"{block_where(spec, where)}: give the block's type once, as "
                        f"'type: ...', not both 'type:' and 'class:'")
    key = "type" if "type" in spec else "class"
    target = spec[key]
    if not isinstance(target, str) or not target.strip():
        raise DataError(f"{block_where(spec, where)}: type must name a registered block type "
                        f"({types_text()}), got {target!r}")
    name, other_spelling = resolve_type(target.strip())
    written = name or target.strip()
    if other_spelling or key == "class":
        _notice(f"{block_where(spec, where)}: '{key}: {target.strip()}' is read as "
                f"'type: {written}'; write that (docs/block_types.md)")
    return {"type": written, **{k: v for k, v in spec.items() if k not in ("type", "class")}}


def canonical_blocks(blocks: list, file: str) -> list:
    """:func:`canonical_block` of every entry of a file's ``blocks:`` list."""
    return [canonical_block(spec, f"{file}: blocks[{i}]") for i, spec in enumerate(blocks)]


def merge_documents(base: dict, over: dict) -> dict:
    """``over`` laid on ``base`` (neither changed): mappings merged key by key, lists appended,
    anything else replaced. How a file's ``system:`` base and a cohort's overrides combine."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = {**out[key], **copy.deepcopy(value)}
        elif isinstance(value, list) and isinstance(out.get(key), list):
            out[key] = out[key] + copy.deepcopy(value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def merged_document(path: str | Path) -> dict:
    """A system or experiment file with its ``system:`` chain merged in (:func:`merge_documents`)
    and its FMU paths made absolute."""
    return _merged(Path(path).resolve())[0]


def _merged(path: Path, seen=()) -> tuple[dict, Path]:
    data = _read(path)
    check_document_shapes(data, str(path))
    for key in ("fmus", "initial_states_from"):  # paths relative to the file that names them
        if key == "fmus" and isinstance(data.get("fmus"), dict):
            data["fmus"] = {k: str((path.parent / v).resolve()) for k, v in data["fmus"].items()}
        elif key == "initial_states_from" and data.get(key):
            data[key] = str((path.parent / data[key]).resolve())
    if "system" not in data:
        return data, path
    base_path = (path.parent / data.pop("system")).resolve()
    if base_path in seen:
        raise DataError(f"system files include each other: {base_path}", file=str(path))
    if not base_path.is_file():
        raise DataError(f"system: {base_path} not found", file=str(path))
    base, _ = _merged(base_path, seen + (base_path,))
    return merge_documents(base, data), path


class TimeFunction:
    """``f(t)`` with the times of its kinks and jumps (``breakpoints_s``): the master restarts
    its solver there, as at a block's sample instant. ``piecewise_constant``: constant between
    breakpoints (a step, a constant), so the master sets it once per integration interval."""

    def __init__(self, fn, breakpoints_s=(), text="", piecewise_constant=False):
        self.fn, self.breakpoints_s, self.text = fn, tuple(breakpoints_s), text
        self.piecewise_constant = bool(piecewise_constant)

    def __call__(self, t):
        return self.fn(t)

    def __repr__(self):
        return f"TimeFunction({self.text})"


def _finite(value, where: str, name: str) -> float:
    """``value`` as a float; NaN or infinity (YAML's .nan, .inf), which a comparison with
    time would silently resolve (a step at NaN never comes), is a :class:`DataError`."""
    number = float(value)
    if not math.isfinite(number):
        raise DataError(f"{where}: {name} must be a finite number, got {value!r}")
    return number


def time_function(spec, where: str):
    """A function of time from a YAML value: number, {step}, {ramp}, {table}."""
    if isinstance(spec, (int, float)) and not isinstance(spec, bool):
        value = _finite(spec, where, "the value")
        return TimeFunction(lambda t: value, (), str(spec), piecewise_constant=True)
    if isinstance(spec, dict) and len(spec) == 1:
        (kind, p), = spec.items()
        p = p or {}
        if not isinstance(p, dict):
            raise DataError(f"{where}: {kind} takes a mapping of parameters, got {p!r}")
        check_time_function_keys(kind, p, where)
        try:
            if kind == "step":
                t_s, before, after = (_finite(p[k], where, f"step.{k}")
                                      for k in ("time_s", "before", "after"))
                return TimeFunction(lambda t: before if t < t_s else after, (t_s,), str(spec),
                                    piecewise_constant=True)
            if kind == "ramp":
                start = _finite(p.get("start_s", 0.0), where, "ramp.start_s")
                slope = _finite(p["slope_per_s"], where, "ramp.slope_per_s")
                initial = _finite(p.get("initial", 0.0), where, "ramp.initial")
                stop = float(p.get("stop_s", math.inf))
                if math.isnan(stop) or stop == -math.inf:
                    raise DataError(f"{where}: ramp.stop_s must be a number of seconds (or "
                                    f".inf: no stop), got {p['stop_s']!r}")
                return TimeFunction(
                    lambda t: initial + slope * (min(max(t, start), stop) - start),
                    (start,) + ((stop,) if math.isfinite(stop) else ()), str(spec))
            if kind == "table":
                ts = np.asarray(p["time_s"], dtype=float)
                vs = np.asarray(p["value"], dtype=float)
                if not (np.all(np.isfinite(ts)) and np.all(np.isfinite(vs))):
                    bad = next(f"{k}[{i}] = {float(x)!r}" for k, a in (("time_s", ts), ("value", vs))
                               for i, x in enumerate(np.ravel(a)) if not math.isfinite(x))
                    raise DataError(f"{where}: table.{bad}: expected finite numbers")
                if ts.ndim != 1 or ts.shape != vs.shape or len(ts) < 1 or np.any(np.diff(ts) <= 0):
                    raise ValueError("time_s and value must be equally long lists, time_s "
                                     "increasing")
                return TimeFunction(lambda t: float(np.interp(t, ts, vs)), tuple(ts), str(spec))
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{where}: bad {kind} parameters {p!r} ({exc})") from None
    raise DataError(f"{where}: expected a number or one of {{step: {{time_s, before, after}}}}, "
                    f"{{ramp: {{slope_per_s, start_s, initial, stop_s}}}}, "
                    f"{{table: {{time_s, value}}}}; got {spec!r}")


def block_class(target, where: str, allow_python_blocks: bool = False):
    """The class a block's ``type:`` names: a registered type of
    :data:`~lapcam.pipeline.cosim.block_types.BLOCK_TYPES` (only the table's own import
    paths are imported); another import path only with ``allow_python_blocks`` (the user's
    explicit ``--allow-python-blocks``). Anything else is a :class:`DataError` naming
    ``where`` and the registered types, raised before anything is imported."""
    if not isinstance(target, str) or not target.strip():
        raise DataError(f"{where}: type must name a registered block type ({types_text()}), "
                        f"got {target!r}")
    target = target.strip()
    name, _ = resolve_type(target)
    if name is not None:
        module_name, _, cls_name = BLOCK_TYPES[name].partition(":")
        return getattr(importlib.import_module(module_name), cls_name)
    if not allow_python_blocks:
        if ":" in target or "." in target:
            raise DataError(f"{where}: type {target!r} is not a registered block type (a file "
                            f"imports no Python code); use one of {types_text()}, or for a "
                            f"Python block class of your own give {ALLOW_OPTION} to lapcam "
                            f"cosim or lapcam closed-loop")
        close = close_matches(snake_case(target), BLOCK_TYPES)   # ForceSensr: force_sensor
        raise DataError(f"{where}: unknown block type {target!r}"
                        f"{f'; close matches: {close}' if close else ''}; the registered "
                        f"types are {types_text()} (docs/block_types.md)")
    module_name, sep, cls_name = target.partition(":")   # the user's own class, opted in
    if not (sep and module_name and cls_name):
        raise DataError(f"{where}: type {target!r}: expected a registered block type or, with "
                        f"{ALLOW_OPTION}, a Python class as 'module:Class'")
    try:
        return getattr(importlib.import_module(module_name), cls_name)
    except (ImportError, AttributeError) as exc:
        raise DataError(f"{where}: cannot import block class {target!r} ({exc})") from None


def block_where(spec, where: str) -> str:
    """``where`` with the block's name, when it has one (``<file>: blocks[1] 'loop'``)."""
    name = spec.get("name") if isinstance(spec, dict) else None
    return f"{where} {name!r}" if isinstance(name, str) and name else where


def spec_class(spec: dict, where: str, allow_python_blocks: bool = False):
    """The class of a ``blocks:`` entry (:func:`block_class`), after checking the entry's
    shape (:func:`canonical_block`)."""
    spec = canonical_block(spec, where)
    return block_class(spec["type"], block_where(spec, where), allow_python_blocks)


#: What each annotated kind of a block argument is, in messages.
_KIND_TEXT = {"float": "a finite number", "int": "a whole number", "bool": "true or false",
              "str": "text", "dict": "a mapping", "list": "a list", "None": "null"}

#: Mapping arguments of a registered type that are another registered type's arguments.
NESTED_BLOCK_ARGUMENTS = {("force_control_loop", "hall"): "hall_sensor",
                          ("force_control_loop", "controller"): "force_controller",
                          ("force_control_loop", "arm"): "arm",
                          ("force_control_loop", "plan"): "motion_plan",
                          ("proportional_force_controller", "arm"): "arm"}


def argument_kinds(cls, key: str) -> set[str] | None:
    """The kinds of value (:data:`_KIND_TEXT`) the block class ``cls`` takes for ``key``, from
    its signature: the annotation's alternatives (``float | None``: a number or null), else
    the default's type (a tuple: a list). None when the signature does not say (an unknown
    key, or a kind no file can write): the class's own checks then decide."""
    import inspect
    param = inspect.signature(cls).parameters.get(key)
    if param is None:
        return None
    annotation = param.annotation
    if isinstance(annotation, str):
        kinds = {alt.strip().split("[")[0] for alt in annotation.split("|")}
    elif param.default is not inspect.Parameter.empty and isinstance(param.default, (tuple, list)):
        kinds = {"list", "None"}
    else:
        return None
    kinds = {"list" if k == "tuple" else k for k in kinds}
    return kinds if kinds <= set(_KIND_TEXT) else None


def _is_kind(value, kinds: set[str]) -> bool:
    if value is None:
        return "None" in kinds
    if isinstance(value, bool):
        return "bool" in kinds
    if isinstance(value, int):
        return bool({"int", "float"} & kinds)
    if isinstance(value, float):
        return math.isfinite(value) and ("float" in kinds or
                                         ("int" in kinds and value.is_integer()))
    return {str: "str", dict: "dict", list: "list"}.get(type(value)) in kinds


def check_block_arguments(type_name: str, cls, kwargs: dict, where: str) -> None:
    """Each of a registered block's arguments from a file is of a kind its class takes
    (:func:`argument_kinds`): a name that is text, a seed that is a whole number, a switch
    that is true or false, a number that is finite, a group that is a mapping (whose keys
    are checked against the class it configures). YAML's own types arrive unconverted, so
    ``true`` for a number or ``0.0`` for a list would otherwise be taken in silence."""
    for key, value in kwargs.items():
        kinds = argument_kinds(cls, key)
        if kinds is not None and not _is_kind(value, kinds):
            expected = " or ".join(_KIND_TEXT[k] for k in sorted(kinds, key=list(_KIND_TEXT).index))
            raise DataError(f"{where}: {key} must be {expected}, got {value!r}")
        nested = NESTED_BLOCK_ARGUMENTS.get((type_name, key))
        if nested is not None and isinstance(value, dict):
            check_block_arguments(nested, block_class(nested, where), value, f"{where}: {key}")


def check_sample_time(value, where: str) -> float:
    """A block's ``sample_time_s`` from a file: a finite number of seconds > 0 (YAML writes
    it unquoted, ``0.01`` or ``1.0e-3``; units are in the key's name, not the value)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value) or value <= 0:
        raise DataError(f"{where}: sample_time_s must be a number of seconds > 0, unquoted "
                        f"(e.g. 'sample_time_s: 0.01' for 10 ms), got {value!r}")
    return float(value)


def make_block(spec: dict, where: str, allow_python_blocks: bool = False, cls=None):
    """The block a ``blocks:`` entry describes: its class (:func:`spec_class`, or ``cls``
    when resolved already) called with the entry's other keys."""
    spec = canonical_block(spec, where)
    cls = spec_class(spec, where, allow_python_blocks) if cls is None else cls
    where = block_where(spec, where)
    kwargs = {k: v for k, v in spec.items() if k != "type"}
    if "sample_time_s" in kwargs:       # every block type's, checked before the block sees it
        check_sample_time(kwargs["sample_time_s"], where)
    if spec["type"] in BLOCK_TYPES:
        check_block_arguments(spec["type"], cls, kwargs, where)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError, OverflowError) as exc:   # a missing key, a wrong kind
        raise DataError(f"{where}: {spec['type']}({', '.join(kwargs)}): {exc}") from None
    except LapcamError as exc:      # a bad parameter, or a file the block reads
        raise DataError(f"{where}: {exc}") from None


def check_registered_blocks(blocks, file: str, origin: str) -> list:
    """Every entry of ``blocks`` names a registered type (``origin``, e.g. "an SSP archive",
    says where Python block classes are never taken from); checked before anything is built.
    Returns the entries as :func:`canonical_blocks` gives them."""
    canonical = canonical_blocks(blocks or [], file)
    for i, spec in enumerate(canonical):
        target = spec["type"]
        if target not in BLOCK_TYPES:
            raise DataError(f"{block_where(spec, f'blocks[{i}]')}: type {target!r} is not a "
                            f"registered block type, and {origin} names registered types "
                            f"only (never a Python class); use one of {types_text()}",
                            file=file)
    return canonical


def state_starts(fmu_path: str | Path) -> dict[str, float]:
    """{state name: start value} of an FMU's continuous states."""
    from fmpy import read_model_description
    md = read_model_description(str(fmu_path))
    return {d.variable.derivative.name: float(d.variable.derivative.start or 0.0)
            for d in md.derivatives}


def system_arguments(path: str | Path, allow_python_blocks: bool = False) -> dict:
    """The keyword arguments of :class:`lapcam.pipeline.cosim.System` that a system or
    experiment file describes (``System.from_yaml`` builds the system from them).
    ``allow_python_blocks``: the user's opt-in to blocks named by a Python import path
    (:func:`block_class`)."""
    return document_arguments(merged_document(path), str(path), allow_python_blocks)


def document_arguments(data: dict, file: str, allow_python_blocks: bool = False) -> dict:
    """The keyword arguments of :class:`lapcam.pipeline.cosim.System` of a merged system
    document (:func:`merged_document`, or one built in memory); ``file`` names it in errors.
    Blocks are built from registered types only unless ``allow_python_blocks``."""
    fmus = data.get("fmus")
    if not isinstance(fmus, dict) or not fmus:
        raise DataError("'fmus' must map instance names to .fmu files", file=file)
    start = {}
    initial_states = None
    if data.get("initial_states_from"):
        if not Path(data["initial_states_from"]).is_file():
            raise DataError(f"initial_states_from: FMU {data['initial_states_from']} not found",
                            file=file)
        start.update(state_starts(data["initial_states_from"]))
        initial_states = (str(data["initial_states_from"]), tuple(start))
    sv = data.get("start_values") or {}
    if not isinstance(sv, dict):
        raise DataError("'start_values' must map FMU variables to numbers", file=file)
    for k, v in sv.items():
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise DataError(f"start value of {k!r} must be a number, got {v!r}", file=file)
        start[k] = float(v)
    inputs = {k: time_function(v, f"{file}: inputs.{k}")
              for k, v in (data.get("inputs") or {}).items()}
    conns = []
    for i, c in enumerate(data.get("connections") or []):
        if not (isinstance(c, list) and len(c) == 2 and all(isinstance(s, str) for s in c)):
            raise DataError(f"connections[{i}] must be [source, target], got {c!r}", file=file)
        conns.append((c[0], c[1]))
    specs = canonical_blocks(data.get("blocks") or [], file)
    wheres = [f"{file}: blocks[{i}]" for i in range(len(specs))]
    # every class resolved before any block is built
    classes = [spec_class(b, w, allow_python_blocks) for b, w in zip(specs, wheres)]
    blocks = [make_block(b, w, cls=cls) for b, w, cls in zip(specs, wheres, classes)]
    run = data.get("run") or {}
    unknown = set(run) - RUN_KEYS
    if unknown:
        raise DataError(f"run: unknown keys {sorted(unknown)}; expected {sorted(RUN_KEYS)}",
                        file=file)
    check_run_settings(run, file)
    return dict(fmus=fmus, start_values=start, connections=conns, blocks=blocks,
                inputs=inputs, run_settings=dict(run), source=file,
                record=record_list(data, file), initial_states_from=initial_states)


def record_list(data: dict, file: str) -> list[str] | None:
    """The ``record`` key: a non-empty list of signal names, or None when absent (the names
    are checked against the system's signals when it runs)."""
    record = data.get("record")
    if record is None:
        return None
    if not (isinstance(record, list) and record and all(isinstance(n, str) and n.strip()
                                                         for n in record)):
        raise DataError(f"'record' must be a list of signal names, got {record!r}", file=file)
    return [n.strip() for n in record]


def check_run_settings(run: dict, file: str) -> None:
    """The ``run:`` values are numbers (a quoted number is text): times and the recording
    interval > 0 s, rtol in (0, 1)."""
    for key, value in run.items():
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) \
            and math.isfinite(value) and value > 0 and (key != "rtol" or value < 1)
        if not ok:
            want = "a number in (0, 1)" if key == "rtol" else "a number of seconds > 0"
            raise DataError(f"run.{key}: expected {want}, got {value!r}", file=file)


#: The parameters of each kind of time function (an unknown one is an error, not ignored).
TIME_FUNCTION_KEYS = {"step": {"time_s", "before", "after"},
                      "ramp": {"start_s", "slope_per_s", "initial", "stop_s"},
                      "table": {"time_s", "value"}}


def check_time_function_keys(kind, parameters, where: str) -> None:
    """A misspelt parameter of a step, ramp or table (``aftr:``) is an error with the close
    matches; an unknown kind is left to :func:`time_function`'s own message."""
    allowed = TIME_FUNCTION_KEYS.get(kind)
    if allowed is None or not isinstance(parameters, dict):
        return
    for key in parameters:
        if key not in allowed:
            raise DataError(f"{where}: {unknown_name(f'{kind} parameter', key, allowed, n=3)}; "
                            f"expected some of {sorted(allowed)}")


def check_document_shapes(data: dict, file: str) -> None:
    """The keys whose values become paths or are iterated have the right shape (a number
    where a path belongs would otherwise end in a TypeError): ``system`` and
    ``initial_states_from`` texts, ``fmus`` {name: text}, ``inputs``/``start_values``
    mappings, ``connections``/``blocks`` lists."""
    for key in ("system", "initial_states_from"):
        if key in data and not isinstance(data[key], str):
            raise DataError(f"{key}: expected a file name, got {data[key]!r}", file=file)
    fmus = data.get("fmus")
    if isinstance(fmus, dict):
        for name, value in fmus.items():
            if not isinstance(value, str):
                raise DataError(f"fmus.{name}: expected the path of a .fmu file, got "
                                f"{value!r}", file=file)
    for key, kind in (("inputs", dict), ("start_values", dict), ("run", dict),
                      ("connections", list), ("blocks", list)):
        if data.get(key) is not None and not isinstance(data[key], kind):
            raise DataError(f"{key}: expected a {'mapping' if kind is dict else 'list'}, got "
                            f"{data[key]!r}", file=file)
