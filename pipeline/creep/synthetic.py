"""Stage `bundled-data`: the bundled creep data set, generated (seeded) from Table I.

The paper (Section II) loaded five 20 mm x 20 mm porcine abdominal-wall specimens with normal
forces of 0.5-6 N, repeated every test five times, read a dial indicator of 0.0254 mm
resolution with a 150 frames/s camera and fitted Eq. (1) to the result (Table I). This stage
makes a data set of that shape from Table I, so the pipeline has something real-shaped to run
on and the fit stage has a known truth to recover.

Model of one reading (all tests share the time base ``t_k = k / frame_rate``, k = 0..n-1)::

    d_srL(t_k) = g_srL * F_L * sum_i  f_si / E_Li * (1 - exp(-t_k / (h_si * tau_Li)))   (Eq. 1)
    reading    = resolution * round((d_srL(t_k) + n_k) / resolution),  n_k ~ N(0, sigma^2)

- L: load (a Table I row, force F_L, element i with E_Li [N/m] and tau_Li = eta_Li / E_Li [s]);
- s: specimen. ``f_si`` multiplies the compliance 1/E_i of element i, ``h_si`` its retardation
  time; both lognormal with coefficient of variation ``specimen_compliance_cv`` resp.
  ``specimen_tau_cv``, drawn once per specimen and element (the same tissue at every load) and
  divided by their mean over the specimens, so that they average exactly 1: the mean over
  specimens of the static compliance is exactly Table I's, and the mean creep curve equals
  Table I's up to the second-order effect of the tau scatter;
- r: repeat. ``g_srL`` scales the whole curve (re-seating the specimen, slightly different
  contact), lognormal with ``repeat_amplitude_cv``, normalised to average 1 over the repeats
  of each (specimen, load);
- n_k: reading noise of the camera reading the needle, white Gaussian, ``reading_noise_mm``;
  the reading is then quantised to the indicator's division ``resolution_mm``.

All random numbers come from one ``numpy.random.Generator`` seeded with ``seed``, drawn in a
fixed order, so the data set is a pure function of (seed, chains, options).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from lapcam.models.errors import ParameterError
from lapcam.models.parameters import VoigtChain, table1
from lapcam.pipeline.creep.raw_format import RAW_COLUMNS
from lapcam.pipeline.files import atomic_write

#: Defaults of the noise model (documented in the module docstring and the README).
DEFAULT_READING_NOISE_MM = 0.0127        # half a dial division (0.0254 mm / 2)


DEFAULT_SPECIMEN_COMPLIANCE_CV = 0.20    # specimen-to-specimen scatter of 1/E_i


DEFAULT_SPECIMEN_TAU_CV = 0.10           # specimen-to-specimen scatter of tau_i


DEFAULT_REPEAT_AMPLITUDE_CV = 0.03       # repeat-to-repeat scatter of the whole curve


@dataclass(frozen=True)
class CreepDataConfig:
    """The ``make_creep_data`` section of params.yaml (units in the names)."""

    seed: int = 20180601
    n_specimens: int = 5
    n_repeats: int = 5
    duration_s: float = 20.0
    frame_rate_Hz: float = 150.0
    resolution_mm: float = 0.0254
    reading_noise_mm: float = DEFAULT_READING_NOISE_MM
    specimen_compliance_cv: float = DEFAULT_SPECIMEN_COMPLIANCE_CV
    specimen_tau_cv: float = DEFAULT_SPECIMEN_TAU_CV
    repeat_amplitude_cv: float = DEFAULT_REPEAT_AMPLITUDE_CV


def time_base_s(duration_s: float, frame_rate_Hz: float) -> np.ndarray:
    """Sample times [s] ``0, 1/frame_rate, ..., duration`` (3001 samples for 20 s at 150 fps)."""
    n = int(round(duration_s * frame_rate_Hz)) + 1
    return np.arange(n) / frame_rate_Hz


def _normalised_lognormal(rng: np.random.Generator, cv: float, shape) -> np.ndarray:
    """Lognormal factors with coefficient of variation ``cv``, divided by their mean over axis 0.

    The result averages exactly 1 along axis 0 (over specimens, or over repeats).
    """
    sigma = math.sqrt(math.log1p(cv * cv))
    factors = np.exp(sigma * rng.standard_normal(shape))
    return factors / factors.mean(axis=0, keepdims=True)


def _is_number(value) -> bool:
    """A real number (not a bool, not a string such as "20 s")."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def _check_options(n_specimens, n_repeats, duration_s, frame_rate_Hz, resolution_mm,
                   reading_noise_mm, specimen_compliance_cv, specimen_tau_cv, repeat_amplitude_cv):
    for name, value in (("n_specimens", n_specimens), ("n_repeats", n_repeats)):
        if not (_is_number(value) and math.isfinite(value) and int(value) == value
                and value >= 1):
            raise ParameterError(f"{name} must be a whole number >= 1, got {value!r}")
    for name, value in (("duration_s", duration_s), ("frame_rate_Hz", frame_rate_Hz)):
        if not (_is_number(value) and math.isfinite(value) and value > 0):
            raise ParameterError(f"{name} must be finite and > 0, got {value!r}")
    for name, value in (("resolution_mm", resolution_mm), ("reading_noise_mm", reading_noise_mm),
                        ("specimen_compliance_cv", specimen_compliance_cv),
                        ("specimen_tau_cv", specimen_tau_cv),
                        ("repeat_amplitude_cv", repeat_amplitude_cv)):
        if not (_is_number(value) and math.isfinite(value) and value >= 0):
            raise ParameterError(f"{name} must be finite and >= 0 (0 switches it off), "
                                 f"got {value!r}")


