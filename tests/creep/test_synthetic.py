"""The bundled creep data generator (stage bundled-data): shape, determinism, noise model.

References are independent of the generator: Eq. (1) is evaluated here from Table I's E_i and
eta_i directly (not through VoigtChain.creep_m), and statistics of the noise are compared with
the options that set them.
"""

from __future__ import annotations

import argparse
from importlib import resources

import numpy as np
import pandas as pd
import pytest
from lapcam.models.errors import ParameterError
from lapcam.models.parameters import table1
from lapcam.pipeline.creep.raw_format import RAW_COLUMNS
from lapcam.pipeline.creep.synthetic import generate_creep_frame, specimen_chains
from lapcam.pipeline.stages import make_creep_data as creep_data

SEED = 20180601
N_SAMPLES = 3001  # 20 s at 150 frames/s, both ends included


def eq1_mm(load_N, E_N_per_m, eta_Ns_per_m, t_s):
    """Eq. (1), typo corrected: d = sum F/E_i (1 - exp(-E_i t / eta_i)), returned in mm."""
    t = np.asarray(t_s, float)
    return 1e3 * sum(load_N / E * (1.0 - np.exp(-E * t / eta))
                     for E, eta in zip(E_N_per_m, eta_Ns_per_m))


@pytest.fixture(scope="module")
def bundled():
    """The bundled data set exactly as the stage makes it (default options, params seed)."""
    return generate_creep_frame(table1(), seed=SEED)


def curves(frame, load):
    """Displacement [mm] of every test at ``load`` as an array (tests x samples)."""
    part = frame[frame["load_N"] == load]
    return part["displacement_mm"].to_numpy().reshape(-1, N_SAMPLES)


