"""The tissue model an FMU carries, in its model description's annotation, so that an importer
that computes start states itself builds the same tissue."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

from lapcam.fmus.model_description import (
    add_tissue_annotation,
    fmu_tissue_model,
    tissue_model_of_description,
)

ROOT = Path(__file__).resolve().parents[2]


class _Model:
    def __init__(self, tissue_model):
        self.metadata = {} if tissue_model is None else {"tissue_model": tissue_model}


def _root():
    return ET.fromstring('<fmiModelDescription fmiVersion="3.0" modelName="Plant">'
                         '<ModelVariables/><ModelStructure/></fmiModelDescription>')


def test_the_layer_is_annotated_and_read_back_the_bed_is_not():
    root = _root()
    add_tissue_annotation(root, _Model("layer"))
    text = ET.tostring(root, encoding="unicode")
    assert tissue_model_of_description(text) == "layer"
    # FMI 3.0 schema order: Annotations after ModelStructure
    assert [c.tag for c in root] == ["ModelVariables", "ModelStructure", "Annotations"]
    for model in ("bed", None):
        root = _root()
        add_tissue_annotation(root, _Model(model))
        assert root.find("Annotations") is None
        assert tissue_model_of_description(ET.tostring(root, encoding="unicode")) == "bed"


def test_the_shipped_fmus_name_their_tissue():
    from lapcam.pipeline.config import tissue_model
    expected = tissue_model(ROOT / "params.yaml")
    for name in ("Plant", "PlantTissue"):
        assert fmu_tissue_model(ROOT / "fmus" / f"{name}.fmu") == expected
    assert fmu_tissue_model(ROOT / "fmus" / "Tissue.fmu") == "bed"