def _check_seed(seed) -> None:
    if not (_is_number(seed) and math.isfinite(seed) and int(seed) == seed and seed >= 0):
        raise ParameterError(f"seed must be a whole number >= 0, got {seed!r}")


def specimen_chains(chains_by_load: dict[float, VoigtChain], *, seed: int, n_specimens: int = 5,
                    specimen_compliance_cv: float = DEFAULT_SPECIMEN_COMPLIANCE_CV,
                    specimen_tau_cv: float = DEFAULT_SPECIMEN_TAU_CV,
                    ) -> dict[float, list[VoigtChain]]:
    """Each specimen's own chain at each load: {load_N: [chain of S1, chain of S2, ...]}.

    Element i of specimen s has compliance ``f_si / E_i`` and retardation time ``h_si * tau_i``
    (module docstring); ``f`` and ``h`` average exactly 1 over the specimens. These are the
    first draws of the generator, so :func:`generate_creep_frame` with the same seed and
    options uses exactly these chains.
    """
    rng = np.random.default_rng(seed)
    return _specimen_chains(rng, chains_by_load, n_specimens, specimen_compliance_cv,
                            specimen_tau_cv)


def _specimen_chains(rng, chains_by_load, n_specimens, compliance_cv, tau_cv):
    if not chains_by_load:
        raise ParameterError("chains_by_load is empty: give at least one {load_N: VoigtChain}")
    n_elements = max(chain.n_elements for chain in chains_by_load.values())
    f = _normalised_lognormal(rng, compliance_cv, (n_specimens, n_elements))
    h = _normalised_lognormal(rng, tau_cv, (n_specimens, n_elements))
    result = {}
    for load in sorted(chains_by_load):
        chain = chains_by_load[load]
        result[float(load)] = [
            VoigtChain.from_tau([E / f[s, i] for i, E in enumerate(chain.stiffness_N_per_m)],
                                [tau * h[s, i] for i, tau in enumerate(chain.retardation_time_s)])
            for s in range(n_specimens)]
    return result


