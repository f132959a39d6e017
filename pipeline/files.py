"""Atomic file output (every stage writes through here, so no reader ever sees half a file),
and reading the project's YAML input files with one error for every reader."""

from __future__ import annotations

import contextvars
import errno
import os
import re
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import yaml
from lapcam.models.errors import DataError, ParameterError

#: A name that becomes part of a file name (patient, scenario, run): letters, digits, _ . -,
#: not starting with . or - (no folder separators, no "..", no hidden or option-like files).
NAME_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")


def check_name(name, what: str) -> str:
    """``name`` if it is a :data:`NAME_PATTERN` name, else a :class:`ParameterError` naming
    ``what`` (\"patient name\"): text from a file never makes a path leave its folder."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise ParameterError(f"{what} {name!r}: it becomes a file name; use letters, digits "
                             f"and _ . - only, not starting with . or -")
    return name


def check_output_folder(path: str | Path, option: str = "--out") -> Path:
    """``path`` if it is a folder or does not exist yet; a file there is a
    :class:`ParameterError` now, before a long run, not an OSError after it."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ParameterError(f"{option} {path}: is a file; expected an output folder")
    return path


def child_path(folder: str | Path, name: str, suffix: str, what: str) -> Path:
    """``folder/<name><suffix>`` for a user-given ``name`` (:func:`check_name`), checked to
    lie inside ``folder`` also after symbolic links are resolved."""
    folder = Path(folder)
    path = folder / f"{check_name(name, what)}{suffix}"
    if not path.resolve().is_relative_to(folder.resolve()):
        raise ParameterError(f"{what} {name!r}: {path} resolves outside {folder}")
    return path


#: The files :func:`all_or_nothing` holds back: (temporary file, final path) pairs.
_held_back: contextvars.ContextVar[list | None] = contextvars.ContextVar(
    "lapcam_held_back_outputs", default=None)


@contextmanager
def _beside(path: Path, suffix: str):
    """A free temporary name beside ``path`` (the folder made if needed), removed again on
    any error; an operating-system error (a full disk, no permission) names ``path``, the
    output that failed, not the temporary name."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=suffix, dir=path.parent)
    except OSError as exc:     # a full disk, a read-only folder: the output is what failed
        raise _naming(exc, path) from exc
    try:
        os.close(fd)
        yield tmp
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.filename in (None, tmp):
            raise _naming(exc, path) from exc
        raise


def atomic_write(path: str | Path, write) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it onto ``path``.

    The rename is atomic on one file system; on any error the temporary file is removed and
    ``path`` keeps its previous content. The folder is created if needed. Inside
    :func:`all_or_nothing` the rename waits for the end of the block. An operating-system
    error (a full disk, no permission) names ``path``, not the temporary file.
    """
    path = Path(path)
    with _beside(path, ".tmp" + path.suffix) as tmp:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)      # mkstemp creates 0600; give the usual permissions
        _place(tmp, path)


def atomic_symlink(path: str | Path, target: str | Path) -> None:
    """``path`` as a symbolic link to ``target``, made beside it and renamed onto it as
    :func:`atomic_write` does (held back inside :func:`all_or_nothing` like a file)."""
    path = Path(path)
    with _beside(path, ".tmp") as tmp:
        os.unlink(tmp)          # mkstemp reserved the name; the link takes it
        os.symlink(target, tmp)
        _place(tmp, path)


def _place(tmp: str, path: Path) -> None:
    """Rename ``tmp`` onto ``path`` now, or at the end of the :func:`all_or_nothing` block."""
    held_back = _held_back.get()
    if held_back is None:
        os.replace(tmp, path)
    else:
        held_back.append((tmp, path))


def pending(path: str | Path) -> Path:
    """Where ``path``'s newest content is: inside :func:`all_or_nothing`, the temporary file
    of its last held-back write (the file is not in place before the block ends), else
    ``path``. For a stage that reads back an output it wrote (a figure from its HDF5 file)."""
    path = Path(path)
    for tmp, final in reversed(_held_back.get() or []):
        if os.path.abspath(final) == os.path.abspath(path):
            return Path(tmp)
    return path


