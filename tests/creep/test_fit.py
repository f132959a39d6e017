"""Tests of the `fit` stage: Voigt chains (Eq. 1) fitted to pooled creep tests.

References are independent of the fit: the closed form of Eq. (1) (VoigtChain.creep_m), the
generating parameters of synthetic data (generate_creep_frame), a direct sum of squares over
every reading, and scipy.optimize.curve_fit's covariance.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from lapcam.models.errors import DataError, FitError, ParameterError
from lapcam.models.parameters import VoigtChain, read_fitted_parameters, table1
from lapcam.pipeline import cli
from lapcam.pipeline.config import load_section
from lapcam.pipeline.creep.fit import (
    VALUE_DIGITS,
    FitConfig,
    _intervals,
    _polish,
    _Problem,
    _search_box,
    creep_model_functions,
    deviation_pct,
    fit_store,
    fit_tests,
    pool_tests,
    quality_problems,
)
from lapcam.pipeline.creep.store import CreepTest, write_store
from lapcam.pipeline.creep.synthetic import (
    CreepDataConfig,
    bundled_creep_frame,
    generate_creep_frame,
)
from lapcam.pipeline.stages.fit import write_outputs
from scipy import optimize

PARAMS = Path(__file__).resolve().parents[2] / "params.yaml"
#: The paper's agreement figure (Section V): fitted curve within 5 % of the reference curve.
PAPER_AGREEMENT = 0.05
T_CHECK = np.linspace(0.0, 20.0, 4001)


def frame_to_tests(frame: pd.DataFrame) -> list[CreepTest]:
    """Raw creep frame (mm) -> CreepTest list (SI), as `ingest` stores them."""
    return [CreepTest(load_N=float(load), specimen=str(specimen), repeat=int(repeat),
                      time_s=g["time_s"].to_numpy(), displacement_m=g["displacement_mm"].to_numpy() * 1e-3)
            for (load, specimen, repeat), g in frame.groupby(["load_N", "specimen", "repeat"], sort=True)]


def deviation_from(chain: VoigtChain, fitted: VoigtChain, load_N: float) -> float:
    """Max |fitted - reference| over 0-20 s divided by the reference's final displacement."""
    reference = chain.creep_m(load_N, T_CHECK)
    return float(np.max(np.abs(fitted.creep_m(load_N, T_CHECK) - reference)) / reference[-1])


@pytest.fixture(scope="module")
def bundled_tests():
    """The bundled data set exactly as `lapcam make-creep-data` makes it from params.yaml."""
    c = load_section(PARAMS, "make_creep_data", CreepDataConfig)
    frame = bundled_creep_frame(c)
    return frame_to_tests(frame)


@pytest.fixture(scope="module")
def bundled_fit(bundled_tests):
    return fit_tests(bundled_tests, load_section(PARAMS, "fit", FitConfig))


