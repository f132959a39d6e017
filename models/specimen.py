"""Creep specimen: Kelvin-Voigt elements in series under an input force (docs/models.md 2.1, Eq. 1).

Element i is a spring E_i [N/m] in parallel with a dashpot eta_i [N*s/m]; all elements carry the
force F [N]; the specimen's deflection is the sum of the element deflections:

    du_i/dt = (F - E_i u_i) / eta_i,        d = sum_i u_i.

Under a force step F at t = 0 (u_i(0) = 0) this is the paper's Eq. (1), typo corrected:
``d(t) = sum_i F/E_i * (1 - exp(-E_i t / eta_i))`` (:meth:`VoigtChain.creep_m`).

State scaling. Element deflections are 1e-5..1e-3 m. An FMU importer derives the absolute
tolerance of each state from its nominal (FMPy: ``atol = rtol * nominal``, rtol = 1e-5), and
many importers take the nominal as 1, which would be an absolute tolerance of 1e-5 m, about 8 %
of the deflection. The states are therefore the deflections in millimetres (unit "mm",
typical size 0.01..1): the same equations with u_i = 1000 * u_mm_i,

    du_mm_i/dt = (1000 F - E_i u_mm_i) / eta_i,    d = 1e-3 * sum_i u_mm_i   [m],

so an absolute tolerance of 1e-5 mm (10 nm) is what any importer's defaults give. Inputs,
parameters and outputs stay SI.
"""

from __future__ import annotations

import casadi as ca
from lapcam.models.base import ComponentModel, Variable, default_experiment
from lapcam.models.errors import ParameterError
from lapcam.models.parameters import VoigtChain

#: Declared range of the input force [N]: compression only (the creep test); Table I covers
#: 0.5..6 N, the linear chain is declared usable up to 10 N.
FORCE_RANGE_N = (0.0, 10.0)
#: Declared ranges of the chain parameters: strictly positive (a chain with E_i <= 0 or
#: eta_i <= 0 has no creep limit), bounds far outside the tissue values of Table I
#: (E 2.6e3..4.0e4 N/m, eta 1.1e2..1.1e5 N*s/m).
STIFFNESS_RANGE_N_PER_M = (1.0, 1.0e9)
VISCOSITY_RANGE_NS_PER_M = (1.0e-3, 1.0e9)
#: m -> state unit (mm)
_M_TO_STATE = 1.0e3


def build_creep_specimen(chain: VoigtChain, prefix: str = "specimen") -> ComponentModel:
    """The creep specimen of Section II (Fig. 1c, Eq. 1) with one state per Voigt element.

    Parameters
    ----------
    chain : VoigtChain
        Start values of ``<prefix>.E1..En`` [N/m] and ``<prefix>.eta1..etan`` [N*s/m];
        the chain's element count n sets the number of states (Table I: n = 4).
    prefix : str
        First part of every structured variable name (``specimen.F``).

    Returns
    -------
    ComponentModel
        Input ``F`` [N], parameters ``E_i`` [N/m] and ``eta_i`` [N*s/m], states ``u_i`` [mm]
        (element deflections, scaled as the module docstring explains), output ``d`` [m].
    """
    if not isinstance(chain, VoigtChain):
        raise ParameterError(f"build_creep_specimen needs a VoigtChain, got {type(chain).__name__}")
    n = chain.n_elements
    x = ca.SX.sym("u_mm", n)
    F = ca.SX.sym("F")
    E = ca.SX.sym("E", n)
    eta = ca.SX.sym("eta", n)
    ode = (_M_TO_STATE * F - E * x) / eta
    d = ca.sum1(x) / _M_TO_STATE

    states = tuple(
        Variable(f"{prefix}.u{i}", "mm",
                 f"deflection of Voigt element {i} (E{i} parallel to eta{i}), in mm so that an "
                 f"importer's default absolute tolerance fits it",
                 min=-1.0e3, max=1.0e3, start=0.0)
        for i in range(1, n + 1))
    # Under a compressive force (F >= 0) an element only compresses, u_i >= 0, but the ranges
    # stay symmetric: on unloading an importer's solver tries states slightly below 0 (CVode
    # at fmpy's defaults: down to -1.7e-5 mm), which is no fault worth a warning.
    inputs = (Variable(f"{prefix}.F", "N",
                       "compressive force on the specimen, carried by every element (Eq. 1)",
                       min=FORCE_RANGE_N[0], max=FORCE_RANGE_N[1], start=0.0),)
    parameters = tuple(
        Variable(f"{prefix}.E{i}", "N/m", f"spring stiffness of Voigt element {i} (Table I E{i})",
                 min=STIFFNESS_RANGE_N_PER_M[0], max=STIFFNESS_RANGE_N_PER_M[1],
                 start=chain.stiffness_N_per_m[i - 1])
        for i in range(1, n + 1)) + tuple(
        Variable(f"{prefix}.eta{i}", "N.s/m",
                 f"dashpot viscosity of Voigt element {i} (Table I eta{i}, read in kN*s/m)",
                 min=VISCOSITY_RANGE_NS_PER_M[0], max=VISCOSITY_RANGE_NS_PER_M[1],
                 start=chain.viscosity_Ns_per_m[i - 1])
        for i in range(1, n + 1))
    outputs = (Variable(f"{prefix}.d", "m", "specimen deflection, the sum of the element "
                        "deflections (Eq. 1)", min=-1.0, max=1.0),)
    return ComponentModel(
        name="CreepSpecimen", x=x, u=F, p=ca.vertcat(E, eta), ode=ode, y=d,
        states=states, inputs=inputs, parameters=parameters, outputs=outputs,
        description=f"Creep specimen: {n} Kelvin-Voigt elements in series under an input force "
                    f"(Eq. 1 of the seed paper); states in mm, everything else SI",
        # 20 s: the creep test's duration (Table I fits 20 s records)
        metadata={"default_experiment": default_experiment(20.0, 0.01)})