def no_space(exc: OSError) -> bool:
    """Whether ``exc`` is a full file system or an exhausted quota."""
    return exc.errno in (errno.ENOSPC, errno.EDQUOT)


#: What to do about :func:`no_space`.
NO_SPACE_ADVICE = ("free space there and run again (no file is half-written, previous outputs "
                   "are whole)")


def write_advice(exc: OSError, otherwise: str) -> str:
    """What to do about a failed write: :data:`NO_SPACE_ADVICE` for a full disk, else
    ``otherwise``."""
    return NO_SPACE_ADVICE if no_space(exc) else otherwise


def _naming(exc: OSError, path: Path) -> OSError:
    """``exc`` (same class and errno) naming ``path``."""
    try:
        return type(exc)(exc.errno, exc.strerror or str(exc), str(path))
    except TypeError:
        return OSError(exc.errno, exc.strerror or str(exc), str(path))


@contextmanager
def all_or_nothing():
    """A stage's outputs as one unit: inside the block, :func:`atomic_write` writes each file
    to its temporary file only; leaving the block without an error renames them all in place,
    an error (a full disk half-way, an interrupt) removes them all. The output folder then
    holds the new files or the previous ones, never new files beside old ones. Code inside
    must not read back a file it wrote there by its path (it is not in place yet; :func:`pending`
    names its temporary file). Nested blocks join the outer one."""
    if _held_back.get() is not None:
        yield
        return
    held_back: list = []
    token = _held_back.set(held_back)
    try:
        yield
    except BaseException:
        for tmp, _ in held_back:
            Path(tmp).unlink(missing_ok=True)
        raise
    finally:
        _held_back.reset(token)
    for tmp, path in held_back:          # renames need no space: they do not fail half-way
        os.replace(tmp, path)


def write_metrics_json(path: str | Path, rows: list[dict], keys: list[str],
                       values: list[str]) -> None:
    """A table as the nested JSON that ``dvc metrics show/diff`` reads, written atomically.

    ``rows`` are nested by the ``keys`` columns (``{scenario: {mode: {value: ...}}}``). JSON
    has no infinity or NaN, so a non-finite number (a run that never settles) becomes null.
    """
    import json
    import math

    def plain(v):
        if hasattr(v, "item"):                       # numpy scalar
            v = v.item()
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    doc: dict = {}
    for row in rows:
        node = doc
        for k in keys[:-1]:
            node = node.setdefault(str(row[k]), {})
        node[str(row[keys[-1]])] = {v: plain(row.get(v)) for v in values}
    atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(doc, indent=2) + "\n"))


#: PNG metadata for every figure: no "Software" (matplotlib's version) entry, so that a
#: figure's bytes depend on what it shows only.
PNG_METADATA = {"Software": None}


def save_png(fig, path, **kwargs) -> None:
    """``fig.savefig(path)`` as PNG without version metadata (:data:`PNG_METADATA`)."""
    fig.savefig(path, format="png", metadata=PNG_METADATA, **kwargs)


TIMINGS_OPTION = "--timings"


def add_timings_argument(parser, stage: str) -> None:
    """``--timings FOLDER``: where the stage writes its wall and CPU times
    (``FOLDER/<stage>.json``). Without it the times are only logged: a command writes only
    inside the folders it is given. The DVC pipeline passes ``results/timings``, which no
    stage declares, so timings never change an output's hash."""
    parser.add_argument(TIMINGS_OPTION, type=Path, default=None, metavar="FOLDER",
                        help=f"write the stage's timings to FOLDER/{stage}.json (default: "
                             "only logged)")


def timings_path(folder: str | Path, stage: str) -> Path:
    """``folder/<stage>.json``, the stage's timing file under ``--timings folder``."""
    return Path(folder) / f"{stage}.json"


def check_timings_folder(folder: str | Path | None) -> Path | None:
    """``folder`` if it is None, a folder or absent; a file there is a
    :class:`ParameterError` before the stage's work, not an OSError after its outputs."""
    return None if folder is None else check_output_folder(folder, TIMINGS_OPTION)


