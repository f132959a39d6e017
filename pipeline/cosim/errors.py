"""The co-simulation runtime's own error (every module of the package raises it)."""

from __future__ import annotations

from lapcam.models.errors import LapcamError


class CosimError(LapcamError):
    """The co-simulation failed (an FMU returned an error, the solver failed)."""
