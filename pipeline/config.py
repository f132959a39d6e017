"""Reading a stage's section of params.yaml into a frozen dataclass; unknown keys are errors.

Where the parameter file is found: ``--params FILE`` (relative to the working folder), by
default ``params.yaml`` in the working folder. A file that does not exist is an error (never
the built-in defaults in silence); a section the file does not have gives that section's
built-in defaults, said at WARNING level; a section name no stage reads is an error with the
close matches (a misspelt section would otherwise leave its stage on the defaults).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
from pathlib import Path

from lapcam.models.errors import (
    LapcamError,
    ParameterError,
    close_matches,
    unknown_name,
)
from lapcam.pipeline.files import read_yaml

log = logging.getLogger(__name__)

#: Every section of params.yaml some stage reads (a stage's ``add_params_argument`` names its
#: own; tests/test_config.py checks the two agree).
SECTIONS = ("make_creep_data", "fit", "tissue", "export_fmus", "design", "closed_loop",
            "sweep", "estimation", "interaction", "fe")

#: The Python types a field annotated with the key's type name accepts from YAML.
_YAML_TYPES = {"float": ((int, float), "a number"), "int": ((int,), "a whole number"),
               "str": ((str,), "a text"), "bool": ((bool,), "true or false"),
               "tuple": ((list, tuple), "a list"), "list": ((list, tuple), "a list")}


def read_params(path: str | Path) -> dict:
    """The sections of the parameter file ``path`` (module docstring: errors for a missing
    file, YAML that does not parse, a document that is no mapping, an unknown section)."""
    path = Path(path)
    if path.is_dir():
        raise ParameterError(f"{path}: is a folder; --params names the parameter file "
                             f"(params.yaml)")
    if not path.is_file():
        where = "" if path.is_absolute() else f" (relative to the working folder {Path.cwd()})"
        raise ParameterError(f"{path}: parameter file not found{where}; run lapcam from the "
                             f"project folder or give --params FILE")
    try:
        data = read_yaml(path, "parameter file")
    except LapcamError as exc:
        raise ParameterError(str(exc)) from None
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ParameterError(f"{path}: expected a mapping of sections, got {type(data).__name__}")
    for name in data:
        if name not in SECTIONS:
            raise ParameterError(f"{path}: {unknown_name('section', name, SECTIONS, n=3)}; the "
                                 f"sections are {', '.join(SECTIONS)}")
    return data


def _check_types(path: Path, section: str, config_cls, values: dict) -> None:
    """Each key's YAML value has its field's type: a quoted number (``'0.5'``) is text, and
    an error here, not a TypeError deep inside the stage."""
    for f in dataclasses.fields(config_cls):
        if f.name not in values:
            continue
        type_name = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
        optional = "None" in type_name
        accepted = _YAML_TYPES.get(type_name.replace("| None", "").strip())
        value = values[f.name]
        if accepted is None or (optional and value is None):
            continue
        types, what = accepted
        ok = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
        if ok and isinstance(value, float) and not math.isfinite(value):
            ok, what = False, "a finite number"
        if not ok:
            got = f"the text {value!r}" if isinstance(value, str) and types != (str,) \
                else f"{value!r}"
            if isinstance(value, str) and types != (str,) and _is_number(value):
                got += " (remove the quotes)"
            raise ParameterError(f"{path}: {section}.{f.name}: expected {what}, got {got}")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


@dataclasses.dataclass(frozen=True)
class TissueConfig:
    """params.yaml section ``tissue``: ``model``, the tissue model of the Plant and
    PlantTissue FMUs, the design, the estimation and the sweeps ("bed" or "layer",
    ``lapcam.models.plant.TISSUE_MODELS``; docs/models.md 2.2 and 2.10). One value for every
    stage: a controller designed on one tissue and verified on another would prove nothing."""

    model: str = "layer"

    def __post_init__(self):
        from lapcam.models.tissue_models import check_tissue_model
        check_tissue_model(self.model, "tissue.model")


def tissue_model(path: str | Path) -> str:
    """``tissue.model`` of the parameter file ``path`` (checked: one line naming the file and
    the key when it is not a tissue model)."""
    try:
        return load_section(path, "tissue", TissueConfig).model
    except ParameterError as exc:
        text = str(exc)
        raise ParameterError(text if text.startswith(str(path)) else f"{path}: {text}") \
            from None


def load_section(path: str | Path, section: str, config_cls, inherited: dict | None = None):
    """Return ``config_cls(**params[section])``; defaults of the dataclass fill missing keys.

    A missing file is an error; a missing section gives the defaults with a WARNING (module
    docstring). An unknown key is a :class:`ParameterError` naming the file, section and the
    keys that would be accepted; a value of the wrong type (a quoted number) one naming the
    key. ``inherited``: {field: (other section, value)} for fields whose value belongs to
    another section (one place for each number): the value is passed, and the key in this
    section is an error.
    """
    path = Path(path)
    data = read_params(path)
    if section not in data:
        log.warning("%s has no '%s:' section: its built-in defaults are used", path, section)
    elif data[section] is None:     # `fit:` with nothing under it (its keys lost in an edit?)
        log.warning("%s: section '%s:' is empty: its built-in defaults are used", path, section)
    values = data.get(section) or {}
    if not isinstance(values, dict):
        raise ParameterError(f"{path}: section '{section}' must be a mapping")
    inherited = inherited or {}
    moved = sorted(set(values) & set(inherited))
    if moved:
        raise ParameterError(f"{path}: section '{section}': {moved} are set in section "
                             f"'{inherited[moved[0]][0]}' (one value for every stage); remove "
                             f"them here")
    allowed = {f.name for f in dataclasses.fields(config_cls)} - set(inherited)
    unknown = sorted(set(values) - allowed)
    if unknown:
        close = close_matches(unknown[0], allowed)
        hint = f"; close matches for {unknown[0]!r}: {close}" if close else ""
        raise ParameterError(f"{path}: section '{section}': unknown key(s) {unknown}{hint}; "
                             f"expected some of {sorted(allowed)}")
    _check_types(path, section, config_cls, values)
    try:
        return config_cls(**values, **{k: v for k, (_, v) in inherited.items()})
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{path}: section '{section}': {exc}") from None
    except ParameterError as exc:
        raise ParameterError(f"{path}: {exc}") from None


def add_params_argument(parser, *sections: str) -> None:
    """The ``--params`` option every stage takes: the parameter file and the sections it reads."""
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:   # a programming error: a stage reading a section read_params rejects
        raise ValueError(f"params.yaml sections {unknown} are not in config.SECTIONS")
    names = ", ".join(f"`{s}:`" for s in sections)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"),
                        help=f"parameter file; its {names} section{'s' if len(sections) > 1 else ''}"
                             f" (default: params.yaml in the working folder; a file that does "
                             f"not exist is an error)")


def add_fit_table_argument(parser, help_text: str) -> None:
    """The ``--fit-table`` option of the stages that read a fit's tissue table (``lapcam fit``'s
    ``parameters.csv``): a name apart from ``--params`` (params.yaml), which the same stages
    take. ``--parameters`` is read as ``--fit-table`` with a one-line notice."""
    parser.add_argument("--fit-table", type=Path, default=None, metavar="CSV", help=help_text)
    parser.add_argument("--parameters", type=Path, dest="fit_table", action=OtherSpelling,
                        spelling="--fit-table", help=argparse.SUPPRESS)


class OtherSpelling(argparse.Action):
    """An option's other spelling: its value stored as the option ``spelling`` stores it, with
    a one-line notice naming the option to write."""

    def __init__(self, option_strings, dest, spelling: str, **kwargs):
        super().__init__(option_strings, dest, **kwargs)
        self.spelling = spelling

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"{parser.prog}: notice: {option_string} is read as {self.spelling}; write that",
              file=sys.stderr, flush=True)
        setattr(namespace, self.dest, values)


# -- numeric command-line options (argparse types): a bad value is an error naming the option,
# never replaced by a default (a 0 is a value, not "not given")

def _number(text: str, kind):
    import argparse
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected {'a whole number' if kind is int else 'a number'}, got {text!r}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """An option's value: a finite number > 0 (a time, an interval)."""
    import argparse
    value = _number(text, float)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def fraction(text: str) -> float:
    """An option's value: a number in (0, 1) (a relative tolerance)."""
    import argparse
    value = _number(text, float)
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1), got {text}")
    return value


def positive_int(text: str) -> int:
    """An option's value: a whole number >= 1 (workers, a count)."""
    import argparse
    value = _number(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text}")
    return value


def non_negative_int(text: str) -> int:
    """An option's value: a whole number >= 0 (a seed)."""
    import argparse
    value = _number(text, int)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 0, got {text}")
    return value
