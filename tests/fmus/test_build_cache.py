"""The FMU build cache (``LAPCAM_BUILD_CACHE``): a hit skips gcc and FMPy's validation and gives
the same FMU bytes; any change of what goes into a build is a miss; a failed build is not kept.

Exports the Magnet (3 s each): the smallest of the components."""

import pytest
from lapcam.fmus import build_cache
from lapcam.fmus import export as ex
from lapcam.models.errors import FmuExportError
from lapcam.models.magnet import MagnetParams, build_magnet


@pytest.fixture
def counted(monkeypatch, tmp_path):
    """The cache in ``tmp_path/cache``, and the list of libraries gcc was asked to build."""
    monkeypatch.setenv(build_cache.ENVIRONMENT_VARIABLE, str(tmp_path / "cache"))
    calls = []
    real = ex._compile

    def compile_and_count(command, library, cwd):
        calls.append(library.name)
        real(command, library, cwd)

    monkeypatch.setattr(ex, "_compile", compile_and_count)
    return calls


def test_a_second_identical_build_is_a_hit_with_the_same_bytes(counted, tmp_path):
    first = ex.export_fmu(build_magnet(), tmp_path / "one").read_bytes()
    second = ex.export_fmu(build_magnet(), tmp_path / "two").read_bytes()
    assert counted == ["Magnet.so"]
    assert first == second
    assert len(list((tmp_path / "cache").glob("*.so"))) == 1


def test_a_changed_model_description_is_a_miss(counted, tmp_path):
    ex.export_fmu(build_magnet(), tmp_path / "one")
    # another start value of a parameter: the same C model code, another model description
    ex.export_fmu(build_magnet(MagnetParams(moment_rotor_A_m2=1.6)), tmp_path / "two")
    assert counted == ["Magnet.so", "Magnet.so"]


def test_without_the_variable_every_build_compiles(counted, monkeypatch, tmp_path):
    monkeypatch.delenv(build_cache.ENVIRONMENT_VARIABLE)
    ex.export_fmu(build_magnet(), tmp_path / "one")
    ex.export_fmu(build_magnet(), tmp_path / "two")
    assert counted == ["Magnet.so", "Magnet.so"]


def test_a_build_that_fails_validation_is_not_kept(counted, monkeypatch, tmp_path):
    monkeypatch.setattr(ex, "validation_problems", lambda build: ["a problem"])
    with pytest.raises(FmuExportError, match="Magnet.fmu fails FMPy's validation: a problem"):
        ex.export_fmu(build_magnet(), tmp_path / "one")
    assert not list((tmp_path / "cache").glob("*.so"))
    assert not (tmp_path / "one" / "Magnet.fmu").exists()


def test_an_unwritable_cache_is_an_error_naming_the_variable(monkeypatch, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    monkeypatch.setenv(build_cache.ENVIRONMENT_VARIABLE, str(blocker / "cache"))
    with pytest.raises(FmuExportError, match="LAPCAM_BUILD_CACHE=.*cannot write"):
        ex.export_fmu(build_magnet(), tmp_path / "one")
