"""The fit's quality gate: `lapcam fit` on data that Eq. (1) cannot explain stops with one line
naming the load and the figure, exit status 2, and the previous outputs untouched;
``--allow-poor-fit`` keeps the fit with a warning and metrics.json says so. Also: stores that
cannot be read are one-line errors."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml
from lapcam.models.errors import DataError
from lapcam.pipeline import cli
from lapcam.pipeline.creep.fit import FitConfig
from lapcam.pipeline.creep.store import CreepTest, read_store, write_store

ROOT = Path(__file__).resolve().parents[2]
LOAD_N = 2.0
NOISE_SEED = 3


def curve_tests(displacement_mm, duration_s=6.0, rate_Hz=50.0, noise_mm=0.0, n_tests=2):
    """``n_tests`` tests at LOAD_N whose displacement is ``displacement_mm(t)`` plus white noise."""
    rng = np.random.default_rng(NOISE_SEED)
    t = np.arange(int(round(duration_s * rate_Hz)) + 1) / rate_Hz
    return [CreepTest(load_N=LOAD_N, specimen="S1", repeat=r, time_s=t,
                      displacement_m=(displacement_mm(t) + noise_mm * rng.standard_normal(t.size))
                      * 1e-3)
            for r in range(1, n_tests + 1)]


def creep(t):
    """A plausible creep curve [mm]: two Voigt elements (tau 0.1 s and 2 s), 1 mm at the end."""
    return 0.5 * (1 - np.exp(-t / 0.1)) + 0.5 * (1 - np.exp(-t / 2.0))


# Each case: the tests, and what the one-line error must say (its figure as a regex group).
CASES = {
    "60 ms of data": (lambda: curve_tests(creep, duration_s=0.06, rate_Hz=150.0),
                      r"load 2 N: the record is ([0-9.]+) s long; expected at least "
                      r"fit.min_duration_s = 5 s"),
    "constant displacement": (lambda: curve_tests(lambda t: np.full_like(t, 0.8)),
                              r"load 2 N: no creep: the mean displacement changes by "
                              r"(-?[0-9.e+-]+) mm"),
    "decreasing displacement": (lambda: curve_tests(lambda t: 1.0 - 0.5 * (1 - np.exp(-t))),
                                r"load 2 N: no creep: the mean displacement changes by "
                                r"(-[0-9.]+) mm"),
    "noise larger than the creep": (lambda: curve_tests(lambda t: 0.05 * creep(t) + 0.3,
                                                        noise_mm=0.2),
                                    r"load 2 N: no creep: the mean displacement changes by "
                                    r"(-?[0-9.e+-]+) mm .* against a reading noise of "
                                    r"([0-9.]+) mm"),
    # Creep with a 20 % oscillation that no sum of exponentials can follow.
    "shape Eq. (1) cannot follow": (lambda: curve_tests(lambda t: creep(t) * (
        1 + 0.2 * np.sin(2 * np.pi * t / 1.5))),
        r"load 2 N: the 2-element fit deviates from the running mean of the tests by "
        r"([0-9.]+) % of its final displacement .* expected at most "
        r"fit.max_deviation_running_mean_pct_of_final = 10 %"),
}


SMALL_FIT = {"max_elements": 2, "n_tau_starts": 4, "n_refined_starts": 1}


def digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


@pytest.fixture
def setup(tmp_path):
    """A small params file (chains of 1 and 2 elements, one refined start: each case fits in
    about a second) and previous outputs in the output folder."""
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"fit": SMALL_FIT}))
    out = tmp_path / "fit"
    out.mkdir()
    for name in ("parameters.csv", "metrics.json", "creep_fit.png", "residuals.png"):
        (out / name).write_text(f"previous {name}\n")
    return params, out


@pytest.mark.parametrize("case", CASES)
def test_poor_fit_is_an_error_naming_the_load_and_figure(setup, tmp_path, capsys, case, caplog):
    params, out = setup
    make, pattern = CASES[case]
    store = tmp_path / "creep.h5"
    write_store(store, make())
    before = digest(out)
    argv = ["fit", "--data", str(store), "--out", str(out), "--params", str(params)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("lapcam fit: error: ")
    assert str(store) in err and "--allow-poor-fit keeps it" in err
    match = re.search(pattern, err)
    assert match, err
    assert digest(out) == before                        # nothing written, nothing half-written
    assert not (tmp_path / "timings").exists()
    if case == "60 ms of data":
        assert float(match.group(1)) == pytest.approx(0.06)
    if case != "shape Eq. (1) cannot follow":
        return          # (the rest, once: each fit with its figures takes seconds)

    # --allow-poor-fit: the fit is kept, said at WARNING level and in metrics.json.
    with caplog.at_level("WARNING"):
        assert cli.main(argv + ["--allow-poor-fit"]) == 0
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any("poor fit kept" in w and re.search(pattern, w) for w in warned), warned
    metrics = json.loads((out / "metrics.json").read_text())
    assert len(metrics["poor_fit_kept"]) == 1 and re.search(pattern, metrics["poor_fit_kept"][0])
    # The figure is the one metrics.json reports, and the oscillation is about 20 % of the
    # creep: far above the limit.
    reported = metrics["loads"]["2"]["max_deviation_running_mean_pct_of_final"]
    assert float(match.group(1)) == pytest.approx(reported, rel=5e-3)
    assert 12 < reported < 25


def test_a_good_fit_passes_the_gate_and_the_limit_comes_from_params(setup, tmp_path, capsys):
    params, out = setup
    store = tmp_path / "creep.h5"
    write_store(store, curve_tests(lambda t: creep(t) * (1 + 0.2 * np.sin(2 * np.pi * t / 1.5))))
    argv = ["fit", "--data", str(store), "--out", str(out), "--params", str(params)]
    assert cli.main(argv) == 2
    # The same data with the limit raised in params.yaml is kept without --allow-poor-fit.
    params.write_text(yaml.safe_dump({"fit": {**SMALL_FIT,
                                              "max_deviation_running_mean_pct_of_final": 50.0}}))
    assert cli.main(argv) == 0
    assert "poor_fit_kept" not in json.loads((out / "metrics.json").read_text())
    # Plausible creep with noise far below it passes with the default limits.
    write_store(store, curve_tests(creep, noise_mm=0.01))
    params.write_text(yaml.safe_dump({"fit": SMALL_FIT}))
    capsys.readouterr()
    assert cli.main(argv) == 0, capsys.readouterr().err


def test_gate_parameters_are_in_params_yaml_and_tracked_by_the_fit_stage():
    section = yaml.safe_load((ROOT / "params.yaml").read_text())["fit"]
    for key in ("max_deviation_running_mean_pct_of_final", "min_duration_s"):
        assert key in section, f"params.yaml fit: has no {key}"
    stage = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]["fit"]
    tracked = stage["params"]
    assert "fit" in tracked or all(f"fit.{k}" in tracked for k in section)


@pytest.mark.parametrize("bad", [{"max_deviation_running_mean_pct_of_final": 0},
                                 {"max_deviation_running_mean_pct_of_final": "ten"},
                                 {"min_duration_s": -1.0},
                                 {"min_duration_s": float("nan")}])
def test_bad_gate_parameters_are_errors(bad):
    from lapcam.models.errors import ParameterError
    with pytest.raises(ParameterError, match=f"fit.{next(iter(bad))} must be a positive number"):
        FitConfig(**bad)


# ---- stores that cannot be read ------------------------------------------------------------------

def good_store(path: Path) -> Path:
    write_store(path, curve_tests(creep))
    return path


def corrupt_truncated(path):
    data = good_store(path).read_bytes()
    path.write_bytes(data[: len(data) // 3])


def corrupt_not_hdf5(path):
    path.write_text("time_s,displacement_mm\n0,0\n")


def corrupt_nan(path):
    good_store(path)
    with h5py.File(path, "r+") as h5:
        ds = h5["tests"][next(iter(h5["tests"]))]["displacement_m"]
        ds[3] = np.nan


def corrupt_unsorted_time(path):
    good_store(path)
    with h5py.File(path, "r+") as h5:
        ds = h5["tests"][next(iter(h5["tests"]))]["time_s"]
        ds[4], ds[5] = ds[5], ds[4]


def corrupt_missing_dataset(path):
    good_store(path)
    with h5py.File(path, "r+") as h5:
        del h5["tests"][next(iter(h5["tests"]))]["time_s"]


def corrupt_folder(path):
    path.mkdir()


STORES = {f.__name__[8:]: f for f in (corrupt_truncated, corrupt_not_hdf5, corrupt_nan,
                                       corrupt_unsorted_time, corrupt_missing_dataset,
                                       corrupt_folder)}
EXPECTED = {"truncated": "not a readable creep store", "not_hdf5": "not a readable creep store",
            "nan": "non-finite", "unsorted_time": "time not strictly increasing",
            "missing_dataset": "not a readable creep store", "folder": "not a readable creep store"}


@pytest.mark.parametrize("kind", STORES)
def test_unreadable_store_is_one_line_naming_it(tmp_path, capsys, kind):
    store = tmp_path / "creep.h5"
    STORES[kind](store)
    with pytest.raises(DataError, match=EXPECTED[kind]) as info:
        read_store(store)
    assert info.value.file == store
    out = tmp_path / "fit"
    assert cli.main(["fit", "--data", str(store), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith(f"lapcam fit: error: {store}: ")
    assert EXPECTED[kind] in err
    assert not out.exists()


@pytest.mark.parametrize("scale_m, load_N, expected", [
    # (creep() peaks at 0.5 + 0.5 (1 - exp(-3)) = 0.975 at the end of the 6 s record)
    (1e300, 2.0, "max |displacement| 9.75e+299 m is outside 1e-09-1 m"),
    (1e-300, 2.0, "max |displacement| 9.75e-301 m is outside 1e-09-1 m"),
    (0.0, 2.0, "max |displacement| 0 m is outside"),
    (1e-3, 1e300, "load 1e+300 N is outside 1e-06-10000 N"),
    (1e-3, 1e-300, "load 1e-300 N is outside 1e-06-10000 N")])
def test_implausible_magnitudes_are_data_errors_before_any_fit(tmp_path, scale_m, load_N,
                                                               expected):
    """Beyond these the floating-point range, not the data, would decide the fit (overflow)."""
    from lapcam.pipeline.creep.fit import pool_tests

    t = np.arange(301) / 50.0
    tests = [CreepTest(load_N=load_N, specimen="S1", repeat=r, time_s=t,
                       displacement_m=scale_m * creep(t)) for r in (1, 2)]
    with pytest.raises(DataError, match=re.escape(expected)):
        pool_tests(tests, source=tmp_path / "creep.h5")


def test_a_failure_while_drawing_leaves_the_previous_outputs_as_they_were(setup, tmp_path,
                                                                         monkeypatch):
    from lapcam.pipeline.stages import fit as fit_stage

    params, out = setup
    store = good_store(tmp_path / "creep.h5")
    before = digest(out)

    def broken(*args):
        raise RuntimeError("no figure")
    monkeypatch.setattr(fit_stage, "plot_residuals", broken)  # the last output to be drawn
    with pytest.raises(RuntimeError, match="no figure"):
        cli.main(["fit", "--data", str(store), "--out", str(out), "--params", str(params)])
    assert digest(out) == before                       # not one new file beside old ones


def test_fit_output_that_is_a_file_is_one_line(tmp_path, capsys):
    store = good_store(tmp_path / "creep.h5")
    out = tmp_path / "fit"
    out.write_text("mine\n")
    assert cli.main(["fit", "--data", str(store), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and f"{out}: exists and is not a folder" in err
    assert out.read_text() == "mine\n"