def generate_creep_frame(chains_by_load: dict[float, VoigtChain], *, seed: int,
                         n_specimens: int = 5, n_repeats: int = 5, duration_s: float = 20.0,
                         frame_rate_Hz: float = 150.0, resolution_mm: float = 0.0254,
                         reading_noise_mm: float = DEFAULT_READING_NOISE_MM,
                         specimen_compliance_cv: float = DEFAULT_SPECIMEN_COMPLIANCE_CV,
                         specimen_tau_cv: float = DEFAULT_SPECIMEN_TAU_CV,
                         repeat_amplitude_cv: float = DEFAULT_REPEAT_AMPLITUDE_CV,
                         ) -> pd.DataFrame:
    """Synthetic raw creep tests: Eq. (1) per specimen, plus scatter, noise and quantisation.

    Parameters
    ----------
    chains_by_load : {load_N: VoigtChain}
        The mean chain at each constant load F [N] (e.g. :func:`lapcam.models.parameters.table1`).
    seed : int
        Seed of the ``numpy.random.Generator``; the frame is a pure function of all arguments.
    n_specimens, n_repeats : int
        Specimens (named "S1", "S2", ...) and repeats per (specimen, load) (numbered from 1).
    duration_s, frame_rate_Hz : float
        Length [s] and sampling rate [1/s] of each test; time runs 0, 1/rate, ..., duration.
    resolution_mm : float
        Dial-indicator division [mm]; readings are rounded to it (0 = no quantisation).
    reading_noise_mm : float
        Standard deviation [mm] of the white Gaussian reading noise (0 = none).
    specimen_compliance_cv, specimen_tau_cv, repeat_amplitude_cv : float
        Coefficients of variation of the specimen factors on 1/E_i and tau_i and of the
        repeat factor on the whole curve (0 = none); see the module docstring.

    Returns
    -------
    pandas.DataFrame
        Columns ``time_s, displacement_mm, load_N, specimen, repeat``, one row per sample, in
        the order load, specimen, repeat, time (each test a contiguous block).
    """
    _check_seed(seed)
    _check_options(n_specimens, n_repeats, duration_s, frame_rate_Hz, resolution_mm,
                   reading_noise_mm, specimen_compliance_cv, specimen_tau_cv, repeat_amplitude_cv)
    n_specimens, n_repeats = int(n_specimens), int(n_repeats)
    rng = np.random.default_rng(seed)
    per_specimen = _specimen_chains(rng, chains_by_load, n_specimens, specimen_compliance_cv,
                                    specimen_tau_cv)
    t = time_base_s(duration_s, frame_rate_Hz)
    n = t.size
    loads = sorted(per_specimen)
    n_tests = len(loads) * n_specimens * n_repeats
    displacement = np.empty((n_tests, n))
    load_col, specimen_col, repeat_col = [], [], []
    k = 0
    for load in loads:
        for s, chain in enumerate(per_specimen[load]):
            curve_mm = chain.creep_m(load, t) * 1e3
            g = _normalised_lognormal(rng, repeat_amplitude_cv, (n_repeats,))
            noise = reading_noise_mm * rng.standard_normal((n_repeats, n))
            displacement[k:k + n_repeats] = g[:, None] * curve_mm[None, :] + noise
            for r in range(n_repeats):
                load_col.append(load)
                specimen_col.append(f"S{s + 1}")
                repeat_col.append(r + 1)
            k += n_repeats
    if resolution_mm > 0:
        displacement = np.round(displacement / resolution_mm) * resolution_mm
    return pd.DataFrame({
        "time_s": np.tile(t, n_tests),
        "displacement_mm": displacement.ravel(),
        "load_N": np.repeat(np.asarray(load_col, float), n),
        "specimen": np.repeat(np.asarray(specimen_col, dtype=object), n),
        "repeat": np.repeat(np.asarray(repeat_col, dtype=np.int64), n),
    }, columns=list(RAW_COLUMNS))


def raw_file_name(specimen: str, load_N: float) -> str:
    """File name of one (specimen, load) in the bundled set: ``S1_load_0p5N.csv``."""
    return f"{specimen}_load_{f'{load_N:g}'.replace('.', 'p')}N.csv"


def write_csv_atomic(frame: pd.DataFrame, path: Path) -> None:
    """Write ``frame`` as a raw creep CSV (floats with 6 decimals), atomically."""
    atomic_write(path, lambda tmp: frame.to_csv(tmp, index=False, float_format="%.6f",
                                                columns=list(RAW_COLUMNS)))


def write_raw_folder(frame: pd.DataFrame, out_dir: str | Path) -> list[tuple[Path, int, int]]:
    """Write one CSV per (specimen, load) into ``out_dir``; returns (path, tests, rows) each."""
    out_dir = Path(out_dir)
    written = []
    for (load, specimen), part in frame.groupby(["load_N", "specimen"], sort=True):
        path = out_dir / raw_file_name(str(specimen), float(load))
        write_csv_atomic(part, path)
        written.append((path, int(part["repeat"].nunique()), len(part)))
    return written


def bundled_creep_frame(config: CreepDataConfig, chains=None) -> pd.DataFrame:
    """The bundled data set of ``config`` (the ``make_creep_data`` section), from ``chains``
    ({load [N]: VoigtChain}; default Table I): what `lapcam bundled-data` writes."""
    return generate_creep_frame(
        table1() if chains is None else chains, seed=config.seed,
        n_specimens=config.n_specimens, n_repeats=config.n_repeats,
        duration_s=config.duration_s, frame_rate_Hz=config.frame_rate_Hz,
        resolution_mm=config.resolution_mm, reading_noise_mm=config.reading_noise_mm,
        specimen_compliance_cv=config.specimen_compliance_cv,
        specimen_tau_cv=config.specimen_tau_cv, repeat_amplitude_cv=config.repeat_amplitude_cv)