def test_casadi_model_is_eq1_with_exact_jacobian():
    # Reference: the closed form of Eq. (1) (VoigtChain.creep_m) and central differences.
    chain = table1()[2.0]
    t = np.linspace(0.0, 20.0, 401)
    with_jac, value = creep_model_functions(4, t.size)
    p = np.r_[np.log(1.0 / np.array(chain.stiffness_N_per_m)), np.log(chain.retardation_time_s)]
    d, jac = with_jac(p, t, 2.0)
    np.testing.assert_allclose(np.asarray(d).ravel(), chain.creep_m(2.0, t), rtol=1e-13, atol=1e-18)
    np.testing.assert_allclose(np.asarray(value(p, t, 2.0)).ravel(), chain.creep_m(2.0, t),
                               rtol=1e-13, atol=1e-18)
    h = 1e-5
    for j in range(8):
        e = np.zeros(8)
        e[j] = h
        fd = (np.asarray(value(p + e, t, 2.0)) - np.asarray(value(p - e, t, 2.0))).ravel() / (2 * h)
        # central differences in ln(parameter): truncation ~h^2 = 1e-10 relative, rounding
        # ~eps/h = 2e-11 relative to d (~1e-3 m): 1e-7 relative / 1e-12 m absolute is ample
        np.testing.assert_allclose(np.asarray(jac)[:, j], fd, rtol=1e-7, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# (a) the bundled data reproduce Table I's curves
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("load_N", sorted(table1()))
def test_bundled_four_element_curve_within_5_percent_of_table1(bundled_fit, load_N):
    fitted = bundled_fit.loads[load_N].fits[4].chain
    assert fitted.n_elements == 4
    assert deviation_from(table1()[load_N], fitted, load_N) < PAPER_AGREEMENT


def test_bundled_data_passes_the_quality_gate_with_margin(bundled_fit):
    """The default limits of params.yaml keep the bundled data well inside the gate: every
    load's running-mean deviation below a quarter of the limit, records 4 x the minimum."""
    config = load_section(PARAMS, "fit", FitConfig)
    assert quality_problems(bundled_fit, config) == []
    for load, lf in bundled_fit.loads.items():
        _, running, _ = deviation_pct(lf, config.max_elements)
        assert running < config.max_deviation_running_mean_pct_of_final / 4, load
        assert lf.data.duration_s >= 4 * config.min_duration_s


def test_bundled_fit_orders_elements_and_reports_every_chain(bundled_fit):
    assert sorted(bundled_fit.loads) == sorted(table1())
    for lf in bundled_fit.loads.values():
        assert sorted(lf.fits) == [1, 2, 3, 4]
        for fit in lf.fits.values():
            taus = fit.chain.retardation_time_s
            assert list(taus) == sorted(taus)
            assert all(E > 0 for E in fit.chain.stiffness_N_per_m)


def test_bundled_information_criteria_reject_the_one_element_chain(bundled_fit):
    # Table I has retardation times from 0.03 s to 10 s: a single exponential cannot follow
    # both, so AIC and BIC must prefer at least two elements at every load.
    for lf in bundled_fit.loads.values():
        assert min(lf.fits, key=lambda n: lf.fits[n].bic) >= 2
        assert lf.fits[2].aic < lf.fits[1].aic


def test_slow_element_is_recovered_with_its_interval(bundled_fit):
    # Element 4 (tau 10 s, E 9.8 kN/m at 1-6 N) is the slowest: it must come out as the last
    # element of the three- and four-element fits with tau within 20 % of Table I (the
    # specimen scatter of tau is 10 %, of compliance 20 %, over 5 specimens) and a finite interval.
    for load, lf in bundled_fit.loads.items():
        truth = table1()[load].sorted_by_retardation()
        fit = lf.fits[3]
        assert fit.chain.retardation_time_s[-1] == pytest.approx(truth.retardation_time_s[-1], rel=0.2)
        assert fit.chain.stiffness_N_per_m[-1] == pytest.approx(truth.stiffness_N_per_m[-1], rel=0.2)
        low, high = fit.intervals["tau3_s"]
        assert 0 < low < fit.chain.retardation_time_s[-1] < high < math.inf


def test_pooled_rss_equals_direct_sum_over_every_reading(bundled_tests, bundled_fit):
    # The fit groups readings at equal times (w (ybar - d)^2 + within-group sum of squares);
    # the reference sums (y - d)^2 over every reading of every test directly.
    load = 2.0
    fit = bundled_fit.loads[load].fits[4]
    direct = sum(float(np.sum((t.displacement_m - fit.chain.creep_m(load, t.time_s)) ** 2))
                 for t in bundled_tests if t.load_N == load)
    assert fit.rss_m2 == pytest.approx(direct, rel=1e-9)   # rounding of two summation orders
    assert fit.n_samples == sum(t.time_s.size for t in bundled_tests if t.load_N == load)


# ---------------------------------------------------------------------------------------------
# (b) other random parameter sets, same generator
# ---------------------------------------------------------------------------------------------

def random_chains(seed: int) -> dict[float, VoigtChain]:
    """Four-element chains at the Table I loads: tau log-uniform over 0.02-10 s, compliances
    log-uniform so that each element takes 10-40 % of a static creep of 0.1-1 mm per N."""
    rng = np.random.default_rng(seed)
    chains = {}
    for load in sorted(table1()):
        tau = np.exp(rng.uniform(np.log(0.02), np.log(10.0), 4))
        share = rng.uniform(0.1, 0.4, 4)
        compliance = share / share.sum() * np.exp(rng.uniform(np.log(1e-4), np.log(1e-3)))
        chains[load] = VoigtChain.from_tau(tuple(1.0 / compliance), tuple(tau))
    return chains


@pytest.mark.parametrize("seed", [11, 22, 33])
def test_random_parameter_sets_within_5_percent(seed):
    chains = random_chains(seed)
    frame = generate_creep_frame(chains, seed=seed + 1000)
    result = fit_tests(frame_to_tests(frame), FitConfig(), elements=(4,))
    for load, chain in chains.items():
        fitted = result.loads[load].fits[4].chain
        assert deviation_from(chain, fitted, load) < PAPER_AGREEMENT, (load, chain)


# ---------------------------------------------------------------------------------------------
# (c) noiseless data recover the parameters; intervals; identifiability
# ---------------------------------------------------------------------------------------------

def noiseless_tests(chain: VoigtChain, load_N: float, n_tests: int = 2) -> list[CreepTest]:
    t = np.arange(3001) / 150.0
    return [CreepTest(load_N, f"S{k}", 1, t, chain.creep_m(load_N, t)) for k in range(n_tests)]


@pytest.mark.parametrize("E, tau", [
    ((12e3, 4e3, 9e3), (0.03, 0.3, 3.0)),
    ((15e3, 3e3, 6e3, 10e3), (0.02, 0.2, 1.5, 8.0)),
])
def test_noiseless_well_separated_chain_recovers_parameters(E, tau):
    truth = VoigtChain.from_tau(E, tau)
    load = 2.0
    result = fit_tests(noiseless_tests(truth, load), FitConfig(), elements=(len(E),))
    fitted = result.loads[load].fits[len(E)].chain
    # Noiseless data: the least-squares optimum is the truth; 1e-4 allows for the solver's
    # stopping tolerance in the (poorly conditioned, cond ~1e9) four-exponential problem.
    np.testing.assert_allclose(fitted.stiffness_N_per_m, E, rtol=1e-4)
    np.testing.assert_allclose(fitted.retardation_time_s, tau, rtol=1e-4)


def test_one_element_interval_matches_curve_fit_covariance():
    # White noise on one exponential, two tests. Independent reference: scipy curve_fit on every
    # reading in (c, tau); its pcov = s^2 (J^T J)^-1 gives sd(ln c) = sd(c)/c to first order.
    rng = np.random.default_rng(5)
    truth = VoigtChain.from_tau((2000.0,), (0.2,))
    load = 1.0
    t = np.arange(3001) / 150.0
    tests = [CreepTest(load, f"S{k}", 1, t, truth.creep_m(load, t) + rng.normal(0, 2e-5, t.size))
             for k in range(2)]
    fit = fit_tests(tests, FitConfig(), elements=(1,)).loads[load].fits[1]
    t_all = np.concatenate([x.time_s for x in tests])
    y_all = np.concatenate([x.displacement_m for x in tests])

    def model(tt, c_mm_per_N, tau_s):
        return load * c_mm_per_N * 1e-3 * (1 - np.exp(-tt / tau_s))

    popt, pcov = optimize.curve_fit(model, t_all, y_all, p0=(0.4, 0.3))
    # Same optimum: both minimise the same pooled sum of squares.
    assert 1.0 / fit.chain.stiffness_N_per_m[0] * 1e3 == pytest.approx(popt[0], rel=1e-6)
    assert fit.chain.retardation_time_s[0] == pytest.approx(popt[1], rel=1e-6)
    q = 1.959963984540054 * (1 + 1e-4)  # t quantile with 6000 dof is 1.96 to 1e-4
    for name, value, sd in (("E1_N_per_m", popt[0], np.sqrt(pcov[0, 0])),
                            ("tau1_s", popt[1], np.sqrt(pcov[1, 1]))):
        low, high = fit.intervals[name]
        half_log = math.log(high / low) / 2
        # Delta method: sd(ln x) = sd(x) / x; agreement to 1 % (second-order terms, q rounding).
        assert half_log / q == pytest.approx(sd / value, rel=1e-2)


def test_singular_jacobian_gives_infinite_intervals_and_a_reason():
    # Two identical columns (equal taus): the sum of compliances is identifiable, each one not.
    rng = np.random.default_rng(0)
    col = rng.normal(size=200)
    jac = np.column_stack([col, col, rng.normal(size=200), rng.normal(size=200)])
    p = np.log([1e-4, 1e-4, 0.1, 0.1])
    intervals, cond, notes = _intervals(p, jac, 1e-6, 2, 0.95, 196, np.zeros(4, bool))
    for name in ("E1_N_per_m", "E2_N_per_m", "eta1_Ns_per_m", "eta2_Ns_per_m"):
        assert intervals[name][1] == math.inf, name
    # ln tau (columns 3, 4) are independent, well-determined directions: finite intervals.
    assert all(math.isfinite(v) and v > 0 for v in intervals["tau1_s"] + intervals["tau2_s"])
    assert any("singular" in note for note in notes)


def test_equal_retardation_times_do_not_crash_and_are_flagged():
    # Table I at 2 N: elements 2 and 3 have tau 0.0856 s each. The fit must finish, follow the
    # curve (noise 0.1 % of the final displacement) and say that some element is not
    # identifiable (infinite, NaN or factor > 10 intervals, with a note).
    load = 2.0
    truth = table1()[load]
    rng = np.random.default_rng(3)
    t = np.arange(3001) / 150.0
    tests = [CreepTest(load, f"S{k}", 1, t, truth.creep_m(load, t) + rng.normal(0, 1.4e-6, t.size))
             for k in range(3)]
    fit = fit_tests(tests, FitConfig(), elements=(4,)).loads[load].fits[4]
    assert deviation_from(truth, fit.chain, load) < 0.01   # 10 x the noise level
    assert fit.notes
    widths = [fit.intervals[f"E{i}_N_per_m"] for i in range(1, 5)]
    assert any(not (0 < lo and hi <= 10 * lo) for lo, hi in widths)


# ---------------------------------------------------------------------------------------------
# (d) bad input
# ---------------------------------------------------------------------------------------------

def test_missing_store_is_a_data_error(tmp_path):
    with pytest.raises(DataError, match="no such creep store"):
        fit_store(tmp_path / "nothing.h5")


def test_store_with_one_test_is_a_data_error(tmp_path):
    t = np.arange(301) / 150.0
    store = tmp_path / "one.h5"
    write_store(store, [CreepTest(1.0, "S1", 1, t, table1()[1.0].creep_m(1.0, t))])
    with pytest.raises(DataError, match=r"load 1 N has 1 test\(s\).*at least 2") as info:
        fit_store(store)
    assert str(store) in str(info.value)


def test_cli_reports_bad_store_in_one_line(tmp_path, capsys):
    status = cli.main(["fit", "--data", str(tmp_path / "missing.h5"), "--out", str(tmp_path / "o")])
    assert status == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lapcam fit: error:" in err[0] and "missing.h5" in err[0]
    assert not (tmp_path / "o").exists()


def test_negative_creep_is_a_fit_error():
    t = np.arange(301) / 150.0
    chain = table1()[1.0]
    tests = [CreepTest(1.0, f"S{k}", 1, t, -chain.creep_m(1.0, t)) for k in range(2)]
    with pytest.raises(FitError, match="must be positive"):
        fit_tests(tests)


@pytest.mark.parametrize("bad", [{"max_elements": 5}, {"max_elements": 0},
                                 {"confidence_level": 1.5}, {"tau_start_min_s": -1.0},
                                 {"no_such_key": 1}])
def test_bad_fit_parameters_are_parameter_errors(tmp_path, bad):
    params = tmp_path / "params.yaml"
    params.write_text("fit:\n" + "".join(f"  {k}: {v}\n" for k, v in bad.items()))
    with pytest.raises(ParameterError):
        load_section(params, "fit", FitConfig)


def test_non_shared_time_grids_pool_every_reading():
    # Tests on different time bases: no grouping possible, every reading is its own group.
    chain = VoigtChain.from_tau((5e3, 8e3), (0.05, 2.0))
    tests = [CreepTest(1.0, "S1", 1, np.arange(1501) / 75.0, chain.creep_m(1.0, np.arange(1501) / 75.0)),
             CreepTest(1.0, "S2", 1, (np.arange(1501) + 0.5) / 75.0,
                       chain.creep_m(1.0, (np.arange(1501) + 0.5) / 75.0))]
    data = pool_tests(tests)
    assert data.time_s.size == 3002 and data.within_ss_m2 == 0.0
    fit = fit_tests(tests, elements=(2,)).loads[1.0].fits[2]
    # Noiseless: recovers the truth (tolerance: solver stopping, cond ~1e5 problem).
    np.testing.assert_allclose(fit.chain.retardation_time_s, (0.05, 2.0), rtol=1e-5)


# ---------------------------------------------------------------------------------------------
# Outputs and the stage
# ---------------------------------------------------------------------------------------------

def test_outputs_round_trip_through_read_fitted_parameters(bundled_fit, tmp_path):
    out = tmp_path / "fit"
    write_outputs(bundled_fit, out)
    chains = read_fitted_parameters(out / "parameters.csv", n_elements=4)
    assert sorted(chains) == sorted(bundled_fit.loads)
    for load, chain in chains.items():
        expected = bundled_fit.loads[load].fits[4].chain
        # parameters.csv keeps VALUE_DIGITS significant digits: the fit's values rounded so
        for name in ("stiffness_N_per_m", "viscosity_Ns_per_m"):
            written = [float(f"{v:.{VALUE_DIGITS}g}") for v in getattr(expected, name)]
            assert list(getattr(chain, name)) == written, name

    frame = pd.read_csv(out / "parameters.csv")
    values = ([f"E{i}_N_per_m" for i in range(1, 5)] + [f"eta{i}_Ns_per_m" for i in range(1, 5)]
              + [f"tau{i}_s" for i in range(1, 5)])
    assert list(frame.columns) == (["load_N", "n_elements"] + values
                                   + [f"{c}_ci_{s}" for c in values for s in ("low", "high")]
                                   + ["aic", "bic", "rms_mm"])
    assert len(frame) == 7 * 4
    one = frame[frame["n_elements"] == 1]
    assert one["E2_N_per_m"].isna().all() and one["tau4_s"].isna().all()
    assert (one["E1_N_per_m_ci_low"] < one["E1_N_per_m"]).all()
    assert (one["E1_N_per_m"] < one["E1_N_per_m_ci_high"]).all()
    # eta = E * tau in every row (three columns written separately, each rounded to VALUE_DIGITS
    # significant digits: at most half a unit of the last digit, 0.5e-6 relative at 7, each)
    four = frame[frame["n_elements"] == 4]
    np.testing.assert_allclose(four["eta1_Ns_per_m"], four["E1_N_per_m"] * four["tau1_s"],
                               rtol=3 * 0.5 * 10.0 ** (1 - VALUE_DIGITS))

    metrics = json.loads((out / "metrics.json").read_text())
    assert "fit_time_s" not in metrics   # a wall time: the stage's timing file, not an output
    for load in ("0.5", "1", "2", "3", "4", "5", "6"):
        entry = metrics["loads"][load]
        assert entry["n_samples"] == 25 * 3001
        assert entry["max_deviation_pct_of_final"] > 0 and entry["rms_mm"] > 0
    for name in ("creep_fit.png", "residuals.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.glob("*.tmp"))


def test_stage_runs_from_the_command_line(bundled_tests, tmp_path):
    store = tmp_path / "creep.h5"
    write_store(store, [t for t in bundled_tests if t.load_N in (1.0, 4.0)])
    params = tmp_path / "params.yaml"
    params.write_text("fit:\n  max_elements: 2\n")
    out = tmp_path / "new" / "fit"
    assert cli.main(["fit", "--data", str(store), "--out", str(out), "--params", str(params)]) == 0
    frame = pd.read_csv(out / "parameters.csv")
    assert sorted(set(frame["load_N"])) == [1.0, 4.0] and sorted(set(frame["n_elements"])) == [1, 2]
    assert frame["E3_N_per_m"].isna().all()
    assert set(json.loads((out / "metrics.json").read_text())["loads"]) == {"1", "4"}


def test_the_stage_writes_only_where_it_is_told(bundled_tests, tmp_path, capsys):
    """The fit writes inside --out and, only when given, --timings: a file named `timings`
    beside --out is left alone; a --timings that is a file is one line before any fitting."""
    store = tmp_path / "creep.h5"
    write_store(store, [t for t in bundled_tests if t.load_N == 1.0])
    params = tmp_path / "params.yaml"
    params.write_text("fit:\n  max_elements: 2\n")
    (tmp_path / "timings").write_text("a file of the user's\n")
    out = tmp_path / "fit"
    argv = ["fit", "--data", str(store), "--out", str(out), "--params", str(params)]
    before = sorted(p.name for p in tmp_path.iterdir())
    assert cli.main(argv) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(before + ["fit"])
    assert (tmp_path / "timings").read_text() == "a file of the user's\n"
    capsys.readouterr()
    assert cli.main(argv[:3] + ["--out", str(tmp_path / "fit2"), "--params", str(params),
                                "--timings", str(tmp_path / "timings")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"lapcam fit: error: --timings {tmp_path / 'timings'}: is a file; expected an output folder"
    assert not (tmp_path / "fit2").exists()
    assert cli.main(argv + ["--timings", str(tmp_path / "t")]) == 0
    assert json.loads((tmp_path / "t" / "fit.json").read_text())["fit_time_s"] > 0


def test_the_polish_reaches_one_minimum_from_nearby_starts(bundled_tests):
    """Levenberg-Marquardt's stops lay 1e-7 apart under two BLAS kernels (and up to 1e-2 from the
    minimum); the polish (Newton on the exact Hessian) from starts 1e-5 apart (relative) must meet
    at one point to far better (the two kernels' polished minima: 2.7e-11 apart), with every
    start's sum of squares lowered. 2 N, 4 elements: the worst-conditioned chain at that load."""
    tests = [t for t in bundled_tests if t.load_N == 2.0]
    data = pool_tests(tests)
    chain = fit_tests(tests).loads[2.0].fits[4].chain
    p = np.log(np.r_[1.0 / np.array(chain.stiffness_N_per_m), chain.retardation_time_s])
    final, lower, upper = _search_box(data, 4)
    problem = _Problem(data, 4, lower, upper, scale_m=final)
    rng = np.random.default_rng(7)
    polished = []
    for _ in range(3):
        start = p + 1e-5 * rng.standard_normal(p.size)
        q, f, converged = _polish(problem, start)
        assert converged
        assert f <= problem.objective(start)[0]
        polished.append(q)
    spread = np.max(np.abs(np.array(polished) - polished[0]))
    assert spread < 1e-9, spread
