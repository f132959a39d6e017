"""The tissue chain at a normal force (models.parameters.tissue_at_load): interpolation inside
the table, the nearest row outside it, and the flags and warning that say so.

References: the interpolation is checked against compliance and retardation time computed by
hand from the rows (linear in load, element by element); outside the table the chain must be
the nearest row's exactly (the rule holds it, nothing is computed).
"""

from __future__ import annotations

import logging
import math

import pytest
from lapcam.models.errors import ParameterError
from lapcam.models.parameters import (
    EXTRAPOLATION_RULE,
    VoigtChain,
    chain_for_load,
    extrapolated_loads,
    table1,
    tissue_at_load,
    warn_extrapolated,
)

# Two rows unlike Table I: compliance and tau both change with load.
ROWS = {1.0: VoigtChain.from_tau((2.0e4, 5.0e3), (0.05, 4.0)),
        4.0: VoigtChain.from_tau((1.0e4, 2.5e3), (0.02, 8.0))}


def test_inside_the_table_compliance_and_tau_are_linear_in_load():
    t = tissue_at_load(2.5, ROWS)             # halfway
    assert not t.extrapolated and t.from_load_N == 2.5
    for i, (E1, E4) in enumerate(zip(ROWS[1.0].stiffness_N_per_m, ROWS[4.0].stiffness_N_per_m)):
        expected_compliance = 0.5 / E1 + 0.5 / E4
        assert 1.0 / t.chain.stiffness_N_per_m[i] == pytest.approx(expected_compliance, rel=1e-12)
    assert t.chain.retardation_time_s == pytest.approx((0.035, 6.0), rel=1e-12)


@pytest.mark.parametrize("load,nearest", [(0.5, 1.0), (0.01, 1.0), (5.0, 4.0), (6.0, 4.0)])
def test_outside_the_table_the_nearest_row_is_used_and_flagged(load, nearest):
    t = tissue_at_load(load, ROWS)
    assert t.extrapolated and t.from_load_N == nearest and t.load_N == load
    assert t.chain == ROWS[nearest]
    assert chain_for_load(load, ROWS) == ROWS[nearest]


def test_the_table_edges_are_covered():
    for load in (1.0, 4.0):
        t = tissue_at_load(load, ROWS)
        assert not t.extrapolated
        assert t.chain.stiffness_N_per_m == pytest.approx(ROWS[load].stiffness_N_per_m, rel=1e-12)


def test_a_single_row_table_serves_every_load():
    one = {2.0: ROWS[1.0]}
    assert not tissue_at_load(2.0, one).extrapolated
    for load in (0.5, 5.0):
        t = tissue_at_load(load, one)
        assert t.extrapolated and t.from_load_N == 2.0 and t.chain == ROWS[1.0]


def test_table1_covers_the_pipeline_loads():
    """The bundled data (Table I, 0.5-6 N) covers every force the stages ask for: nothing is
    extrapolated on it, so its outputs do not change with the rule."""
    needed = [0.5, 1.0, 2.0, 3.0, 4.0, 5.0]
    assert extrapolated_loads(needed, table1()) == []
    assert extrapolated_loads([7.0, 0.2, 7.0], table1()) == [0.2, 7.0]


@pytest.mark.parametrize("bad", [math.nan, -1.0, 0.0, math.inf, "two", None])
def test_a_load_that_is_not_a_positive_force_is_refused(bad):
    with pytest.raises(ParameterError, match="nominal load"):
        tissue_at_load(bad, ROWS)


def test_rows_of_different_element_counts_are_refused():
    mixed = {1.0: ROWS[1.0], 2.0: VoigtChain((1e4,), (1e3,))}
    with pytest.raises(ParameterError, match="different numbers of elements"):
        tissue_at_load(1.5, mixed)


def test_one_warning_names_the_forces_and_the_rule(caplog):
    log = logging.getLogger("lapcam.test")
    with caplog.at_level(logging.WARNING, logger="lapcam.test"):
        outside = warn_extrapolated(log, "operating points", [0.5, 2.0, 5.0, 0.5], ROWS)
    assert outside == [0.5, 5.0]
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    text = warnings[0].getMessage()
    assert text.startswith("operating points: tissue needed at 0.5, 5 N, outside the fitted "
                           "loads 1, 4 N; 0.5 N takes the 1 N row, 5 N takes the 4 N row")
    assert EXTRAPOLATION_RULE in text and "flagged tissue_extrapolated" in text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="lapcam.test"):
        assert warn_extrapolated(log, "operating points", [1.0, 2.0], ROWS) == []
    assert not caplog.records


def test_a_load_without_the_needed_chain_is_refused_not_interpolated(tmp_path):
    """A parameters.csv whose 2 N load has the 1-3 element chains but no 4-element one: the
    2 N chain would be interpolated between 1 and 4 N in silence, replacing its own data."""
    import pandas as pd
    from lapcam.models.errors import DataError
    from lapcam.models.parameters import read_fitted_parameters
    rows = []
    for load in (1.0, 2.0, 4.0):
        for n in range(1, 5 if load != 2.0 else 4):
            row = {"load_N": load, "n_elements": n}
            for i in range(1, 5):
                row[f"E{i}_N_per_m"] = 1000.0 * i if i <= n else float("nan")
                row[f"eta{i}_Ns_per_m"] = 100.0 * i if i <= n else float("nan")
            rows.append(row)
    path = tmp_path / "parameters.csv"
    pd.DataFrame(rows).to_csv(path, index=False)
    with pytest.raises(DataError, match=r"load 2 N has rows with n_elements \[1, 2, 3\] but none "
                                        r"with 4; expected the 4-element chain of every load"):
        read_fitted_parameters(path)
    assert sorted(read_fitted_parameters(path, n_elements=3)) == [1.0, 2.0, 4.0]