def test_shape_columns_and_time_base(bundled):
    assert list(bundled.columns) == list(RAW_COLUMNS)
    assert len(bundled) == 5 * 7 * 5 * N_SAMPLES
    assert sorted(bundled["load_N"].unique()) == [0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    assert sorted(bundled["specimen"].unique()) == ["S1", "S2", "S3", "S4", "S5"]
    assert sorted(bundled["repeat"].unique()) == [1, 2, 3, 4, 5]
    assert bundled["repeat"].dtype == np.int64
    for (_, _, _), test in bundled.groupby(["load_N", "specimen", "repeat"]):
        # t = k / 150 exactly (the camera's frame clock); 1e-12 s is float rounding only.
        np.testing.assert_allclose(test["time_s"].to_numpy(), np.arange(N_SAMPLES) / 150.0,
                                   rtol=0, atol=1e-12)
    assert bundled["time_s"].iloc[N_SAMPLES - 1] == pytest.approx(20.0, abs=1e-12)


def test_deterministic_for_a_seed(bundled):
    again = generate_creep_frame(table1(), seed=SEED)
    pd.testing.assert_frame_equal(bundled, again)
    other = generate_creep_frame(table1(), seed=SEED + 1)
    assert not np.array_equal(other["displacement_mm"].to_numpy(),
                              bundled["displacement_mm"].to_numpy())


def test_readings_are_quantised_to_the_dial_division(bundled):
    steps = bundled["displacement_mm"].to_numpy() / 0.0254
    # Whole multiples of 0.0254 mm; 1e-9 of a division is float rounding of the product.
    np.testing.assert_allclose(steps, np.round(steps), rtol=0, atol=1e-9)


def test_without_scatter_and_noise_every_test_is_eq1_of_table1():
    frame = generate_creep_frame(table1(), seed=3, n_specimens=2, n_repeats=2,
                                 resolution_mm=0, reading_noise_mm=0, specimen_compliance_cv=0,
                                 specimen_tau_cv=0, repeat_amplitude_cv=0)
    with resources.files("lapcam.models").joinpath("table1_creep_parameters.csv").open() as fh:
        reference = pd.read_csv(fh, comment="#")  # Table I as printed (kN/m, kN*s/m)
    t = np.arange(N_SAMPLES) / 150.0
    for _, row in reference.iterrows():
        E = [row[f"E{i}_kN_per_m"] * 1e3 for i in range(1, 5)]      # kN/m -> N/m
        eta = [row[f"eta{i}"] * 1e3 for i in range(1, 5)]           # kN*s/m -> N*s/m
        expected = eq1_mm(row["load_N"], E, eta, t)
        # 1e-12 relative: two float evaluations of the same closed form.
        np.testing.assert_allclose(curves(frame, row["load_N"]),
                                   np.broadcast_to(expected, (4, N_SAMPLES)), rtol=1e-12, atol=0)


def test_specimen_factors_average_exactly_to_table1():
    chains = specimen_chains(table1(), seed=SEED)
    for load, mean_chain in table1().items():
        own = chains[load]
        assert len(own) == 5
        compliance = np.array([[1 / E for E in c.stiffness_N_per_m] for c in own])
        tau = np.array([c.retardation_time_s for c in own])
        # Normalised to mean 1 by construction; 1e-12 relative is float rounding.
        np.testing.assert_allclose(compliance.mean(axis=0),
                                   [1 / E for E in mean_chain.stiffness_N_per_m], rtol=1e-12)
        np.testing.assert_allclose(tau.mean(axis=0), mean_chain.retardation_time_s, rtol=1e-12)
        # The specimens really differ: the default 20 % scatter of 1/E_i leaves a sample
        # coefficient of variation well above 5 % for this seed (0.12-0.23 at 1 N).
        assert np.all(compliance.std(axis=0) / compliance.mean(axis=0) > 0.05)
    # The same tissue at every load: specimen factors do not depend on the load.
    ratio_1N = [c.stiffness_N_per_m[0] / table1()[1.0].stiffness_N_per_m[0] for c in chains[1.0]]
    ratio_6N = [c.stiffness_N_per_m[0] / table1()[6.0].stiffness_N_per_m[0] for c in chains[6.0]]
    np.testing.assert_allclose(ratio_1N, ratio_6N, rtol=1e-12)


@pytest.mark.parametrize("seed", [SEED, 1, 2, 3])
def test_mean_curve_without_noise_is_table1_within_1_percent(seed):
    """Mean over specimens and repeats vs Table I, noise and quantisation switched off.

    Compliance and repeat factors average exactly 1, so what remains is the second-order
    effect of the tau scatter (10 %): measured 0.13-0.38 % of the final displacement for these
    seeds. 1 % leaves the fit stage 4 % of the issue's 5 % band.
    """
    frame = generate_creep_frame(table1(), seed=seed, resolution_mm=0, reading_noise_mm=0)
    t = np.arange(N_SAMPLES) / 150.0
    for load, chain in table1().items():
        expected = eq1_mm(load, chain.stiffness_N_per_m, chain.viscosity_Ns_per_m, t)
        deviation = np.max(np.abs(curves(frame, load).mean(axis=0) - expected)) / expected[-1]
        assert deviation < 0.01, f"{load} N: mean curve deviates {deviation:.2%} from Table I"


def test_mean_curve_of_bundled_data_is_table1_within_2_percent(bundled):
    """The bundled data (noise and quantisation on), averaged over 25 tests and 0.5 s bins.

    Per sample, the noise (0.0127 mm reading noise and the 0.0254 mm quantisation, about
    0.015 mm together) over 25 tests leaves 0.003 mm, 2.6 % of the 0.114 mm final creep at
    0.5 N; averaged over 0.5 s (75 samples) it drops to 0.00034 mm, 0.3 %, and the binned
    mean must then be Table I's (binned the same way) within 2 % (measured: 0.71 % at 0.5 N,
    0.03-0.16 % at 1-6 N).
    """
    t = np.arange(N_SAMPLES) / 150.0
    for load, chain in table1().items():
        expected = eq1_mm(load, chain.stiffness_N_per_m, chain.viscosity_Ns_per_m, t)
        mean = curves(bundled, load).mean(axis=0)
        bins = lambda y: y[1:].reshape(-1, 75).mean(axis=1)  # 40 bins of 0.5 s  # noqa: E731
        deviation = np.max(np.abs(bins(mean) - bins(expected))) / expected[-1]
        assert deviation < 0.02, f"{load} N: binned mean deviates {deviation:.2%} from Table I"


def test_reading_noise_has_the_requested_sd():
    frame = generate_creep_frame(table1(), seed=11, resolution_mm=0, reading_noise_mm=0.0127,
                                 specimen_compliance_cv=0, specimen_tau_cv=0,
                                 repeat_amplitude_cv=0)
    t = np.arange(N_SAMPLES) / 150.0
    residuals = np.concatenate([
        (curves(frame, load) - eq1_mm(load, c.stiffness_N_per_m, c.viscosity_Ns_per_m, t)).ravel()
        for load, c in table1().items()])
    # 525175 samples: the sample sd has a relative standard error of 0.1 %; 1 % is 10 of them.
    assert residuals.std() == pytest.approx(0.0127, rel=0.01)
    assert abs(residuals.mean()) < 5 * 0.0127 / np.sqrt(residuals.size)  # 5 standard errors


def test_repeat_scatter_is_smaller_than_specimen_scatter():
    frame = generate_creep_frame(table1(), seed=SEED, resolution_mm=0, reading_noise_mm=0)
    final = frame[frame["time_s"] == frame["time_s"].max()]
    at_2N = final[final["load_N"] == 2.0].pivot(index="specimen", columns="repeat",
                                               values="displacement_mm")
    within = (at_2N.std(axis=1) / at_2N.mean(axis=1)).mean()   # repeat scatter
    between = at_2N.mean(axis=1).std() / at_2N.values.mean()   # specimen scatter
    # Defaults: 3 % per repeat against 20 % per element (about 10 % on the sum of 4 elements).
    assert 0.005 < within < 0.06
    assert between > 2 * within


@pytest.mark.parametrize("option, value", [("n_specimens", 0), ("n_repeats", 2.5),
                                           ("duration_s", -1.0), ("frame_rate_Hz", 0.0),
                                           ("reading_noise_mm", -0.01),
                                           ("specimen_compliance_cv", float("nan")),
                                           ("duration_s", "20 s"), ("n_specimens", "five"),
                                           ("n_repeats", True), ("seed", -1), ("seed", 1.5),
                                           ("reading_noise_mm", None)])
def test_bad_options_are_parameter_errors(option, value):
    with pytest.raises(ParameterError, match=option):
        generate_creep_frame(table1(), **{"seed": 1, option: value})


def test_stage_writes_one_csv_per_specimen_and_load(tmp_path, capsys):
    params = tmp_path / "params.yaml"
    params.write_text("make_creep_data:\n  seed: 7\n  n_specimens: 2\n  n_repeats: 3\n"
                      "  duration_s: 1.0\n")
    out = tmp_path / "raw"
    rc = creep_data.run(argparse.Namespace(out=out, params=params))
    assert rc == 0
    files = sorted(p.name for p in out.iterdir())
    expected_names = sorted(f"S{s}_load_{name}N.csv" for s in (1, 2)
                            for name in ("0p5", "1", "2", "3", "4", "5", "6"))
    assert files == expected_names  # and no temporary files left behind
    printed = capsys.readouterr().out
    assert f"wrote {out / 'S1_load_0p5N.csv'} (3 tests, 453 rows)" in printed
    assert "14 files, 42 tests, 7 loads" in printed
    reference = generate_creep_frame(table1(), seed=7, n_specimens=2, n_repeats=3, duration_s=1.0)
    back = pd.read_csv(out / "S2_load_0p5N.csv", dtype={"specimen": str})
    assert list(back.columns) == list(RAW_COLUMNS)
    expected = reference[(reference["specimen"] == "S2") & (reference["load_N"] == 0.5)]
    # Written with 6 decimals: up to 5e-7 of rounding in s and mm.
    np.testing.assert_allclose(back[["time_s", "displacement_mm", "load_N"]].to_numpy(),
                               expected[["time_s", "displacement_mm", "load_N"]].to_numpy(),
                               rtol=0, atol=5e-7)
    assert back["repeat"].tolist() == expected["repeat"].tolist()


def test_unknown_params_key_is_an_error(tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text("make_creep_data:\n  seed: 7\n  noise_mm: 0.01\n")
    with pytest.raises(ParameterError, match="noise_mm"):
        creep_data.run(argparse.Namespace(out=tmp_path / "raw", params=params))
    assert not (tmp_path / "raw").exists()


@pytest.mark.parametrize("text, expected", [
    ("make_creep_data:\n  duration_s: 20 s\n",
     "make_creep_data.duration_s: expected a number, got the text '20 s'"),
    ("make_creep_data:\n  seed: seven\n",
     "make_creep_data.seed: expected a whole number, got the text 'seven'"),
])
def test_stage_names_the_params_file_and_section_in_one_line(tmp_path, capsys, text, expected):
    from lapcam.pipeline.cli import main

    params = tmp_path / "params.yaml"
    params.write_text(text)
    out = tmp_path / "raw"
    assert main(["bundled-data", "--out", str(out), "--params", str(params)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and f"{params}: {expected}" in err
    assert not out.exists()


def test_stage_output_that_is_a_file_is_one_line(tmp_path, capsys):
    from lapcam.pipeline.cli import main

    params = tmp_path / "params.yaml"
    params.write_text("make_creep_data:\n  n_specimens: 1\n  n_repeats: 1\n  duration_s: 0.1\n")
    out = tmp_path / "raw.csv"
    out.write_text("mine\n")
    assert main(["bundled-data", "--out", str(out), "--params", str(params)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and f"{out}: exists and is not a folder" in err
    assert out.read_text() == "mine\n"
