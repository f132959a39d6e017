"""Virtual patients: the true tissue, wall and sensor errors behind an insertion test.

A patient is a Table I row (the *template*, ``models.parameters.table1``) scaled in stiffness
and in time, optionally per element, on a wall of its own thickness, seen through sensors with
their own errors (docs/models.md 2.5)::

    E_i   = E_i^0 * stiffness_scale * element_stiffness_scales[i]        [N/m]
    tau_i = tau_i^0 * time_scale                                          [s]
    eta_i = E_i * tau_i                                                   [N.s/m]

so ``stiffness_scale`` multiplies the static stiffness of the chain (divides its creep
compliance, Eq. 1) and ``time_scale`` stretches its creep curve in time.

Patient files (``experiments/patients/*.yaml``) hold the fields of :class:`Patient` as a flat
mapping (SI units, the unit in the key); missing keys take the defaults, an unknown key or a
bad value is a :class:`DataError` naming the file and the key.

Cohort (:func:`sample_cohort`, :class:`CohortConfig`): stiffness and time scale log-normal with
median 1 and "spread about a factor 2" read as: 95 % of patients within [median / f, median * f]
(``sigma_ln = ln f / 1.96``); wall thickness a Beta(2, 5) distribution stretched over
[18, 46] mm, whose mean is exactly 26 mm (Rivas et al., Ann Surg 2018, via docs/models.md 2.4);
sensor gain error uniform in +-3 % and hysteresis uniform in [0, 4.5 %] of full scale
(FlexiForce A101 datasheet bounds, docs/models.md 2.5). Everything is drawn from one seeded
``numpy.random.default_rng``, so a cohort is reproducible.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from lapcam.models.errors import DataError, ParameterError
from lapcam.models.parameters import VoigtChain, chain_for_load, table1
from lapcam.models.tissue import chain_start_values
from lapcam.pipeline.files import atomic_write, check_name, read_yaml

#: FlexiForce A101 pair on the shell (docs/models.md 2.5): full scale of the summed reading [N] and
#: the datasheet bounds of its errors. The same numbers as ``controller.ForceSensor``'s defaults.
FORCE_FULL_SCALE_N = 8.8
FORCE_MAX_GAIN_ERROR = 0.03
FORCE_MAX_HYSTERESIS_N = 0.045 * FORCE_FULL_SCALE_N

@functools.lru_cache(maxsize=1)
def _table1() -> dict:
    """Table I, read once (a cohort builds thousands of patients)."""
    return dict(table1())


#: Wall thicknesses a patient may have [m]: the plant's input range for ``plant.H`` is (0, 0.2].
WALL_RANGE_M = (1e-3, 0.2)


@dataclass(frozen=True)
class Patient:
    """One virtual patient: true tissue, wall thickness and sensor errors (SI units).

    ``template_load_N`` picks the Table I row (rows between loads are interpolated as in
    ``chain_for_load``); the scales act as in the module docstring. Sensors (docs/models.md 2.5):
    force noise sigma [N], gain error (fraction; None: drawn uniformly in +-3 % from ``seed``),
    hysteresis [N] (width of the play operator of ``controller.ForceSensor``: up to 4.5 % of
    full scale), contact-length noise sigma per ribbon potentiometer [m], Hall-sensor distance
    noise sigma [m]. ``seed`` seeds every sensor noise stream of this patient.
    """

    name: str
    template_load_N: float = 2.0
    stiffness_scale: float = 1.0
    time_scale: float = 1.0
    element_stiffness_scales: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    wall_thickness_m: float = 0.026
    force_noise_N: float = 0.02
    contact_length_noise_m: float = 1e-4
    seed: int = 0
    force_gain_error: float | None = None
    force_hysteresis_N: float = FORCE_MAX_HYSTERESIS_N
    hall_noise_m: float = 0.5e-3

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.strip():
            raise ParameterError(f"Patient.name must be a non-empty string, got {self.name!r}")
        check_name(self.name, "Patient.name")   # it names the patient's output files
        scales = self.element_stiffness_scales
        if isinstance(scales, (str, bytes)) or not hasattr(scales, "__len__") or len(scales) != 4:
            raise ParameterError(f"Patient.element_stiffness_scales must be 4 numbers (one per "
                                 f"Voigt element of Table I), got {scales!r}")
        object.__setattr__(self, "element_stiffness_scales", tuple(_number(
            f"element_stiffness_scales[{i}]", v) for i, v in enumerate(scales)))
        for name in ("template_load_N", "stiffness_scale", "time_scale", "wall_thickness_m",
                     "force_noise_N", "contact_length_noise_m", "force_hysteresis_N",
                     "hall_noise_m"):
            object.__setattr__(self, name, _number(name, getattr(self, name)))
        for name in ("template_load_N", "stiffness_scale", "time_scale"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"Patient.{name} must be > 0, got {getattr(self, name)}")
        if not all(s > 0 for s in self.element_stiffness_scales):
            raise ParameterError(f"Patient.element_stiffness_scales must all be > 0, got "
                                 f"{self.element_stiffness_scales}")
        lo, hi = WALL_RANGE_M
        if not lo <= self.wall_thickness_m <= hi:
            raise ParameterError(f"Patient.wall_thickness_m must be in [{lo}, {hi}] m (an "
                                 f"insufflated abdominal wall is 18-46 mm), got "
                                 f"{self.wall_thickness_m}")
        for name in ("force_noise_N", "contact_length_noise_m", "force_hysteresis_N",
                     "hall_noise_m"):
            if getattr(self, name) < 0:
                raise ParameterError(f"Patient.{name} must be >= 0, got {getattr(self, name)}")
        if self.force_gain_error is not None:
            g = _number("force_gain_error", self.force_gain_error)
            if not -0.5 < g < 0.5:
                raise ParameterError(f"Patient.force_gain_error is a fraction in (-0.5, 0.5) "
                                     f"(the datasheet bound is +-{FORCE_MAX_GAIN_ERROR}), got {g}")
            object.__setattr__(self, "force_gain_error", g)
        if isinstance(self.seed, bool) or not float(self.seed).is_integer() or self.seed < 0:
            raise ParameterError(f"Patient.seed must be an integer >= 0, got {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))
        chains = _table1()
        if not min(chains) <= self.template_load_N <= max(chains):
            raise ParameterError(f"Patient.template_load_N must be within Table I's loads "
                                 f"[{min(chains)}, {max(chains)}] N, got {self.template_load_N}")

    def template(self) -> VoigtChain:
        """The Table I chain the patient is scaled from (elements sorted by retardation time)."""
        chains = _table1()
        if self.template_load_N in chains:
            return chains[self.template_load_N]
        return chain_for_load(self.template_load_N, chains)

    def chain(self) -> VoigtChain:
        """The patient's true tissue chain (module docstring)."""
        t = self.template()
        E = [E0 * self.stiffness_scale * s
             for E0, s in zip(t.stiffness_N_per_m, self.element_stiffness_scales)]
        tau = [tau0 * self.time_scale for tau0 in t.retardation_time_s]
        return VoigtChain.from_tau(E, tau)

    def plant_start_values(self) -> dict[str, float]:
        """Start values of the tissue parameters for Plant.fmu (or PlantTissue.fmu / the native
        plant): ``{"tissue.E1": ..., ..., "tissue.eta4": ...}`` [N/m], [N.s/m]."""
        return chain_start_values(self.chain())

    def plant_input_values(self) -> dict[str, float]:
        """The patient's inputs of the plant: ``{"plant.H": wall thickness [m]}``."""
        return {"plant.H": self.wall_thickness_m}

    def to_dict(self) -> dict:
        """The fields as plain YAML-able values (what :func:`save_patient` writes)."""
        d = dataclasses.asdict(self)
        d["element_stiffness_scales"] = list(self.element_stiffness_scales)
        return d