def write_timings(folder: str | Path | None, stage: str, doc: dict) -> Path | None:
    """Write ``doc`` (seconds) to :func:`timings_path` atomically and return the path; with
    no folder (no ``--timings``), write nothing and return None."""
    import json
    if folder is None:
        return None
    path = timings_path(folder, stage)
    atomic_write(path, lambda tmp: Path(tmp).write_text(
        json.dumps(doc, indent=2, sort_keys=True, default=float) + "\n"))
    return path


def read_timings(folder: str | Path | None, stage: str) -> dict | None:
    """The stage's timing file (:func:`write_timings`), or None when there is no folder or
    the file is absent or unreadable."""
    import json
    if folder is None:
        return None
    try:
        return json.loads(timings_path(folder, stage).read_text())
    except (OSError, ValueError):
        return None


def _refuse_duplicate_keys(node, path: Path, where: str = "", seen_nodes=None) -> None:
    """A key given twice in one mapping of the YAML node tree ``node`` is a :class:`DataError`
    naming the file, both lines and the key's place. YAML itself keeps the last value in
    silence, even for a whole second section of params.yaml. Keys a merge (``<<: *base``)
    brings in may be overridden: that is what a merge is for."""
    seen_nodes = set() if seen_nodes is None else seen_nodes
    if node is None or id(node) in seen_nodes:   # an alias of a node already checked
        return
    seen_nodes.add(id(node))
    if isinstance(node, yaml.MappingNode):
        first_line = {}
        for key_node, value_node in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = key_node.value if isinstance(key_node, yaml.ScalarNode) else None
            place = f"{where}.{key}" if where else str(key)
            if key is not None:
                mark = key_node.start_mark
                line = f"line {mark.line + 1}, column {mark.column + 1}"
                if key in first_line:
                    raise DataError(f"{line}: key {place!r} is given twice (first at "
                                    f"{first_line[key]}); YAML would keep the second in silence:"
                                    f" remove one", file=str(path))
                first_line[key] = line
            _refuse_duplicate_keys(value_node, path, place, seen_nodes)
    elif isinstance(node, yaml.SequenceNode):
        for index, item in enumerate(node.value):
            _refuse_duplicate_keys(item, path, f"{where}[{index}]", seen_nodes)


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, with numbers as YAML 1.2 writes them: ``5e-3`` and ``1e6`` are
    floats (YAML 1.1, which PyYAML follows, wants a dot, ``5.0e-3``, and reads them as text);
    a quoted ``'5e-3'`` stays text."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."))


def read_yaml(path: str | Path, what: str):
    """The YAML document of ``path`` (a ``what``: "cohort file", "patient file", ...).

    A missing file, a folder, a file that is not text, a YAML syntax error and a key given
    twice in one mapping are :class:`DataError` naming the file (and the line and column of a
    syntax error, both lines of a duplicate key)."""
    path = Path(path)
    if path.is_dir():
        raise DataError(f"is a folder; expected a {what} (YAML)", file=str(path))
    if not path.is_file():
        raise DataError(f"{what} not found", file=str(path))
    try:
        text = path.read_text()
        root = yaml.compose(text, Loader=_Loader)
        _refuse_duplicate_keys(root, path)
        return yaml.load(text, Loader=_Loader)
    except UnicodeDecodeError as exc:
        raise DataError(f"not a text file ({exc.reason} at byte {exc.start})",
                        file=str(path)) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        if mark is None:
            raise DataError(f"not valid YAML: {exc}".replace("\n", " "), file=str(path)) from None
        problem = " ".join(filter(None, (getattr(exc, "context", None), exc.problem)))
        raise DataError(f"line {mark.line + 1}, column {mark.column + 1}: not valid YAML "
                        f"({problem})", file=str(path)) from None


def _csv_cell(value):
    """A CSV cell with a fixed format: floats with 9 significant digits, booleans as True/False."""
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.9g}"
    return value


def write_csv_rows(path: str | Path, rows: list[dict], columns) -> Path:
    """``rows`` (mappings) as a CSV file with the header ``columns`` (a missing key: an empty
    cell), through :func:`atomic_write`; returns the path."""
    import csv

    def write(tmp):
        with open(tmp, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(columns))
            writer.writeheader()
            for row in rows:
                writer.writerow({k: _csv_cell(row.get(k, "")) for k in columns})
    atomic_write(path, write)
    return Path(path)
