"""The Table I chain as a continuum: creep compliance and backward-Euler internal variables.

Mapping (docs/models.md 2.7). A Table I row is the force/displacement chain of a 20 mm x 20 mm
specimen of height h0 compressed between frictionless platens (uniaxial stress), so its uniaxial
creep compliance is ``D(t) = (A0 / h0) * sum_i (1/E_i) (1 - exp(-t / tau_i))`` [1/Pa]: element i
of the continuum is a Kelvin-Voigt solid with Young's modulus ``M_i = E_i h0 / A0`` and
retardation time ``tau_i``. The material is isotropic with one Poisson's ratio nu for every
element (springs and dashpots alike), so each element's stiffness tensor is ``M_i C1`` with C1
the unit-modulus isotropic tensor of nu, and the shear creep compliance is ``2 (1 + nu) D(t)``.

Backward Euler on element i over a step dt (``sigma = M_i C1 (eps_i + tau_i d eps_i/dt)``)::

    eps_i(n+1) = a_i eps_i(n) + b_i C1^-1 sigma(n+1),
    a_i = tau_i / (dt + tau_i),    b_i = dt / (M_i (dt + tau_i)).

Summing the elements, ``eps(n+1) = h(n) + J_dt C1^-1 sigma(n+1)`` with the history strain
``h = sum_i a_i eps_i(n)`` and the step compliance ``J_dt = sum_i b_i``: one step is an elastic
problem of modulus ``1 / J_dt`` loaded by the history. The chain has no instantaneous spring,
but ``J_dt`` is finite for dt > 0, so no artificial glassy modulus is needed; as dt -> 0 the
step modulus grows like 1/dt (the dashpots), as dt -> inf it is the relaxed modulus.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from lapcam.models.errors import ParameterError
from lapcam.models.parameters import SPECIMEN_AREA_M2, VoigtChain


@dataclass(frozen=True)
class ContinuumChain:
    """Kelvin-Voigt elements in series as a continuum (moduli in Pa, retardation times in s)."""

    moduli_Pa: tuple[float, ...]
    tau_s: tuple[float, ...]
    nu: float

    def __post_init__(self):
        if not (isinstance(self.nu, (int, float)) and 0.0 <= self.nu < 0.5):
            raise ParameterError(f"Poisson's ratio nu must be in [0, 0.5), got {self.nu!r}")
        if len(self.moduli_Pa) != len(self.tau_s) or not self.moduli_Pa:
            raise ParameterError("ContinuumChain needs as many moduli as retardation times")
        for M, tau in zip(self.moduli_Pa, self.tau_s):
            if not (math.isfinite(M) and M > 0 and math.isfinite(tau) and tau > 0):
                raise ParameterError(f"ContinuumChain: moduli and retardation times must be "
                                     f"finite and > 0, got {M}, {tau}")

    @classmethod
    def from_specimen(cls, chain: VoigtChain, height_m: float, nu: float,
                      area_m2: float = SPECIMEN_AREA_M2) -> "ContinuumChain":
        """The continuum of a specimen chain (E_i [N/m] of a block of ``area_m2`` x
        ``height_m``)."""
        if not (isinstance(height_m, (int, float)) and math.isfinite(height_m) and height_m > 0):
            raise ParameterError(f"specimen height h0 must be a finite number > 0, got "
                                 f"{height_m!r}")
        moduli = tuple(E * height_m / area_m2 for E in chain.stiffness_N_per_m)
        return cls(moduli, tuple(chain.retardation_time_s), float(nu))

    def creep_compliance(self, t_s) -> np.ndarray:
        """Uniaxial creep compliance D(t) [1/Pa] (a unit stress step at t = 0)."""
        t = np.asarray(t_s, float)
        return sum((1.0 - np.exp(-t / tau)) / M for M, tau in zip(self.moduli_Pa, self.tau_s))

    def shear_creep_compliance(self, t_s) -> np.ndarray:
        return 2.0 * (1.0 + self.nu) * self.creep_compliance(t_s)

    @property
    def relaxed_modulus_Pa(self) -> float:
        return 1.0 / sum(1.0 / M for M in self.moduli_Pa)

    def step(self, dt_s: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Backward-Euler coefficients of one step: (a_i, b_i [1/Pa], J_dt = sum b_i)."""
        if not dt_s > 0:
            raise ParameterError(f"time step must be > 0, got {dt_s!r}")
        M, tau = np.array(self.moduli_Pa), np.array(self.tau_s)
        a = tau / (dt_s + tau)
        b = dt_s / (M * (dt_s + tau))
        return a, b, float(b.sum())


class ChainState:
    """Element strains (or any quantity linear in them) of every material point.

    ``values`` has shape (n_elements, *shape). :meth:`history` is ``h = sum_i a_i eps_i``;
    :meth:`update` advances the elements once the step's compliant part ``C1^-1 sigma`` (or,
    for a structure, the elastic response to the step's load at unit modulus) is known.
    """

    def __init__(self, material: ContinuumChain, shape):
        self.material = material
        self.values = np.zeros((len(material.moduli_Pa), *np.atleast_1d(shape)))

    def history(self, a: np.ndarray) -> np.ndarray:
        return np.tensordot(a, self.values, axes=1)

    def update(self, a: np.ndarray, b: np.ndarray, unit_response: np.ndarray) -> np.ndarray:
        """``eps_i <- a_i eps_i + b_i * unit_response``; returns the total ``sum_i eps_i``."""
        extra = (1,) * (self.values.ndim - 1)
        self.values = a.reshape(-1, *extra) * self.values \
            + b.reshape(-1, *extra) * unit_response[None, ...]
        return self.values.sum(axis=0)

    def total(self) -> np.ndarray:
        return self.values.sum(axis=0)
