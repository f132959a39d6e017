"""What `lapcam cosim` records: every FMU output by default, the system file's ``record:``
list, ``--record NAME[,NAME...]``; unknown names are errors with close matches."""

from pathlib import Path

import fmpy
import h5py
import pytest
from lapcam.models.errors import DataError
from lapcam.pipeline.cli import main
from lapcam.pipeline.cosim.system_file import system_arguments

ROOT = Path(__file__).resolve().parents[2]
PLANT_SYSTEM = ROOT / "experiments" / "systems" / "plant.yaml"
STOP = "0.02"   # a few controller samples: what is recorded, not the dynamics


def cosim(*args) -> int:
    return main(["cosim", *map(str, args), "--stop-time", STOP, "--no-progress"])


def recorded(out: Path) -> list[str]:
    with h5py.File(out / "cosim.h5", "r") as f:
        return list(f)


def experiment(tmp_path, record_yaml: str) -> Path:
    path = tmp_path / "experiment.yaml"
    path.write_text(f"system: {PLANT_SYSTEM}\n{record_yaml}\n")
    return path


def test_plant_system_records_every_fmu_output_by_default(pipeline_fmus, tmp_path):
    plant_outputs = [u.variable.name
                     for u in fmpy.read_model_description(str(pipeline_fmus["Plant"])).outputs]
    assert cosim(PLANT_SYSTEM, "--out", tmp_path / "out") == 0
    names = recorded(tmp_path / "out")
    assert names[0] == "time_s"
    assert "plant.F_c" in names
    # the outputs nothing reads are recorded too (plant.h, plant.F_m, ...), and the
    # connected signals as before
    assert set(plant_outputs) <= set(names)
    assert {"controller.D", "plant.H", "plant.x_s"} <= set(names)
    with h5py.File(tmp_path / "out" / "cosim.h5", "r") as f:
        assert f["plant.F_c"].attrs["unit"] == "N" and f["plant.h"].attrs["unit"] == "m"


def test_record_list_in_the_file_and_on_the_command_line(pipeline_fmus, tmp_path):
    path = experiment(tmp_path, "record: [plant.F_m, controller.D, plant.F_m]")
    assert cosim(path, "--out", tmp_path / "file") == 0
    assert recorded(tmp_path / "file") == ["time_s", "plant.F_m", "controller.D"]
    # the command line wins over the file
    assert cosim(path, "--out", tmp_path / "cli", "--record", "plant.h,plant.F_c") == 0
    assert recorded(tmp_path / "cli") == ["time_s", "plant.h", "plant.F_c"]


def test_unknown_record_name_is_one_line_with_close_matches(pipeline_fmus, tmp_path, capsys):
    path = experiment(tmp_path, "record: [plant.F_cc]")
    assert cosim(path, "--out", tmp_path / "file") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert str(path) in err and "record" in err and "plant.F_cc" in err
    assert "close matches: plant.F_c" in err
    assert cosim(PLANT_SYSTEM, "--out", tmp_path / "cli", "--record", "plant.Fm") == 2
    err = capsys.readouterr().err
    assert "plant.Fm" in err and "plant.F_m" in err
    assert not (tmp_path / "file").exists() and not (tmp_path / "cli").exists()


@pytest.mark.parametrize("value", ["plant.F_c", "[]", "[1.0]", "{a: b}"])
def test_record_key_must_be_a_list_of_names(tmp_path, value):
    path = experiment(tmp_path, f"record: {value}")
    with pytest.raises(DataError, match="'record' must be a list of signal names"):
        system_arguments(path)


def test_empty_record_name_on_the_command_line_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["cosim", str(PLANT_SYSTEM), "--out", str(tmp_path), "--record", "plant.F_c,,"])
    assert exit_info.value.code == 2
    assert "NAME[,NAME...]" in capsys.readouterr().err
