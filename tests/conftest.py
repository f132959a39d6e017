"""Fixtures shared across the test packages.

The pipeline's FMUs (``fmus/*.fmu``) and controller (``results/controller``) are built once per
``make test`` run, before pytest starts (``make test-inputs``: the DVC stages fmus and design);
tests that need them take the fixtures below, which skip with the reason when they are missing
(a bare ``pytest`` without ``make``)."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def pytest_collection_modifyitems(config, items):
    """The slow tests (``@pytest.mark.slow``: whole pipeline runs) first, the rest in their
    order. ``make test`` runs pytest-xdist with a file per work unit in this order, so the slow
    file starts at once on one worker while the other works through the rest, instead of the
    slow tests running alone at the end."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


def _built(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path.relative_to(ROOT)} not built: run `make test-inputs` (make test does)")
    return path


@pytest.fixture(scope="session")
def plant_fmu() -> Path:
    """The pipeline's Plant.fmu (the fitted tissue)."""
    return _built(ROOT / "fmus" / "Plant.fmu")


@pytest.fixture(scope="session")
def tissue_fmu() -> Path:
    """The pipeline's Tissue.fmu (the interaction experiments' grid)."""
    return _built(ROOT / "fmus" / "Tissue.fmu")


@pytest.fixture(scope="session")
def pipeline_chain():
    """The tissue chain the pipeline's FMUs were exported with: the fit's parameters.csv at
    ``export_fmus.nominal_load_N`` of params.yaml (as the stage fmus builds it)."""
    from lapcam.fmus.export import ExportFmusConfig, tissue_chain
    from lapcam.pipeline.config import load_section
    parameters = _built(ROOT / "results" / "fit" / "parameters.csv")
    config = load_section(ROOT / "params.yaml", "export_fmus", ExportFmusConfig)
    return tissue_chain(parameters, config.nominal_load_N)


@pytest.fixture(scope="session")
def pipeline_tissue_model() -> str:
    """The tissue model the pipeline's Plant.fmu carries (its annotation: what `make
    test-inputs` built from params.yaml's ``tissue.model``)."""
    from lapcam.fmus.model_description import fmu_tissue_model
    return fmu_tissue_model(_built(ROOT / "fmus" / "Plant.fmu"))


@pytest.fixture(scope="session")
def pipeline_models(pipeline_chain, pipeline_tissue_model):
    """{FMU name: native CasADi model} of every pipeline FMU, built as the stage builds them
    (fmus/export.py build_components: the chain put in, PARAMETER_OVERRIDES applied, the Plant
    and PlantTissue on params.yaml's tissue model)."""
    from lapcam.fmus.export import build_components
    return build_components(pipeline_chain, pipeline_tissue_model)


@pytest.fixture(scope="session")
def bed_models(pipeline_chain):
    """{FMU name: native model} of every FMU with the Plant and PlantTissue on the bed."""
    from lapcam.fmus.export import build_components
    return build_components(pipeline_chain, "bed")


@pytest.fixture(scope="session")
def bed_fmus(bed_models, pipeline_fmus, pipeline_tissue_model, tmp_path_factory):
    """{FMU name: path}: the pipeline's FMUs with the Plant and PlantTissue on the bed (the
    tests of the bed's own FMU paths: adjoint derivatives, the compiled step, the components
    against the Plant). The pipeline's own when it is on the bed; else exported here as the
    stage exports them (compiled once per build cache, LAPCAM_BUILD_CACHE)."""
    if pipeline_tissue_model == "bed":
        return pipeline_fmus
    from lapcam.fmus.export import ADJOINT_FMUS, MODEL_EXCHANGE_ONLY, export_fmu
    out = tmp_path_factory.mktemp("bed_fmus")
    fmus = dict(pipeline_fmus)
    for name in ("Plant", "PlantTissue"):
        fmus[name] = export_fmu(bed_models[name], out, adjoint_derivatives=name in ADJOINT_FMUS,
                                cosimulation=name not in MODEL_EXCHANGE_ONLY)
    return fmus


@pytest.fixture(scope="session")
def bed_plant_fmu(bed_fmus) -> Path:
    """A Plant.fmu on the bed (the pipeline's chain)."""
    return bed_fmus["Plant"]


@pytest.fixture(scope="session")
def pipeline_fmus():
    """{FMU name: path} of the pipeline's FMUs (``fmus/<name>.fmu``; the ones in
    fmus/export.py ADJOINT_FMUS with adjoint derivatives)."""
    from lapcam.fmus.export import COMPONENTS
    return {name: _built(ROOT / "fmus" / f"{name}.fmu") for name, _builder in COMPONENTS}


@pytest.fixture(scope="session")
def wall_step_scenario():
    """Writes a closed-loop scenario file: Plant.fmu with the FlexiForce block and the force
    control loop, the wall thickening by 10 mm at ``step_time_s``; ``controller`` is the YAML
    flow mapping of the loop's controller options, ``sensor`` extra sensor options."""

    def write(path: Path, fmu: Path, *, step_time_s: float, controller: str, stop_time_s: float,
              sensor: str = "") -> Path:
        path.write_text(f"""
system: {ROOT / 'experiments' / 'closed_loop' / 'system.yaml'}
fmus: {{plant: {fmu}}}
inputs:
  plant.H: {{step: {{time_s: {step_time_s}, before: 0.026, after: 0.036}}}}
blocks:
  - type: force_sensor
    name: force_sensor
    force_input: plant.F_c
    seed: 1{sensor}
  - type: force_control_loop
    name: loop
    tick_s: 0.005
    controller: {controller}
run: {{stop_time_s: {stop_time_s}}}
""")
        return path

    return write
