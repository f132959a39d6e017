"""The names of the tissue models a plant can be built with (``tissue.model`` in params.yaml).

Kept apart from :mod:`lapcam.models.plant` so that checking a parameter file's choice imports
no model code (every stage reads the parameter file; only the stages that build a tissue depend
on the models' code).
"""

from __future__ import annotations

from lapcam.models.errors import ParameterError

#: The viscoelastic bonded layer (docs/models.md 2.10: the FE study confirms it) and the Winkler
#: bed (2.2, kept for comparison).
TISSUE_MODELS = ("layer", "bed")


def check_tissue_model(model, where: str = "tissue.model") -> str:
    """``model`` if it names a tissue model, else a ParameterError naming ``where``."""
    if model not in TISSUE_MODELS:
        raise ParameterError(f"{where}: {model!r} is not a tissue model; expected one of "
                             f"{', '.join(TISSUE_MODELS)}")
    return model