def _number(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ParameterError(f"Patient.{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ParameterError(f"Patient.{name} must be finite, got {value}")
    return value


PATIENT_KEYS = tuple(f.name for f in dataclasses.fields(Patient))


def load_patient(path) -> Patient:
    """Read a patient file (YAML mapping of :class:`Patient` fields; ``name`` defaults to the
    file's stem). Errors are :class:`DataError` naming the file and the offending key."""
    path = Path(path)
    data = read_yaml(path, "patient file")
    if data is None:
        raise DataError("empty patient file; expected a mapping of Patient fields "
                        f"{list(PATIENT_KEYS)}", file=path)
    if not isinstance(data, dict):
        raise DataError(f"expected a mapping of Patient fields, got {type(data).__name__}",
                        file=path)
    for key in data:
        if key not in PATIENT_KEYS:
            close = difflib.get_close_matches(str(key), PATIENT_KEYS, n=1)
            hint = f"; probably a typo for '{close[0]}'" if close else ""
            raise DataError(f"unknown key '{key}'{hint}; expected some of {list(PATIENT_KEYS)}",
                            file=path, column=key)
    data = dict(data)
    data.setdefault("name", path.stem)
    if isinstance(data.get("element_stiffness_scales"), list):
        data["element_stiffness_scales"] = tuple(data["element_stiffness_scales"])
    try:
        return Patient(**data)
    except ParameterError as exc:
        key = next((k for k in PATIENT_KEYS if f"Patient.{k}" in str(exc)), None)
        raise DataError(str(exc).replace("Patient.", "", 1), file=path, column=key) from None


def save_patient(patient: Patient, path) -> None:
    """Write a patient file (atomically); :func:`load_patient` reads it back unchanged."""
    text = f"# virtual patient {patient.name} (lapcam.pipeline.estimation.patients; SI units)\n" \
        + yaml.safe_dump(patient.to_dict(), sort_keys=False)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def load_patients(folder) -> list[Patient]:
    """Every ``*.yaml`` patient file of a folder, in sorted order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError("patient folder not found" if not folder.exists() else
                        "is a file; expected a folder of patient files",
                        file=folder)
    files = sorted(folder.glob("*.yaml"))
    if not files:
        raise DataError("no patient files (*.yaml) in this folder", file=folder)
    return [load_patient(f) for f in files]


@dataclass(frozen=True)
class CohortConfig:
    """How :func:`sample_cohort` draws patients (module docstring; SI units).

    Spread factors f: 95 % of patients within [median / f, median * f] (log-normal,
    ``sigma_ln = ln f / 1.96``); ``element_spread_factor`` adds an independent log-normal factor
    per element's stiffness (1: none, every element scales together). Wall: Beta with the given
    mean on [wall_min_m, wall_max_m] and concentration alpha + beta (7 with the defaults gives
    Beta(2, 5)). Sensors: gain error uniform in +-max, hysteresis uniform in [0, max].
    """

    template_load_N: float = 2.0
    stiffness_median: float = 1.0
    stiffness_spread_factor: float = 2.0
    time_median: float = 1.0
    time_spread_factor: float = 2.0
    element_spread_factor: float = 1.0
    wall_min_m: float = 0.018
    wall_max_m: float = 0.046
    wall_mean_m: float = 0.026
    wall_concentration: float = 7.0
    force_noise_N: float = 0.02
    contact_length_noise_m: float = 1e-4
    hall_noise_m: float = 0.5e-3
    max_gain_error: float = FORCE_MAX_GAIN_ERROR
    max_hysteresis_N: float = FORCE_MAX_HYSTERESIS_N
    name_prefix: str = "cohort"

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if f.name == "name_prefix":
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ParameterError(f"CohortConfig.{f.name} must be a finite number, got {v!r}")
        for name in ("stiffness_median", "time_median", "template_load_N", "wall_concentration"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"CohortConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("stiffness_spread_factor", "time_spread_factor", "element_spread_factor"):
            if not getattr(self, name) >= 1:
                raise ParameterError(f"CohortConfig.{name} must be >= 1 (1: no spread), got "
                                     f"{getattr(self, name)}")
        if not 0 < self.wall_min_m < self.wall_mean_m < self.wall_max_m:
            raise ParameterError(f"CohortConfig: need 0 < wall_min_m < wall_mean_m < wall_max_m, "
                                 f"got {self.wall_min_m}, {self.wall_mean_m}, {self.wall_max_m}")
        for name in ("force_noise_N", "contact_length_noise_m", "hall_noise_m",
                     "max_gain_error", "max_hysteresis_N"):
            if getattr(self, name) < 0:
                raise ParameterError(f"CohortConfig.{name} must be >= 0, got {getattr(self, name)}")

    @property
    def wall_beta_ab(self) -> tuple[float, float]:
        """(alpha, beta) of the wall's Beta distribution on [wall_min_m, wall_max_m]."""
        m = (self.wall_mean_m - self.wall_min_m) / (self.wall_max_m - self.wall_min_m)
        return self.wall_concentration * m, self.wall_concentration * (1.0 - m)

    @staticmethod
    def sigma_ln(spread_factor: float) -> float:
        """Standard deviation of ln(scale) for a 95 % range of [1/f, f] around the median."""
        return math.log(spread_factor) / 1.959963984540054


def sample_cohort(n: int, seed: int, config: CohortConfig = CohortConfig()) -> list[Patient]:
    """``n`` virtual patients drawn from ``config`` with ``numpy.random.default_rng(seed)``.

    Names are ``<prefix>_s<seed>_<i>`` (i from 000); each patient gets its own sensor seed.
    """
    if isinstance(n, bool) or not float(n).is_integer() or n < 1:
        raise ParameterError(f"sample_cohort: n must be an integer >= 1, got {n!r}")
    if isinstance(seed, bool) or not float(seed).is_integer() or seed < 0:
        raise ParameterError(f"sample_cohort: seed must be an integer >= 0, got {seed!r}")
    n, seed = int(n), int(seed)
    rng = np.random.default_rng(seed)
    a, b = config.wall_beta_ab
    s_k, s_t = config.sigma_ln(config.stiffness_spread_factor), config.sigma_ln(config.time_spread_factor)
    s_e = config.sigma_ln(config.element_spread_factor)
    stiff = config.stiffness_median * np.exp(s_k * rng.standard_normal(n))
    time = config.time_median * np.exp(s_t * rng.standard_normal(n))
    elements = np.exp(s_e * rng.standard_normal((n, 4)))
    walls = config.wall_min_m + (config.wall_max_m - config.wall_min_m) * rng.beta(a, b, n)
    gains = rng.uniform(-config.max_gain_error, config.max_gain_error, n)
    hyst = rng.uniform(0.0, config.max_hysteresis_N, n)
    seeds = rng.integers(0, 2 ** 31 - 1, n)
    return [Patient(name=f"{config.name_prefix}_s{seed}_{i:03d}",
                    template_load_N=config.template_load_N,
                    stiffness_scale=float(stiff[i]), time_scale=float(time[i]),
                    element_stiffness_scales=tuple(float(v) for v in elements[i]),
                    wall_thickness_m=float(walls[i]), force_noise_N=config.force_noise_N,
                    contact_length_noise_m=config.contact_length_noise_m, seed=int(seeds[i]),
                    force_gain_error=float(gains[i]), force_hysteresis_N=float(hyst[i]),
                    hall_noise_m=config.hall_noise_m)
            for i in range(n)]
