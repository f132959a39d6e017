"""The creep specimen model (docs/models.md 2.1) against the closed form of Eq. (1)."""

import numpy as np
import pytest
from lapcam.models.base import simulate
from lapcam.models.errors import ParameterError
from lapcam.models.parameters import VoigtChain, table1
from lapcam.models.specimen import build_creep_specimen

TABLE1 = table1()


@pytest.mark.parametrize("load_N", sorted(TABLE1))
def test_step_response_is_eq1_for_every_table1_row(load_N):
    chain = TABLE1[load_N]
    model = build_creep_specimen(chain)
    t = np.linspace(0.0, 20.0, 401)
    result = simulate(model, t, lambda _t: [load_N], rtol=1e-10, atol=1e-12)
    reference = chain.creep_m(load_N, t)
    # CVODES at rtol 1e-10 / atol 1e-12 mm: the integration error is ~1e-9 of the final value;
    # 1e-6 leaves room for error accumulation over the 10 s time constant, nothing more.
    assert np.max(np.abs(result["specimen.d"] - reference)) / reference[-1] < 1e-6


def test_states_are_element_deflections_in_mm():
    chain = TABLE1[3.0]
    model = build_creep_specimen(chain)
    assert [v.unit for v in model.states] == ["mm"] * 4
    t = np.array([0.0, 200.0])  # 20 times the slowest retardation time: every element settled
    result = simulate(model, t, lambda _t: [3.0])
    for i, E in enumerate(chain.stiffness_N_per_m, start=1):
        # static deflection of element i: F / E_i [m] = 1000 F / E_i [mm]; exp(-20) ~ 2e-9
        assert result[f"specimen.u{i}"][-1] == pytest.approx(1e3 * 3.0 / E, rel=1e-7)


def test_unloading_recovers_by_superposition():
    """Load F on [0, t1), then 0: the linear chain gives d(t) = creep(t) - creep(t - t1)."""
    chain = TABLE1[2.0]
    model = build_creep_specimen(chain)
    t1 = 5.0
    # Two integrations, loaded then unloaded from the state reached at t1 (simulate's CVODES run
    # does not restart at an input step inside its grid: it fails its error test there).
    t_on, t_off = np.linspace(0.0, t1, 201), np.linspace(t1, 20.0, 601)
    on = simulate(model, t_on, lambda _s: [2.0], rtol=1e-10, atol=1e-12)
    x1 = [on[v.name][-1] for v in model.states]
    off = simulate(model, t_off, lambda _s: [0.0], x0=x1, rtol=1e-10, atol=1e-12)
    t = np.concatenate([t_on, t_off[1:]])
    result = {"specimen.d": np.concatenate([on["specimen.d"], off["specimen.d"][1:]])}
    reference = chain.creep_m(2.0, t) - np.where(t >= t1, chain.creep_m(2.0, np.maximum(t - t1, 0)), 0)
    # same integration accuracy as above
    assert np.max(np.abs(result["specimen.d"] - reference)) / chain.creep_m(2.0, t1) < 1e-6


def test_variables_names_units_and_ranges():
    model = build_creep_specimen(TABLE1[2.0])
    assert [v.name for v in model.inputs] == ["specimen.F"]
    assert [v.name for v in model.outputs] == ["specimen.d"]
    assert [v.name for v in model.parameters] == [f"specimen.E{i}" for i in range(1, 5)] + \
        [f"specimen.eta{i}" for i in range(1, 5)]
    assert {v.unit for v in model.parameters[:4]} == {"N/m"}
    assert {v.unit for v in model.parameters[4:]} == {"N.s/m"}
    assert all(v.min > 0 for v in model.parameters)
    assert [v.start for v in model.parameters] == list(TABLE1[2.0].stiffness_N_per_m) + \
        list(TABLE1[2.0].viscosity_Ns_per_m)


def test_element_count_follows_the_chain():
    chain = VoigtChain((1000.0, 2000.0), (10.0, 400.0))
    model = build_creep_specimen(chain)
    t = np.linspace(0, 2, 41)
    result = simulate(model, t, lambda _t: [1.0], rtol=1e-10, atol=1e-12)
    assert model.x.numel() == 2
    # accuracy as in the Table I test
    assert np.max(np.abs(result["specimen.d"] - chain.creep_m(1.0, t))) / chain.creep_m(1.0, 2) < 1e-6


def test_rejects_a_non_chain():
    with pytest.raises(ParameterError, match="VoigtChain"):
        build_creep_specimen({"E": [1.0]})
