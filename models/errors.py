"""Domain exceptions. Messages say what was wrong, where, and what would be right."""


class LapcamError(Exception):
    """Base class of every error lapcam raises on purpose (the CLI prints these without a traceback)."""


#: How a table's rows are named in :class:`DataError` messages: by the file's line number.
ROW_NOTE = "(row = line number in the file, header = line 1)"


def csv_line(index: int) -> int:
    """CSV line number of data row ``index`` (0-based): the header is line 1."""
    return int(index) + 2


class DataError(LapcamError):
    """Raw or stored measurement data that does not meet the documented format."""

    def __init__(self, message, *, file=None, row=None, column=None):
        where = []
        if file is not None:
            where.append(str(file))
        if row is not None:
            where.append(f"row {row}")
        if column is not None:
            where.append(f"column '{column}'")
        self.file, self.row, self.column = file, row, column
        super().__init__(f"{', '.join(where)}: {message}" if where else message)


class ParameterError(LapcamError):
    """A model or configuration parameter outside its valid range, or an unknown key."""


class FitError(LapcamError):
    """A parameter fit that could not be carried out or did not converge."""


class FmuExportError(LapcamError):
    """An FMU that could not be built or does not pass its own checks."""


def close_matches(name: str, known, n: int = 3) -> str:
    """Up to ``n`` of ``known`` that look like ``name`` (difflib, ratio >= 0.5), comma-separated;
    "" when none does: the hint of every unknown-name error."""
    import difflib
    return ", ".join(difflib.get_close_matches(str(name), sorted(known), n=n, cutoff=0.5))


def unknown_name(kind: str, name: str, known, n: int = 5) -> str:
    """``unknown <kind> '<name>'``, with up to ``n`` close matches among ``known``."""
    close = close_matches(name, known, n=n)
    hint = f"; close matches: {close}" if close else ""
    return f"unknown {kind} {name!r}{hint}"
