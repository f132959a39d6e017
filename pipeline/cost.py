"""The cost of a run, estimated before it starts: a parameter that multiplies a stage's work a
thousandfold (a finer grid, a longer list of starts, a larger cohort) or a recording that
would not fit in memory is refused with the estimate and the option that allows it, instead of
starting a run of hours in silence.

The work is counted in the stage's own unit (candidate sets screened, grid points evaluated,
patients estimated) and compared with the same count under the built-in defaults, whose run
times docs/benchmarks.md records; the refusal names both.
"""

from __future__ import annotations

import logging

from lapcam.models.errors import ParameterError

ALLOW_LONG_OPTION = "--allow-long-run"

#: A run of more than this many times the work of the built-in defaults is refused.
WORK_LIMIT = 1000.0

#: A co-simulation whose recorded signals would take more memory than this is refused.
RECORD_LIMIT_BYTES = 4 * 2**30

#: A run of more than this many times the defaults' work is started with a warning.
WARN_FACTOR = 10.0

log = logging.getLogger(__name__)


def add_allow_long_argument(parser, help_text: str | None = None) -> None:
    parser.add_argument(ALLOW_LONG_OPTION, action="store_true", help=help_text or (
        f"start a run estimated at more than {WORK_LIMIT:g} times the work of the built-in "
        "defaults (refused otherwise, with the estimate)"))


def check_record_size(n_signals: int, stop_s: float, interval_s: float,
                      limit_bytes: float = RECORD_LIMIT_BYTES) -> float:
    """Refuse (:class:`ParameterError`) a recording of ``n_signals`` signals (and the time)
    every ``interval_s`` over ``stop_s`` that would take more than ``limit_bytes`` of memory
    (float64 samples), before the FMUs are initialised. Returns the bytes."""
    samples = stop_s / interval_s + 2.0
    need = samples * (n_signals + 1) * 8.0
    if need > limit_bytes:
        raise ParameterError(
            f"recording {n_signals} signals every {interval_s:g} s over {stop_s:g} s: "
            f"{samples:.3g} samples, {need / 2**30:.3g} GiB in memory (and as much in the "
            f"HDF5 file), more than the {limit_bytes / 2**30:g} GiB limit; give a longer output "
            f"interval (--output-interval, run.output_interval_s) or record fewer signals "
            f"(record:), or {ALLOW_LONG_OPTION} to start it anyway")
    return need


def _duration(seconds: float) -> str:
    for unit, size in (("years", 365.25 * 86400), ("days", 86400), ("h", 3600), ("min", 60)):
        if seconds >= size:
            return f"{seconds / size:.3g} {unit}"
    return f"{seconds:.3g} s"


def check_work(setting: str, unit: str, work: float, default_work: float, default_run: str,
               allow: bool, seconds_per_unit: float | None = None,
               advice: str = "lower it") -> float:
    """Refuse (:class:`ParameterError`) a run of ``work`` ``unit`` when it is more than
    :data:`WORK_LIMIT` times ``default_work`` (the count under the built-in defaults, whose run
    ``default_run`` describes) and ``allow`` is false; log a warning above
    :data:`WARN_FACTOR`. ``setting`` names the parameters and their values;
    ``seconds_per_unit``, where measured, turns the count into a duration; ``advice`` says
    which way the setting goes back. Returns the factor."""
    factor = float(work) / float(default_work)
    duration = "" if seconds_per_unit is None else \
        f", about {_duration(float(work) * seconds_per_unit)}"
    estimate = (f"{setting}: {float(work):.3g} {unit}{duration}, {factor:.3g} times the "
                f"{float(default_work):.3g} of the built-in defaults ({default_run})")
    if factor > WORK_LIMIT and not allow:
        raise ParameterError(f"{estimate}: more than {WORK_LIMIT:g} times their work; {advice}, "
                             f"or give {ALLOW_LONG_OPTION} to start it anyway")
    if factor > WARN_FACTOR:
        log.warning("%s: a long run", estimate)
    return factor


#: The sample time of the built-in controllers [s]: the co-simulation's unit of event work.
DEFAULT_SAMPLE_TIME_S = 0.01


def check_sample_instants(blocks, stop_s: float, allow: bool, where: str | None = None) -> float:
    """Refuse (:func:`check_work`) a co-simulation whose blocks sample more than
    :data:`WORK_LIMIT` times as often as one block at :data:`DEFAULT_SAMPLE_TIME_S`: every
    sample instant is a time event where the integrator stops and restarts, so the instants'
    count (``stop_s`` over the shortest sample time; coincident instants are one event) is the
    run's work; ``where`` names the system's file. Returns the factor."""
    if not blocks:
        return 0.0
    fastest = min(blocks, key=lambda b: b.sample_time_s)
    prefix = f"{where}: " if where else ""
    return check_work(f"{prefix}block {fastest.name!r}: sample_time_s = "
                      f"{fastest.sample_time_s:g} s over {stop_s:g} s", "sample instants",
                      stop_s / fastest.sample_time_s, stop_s / DEFAULT_SAMPLE_TIME_S,
                      f"a block sampling every {DEFAULT_SAMPLE_TIME_S:g} s", allow,
                      advice="give a longer sample_time_s")
