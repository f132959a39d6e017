"""The Plant's tissue as a component of its own (exported as ``PlantTissue``).

``PlantTissue``: the tissue exactly as the composed Plant uses it (the plant's mesh,
``lapcam.models.plant.default_plant_tissue``: the bed's 40 cells on [-r, r] or the layer's
grid, 2 pan slices, 100 Pa contact smoothing), with the chain of the export's nominal load. Connected to the Capsule and
Magnet FMUs by the master it reproduces Plant.fmu (experiments/systems/components.yaml); the
Tissue FMU keeps the finer default mesh (60 cells, 4 slices) for the interaction experiments.
Variable names are the tissue's (``tissue.F_n``, ``tissue.delta`` ...).
"""

from __future__ import annotations

from dataclasses import replace

from lapcam.models.base import ComponentModel
from lapcam.models.parameters import VoigtChain
from lapcam.models.plant import build_tissue_model, default_plant_tissue


def build_plant_tissue(chain: VoigtChain | None = None, model: str = "bed") -> ComponentModel:
    """The Plant's tissue (``model``: "bed", Eqs. 2-4, or "layer", docs/models.md 2.10, on the
    plant's mesh) as the model "PlantTissue"."""
    params = default_plant_tissue(model)
    params = params if chain is None else replace(params, chain=chain)
    tissue = build_tissue_model(params)
    kind = "bed" if model == "bed" else "layer"
    return replace(tissue, name="PlantTissue",
                   description=f"Tissue {kind} on the composed Plant's mesh ({params.n_cells} "
                               f"cells, {params.n_slices} slices, 100 Pa contact smoothing) for "
                               f"co-simulation: " + tissue.description)
