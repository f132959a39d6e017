"""The plant on either tissue model (``tissue.model``): the layer's wall thickness reaches the
tissue, the rest state balances forces computed apart from the plant, and a model name that
does not exist is refused in one line.

References: the magnet model's pull alone (force balance at rest: no tissue code) and the
layer's own static contact (:func:`lapcam.models.tissue_layer.static_state`: an active-set
solve of the relaxed contact on the layer's influence matrix, not the plant's Newton on its
ODE).
"""

from __future__ import annotations

import numpy as np
import pytest
from lapcam.models.errors import ParameterError
from lapcam.models.geometry import centre_distance_m
from lapcam.models.parameters import table1
from lapcam.models.plant import default_plant_tissue, tissue_model_of
from lapcam.models.plant_statics import PlantCase
from lapcam.models.tissue import _grid
from lapcam.models.tissue_layer import (
    LayerTissueParams,
    influence_at,
    static_state,
    thickness_factors,
    thickness_weights,
)
from lapcam.pipeline.config import tissue_model

CHAIN_2N = table1()[2.0]


@pytest.fixture(scope="module")
def layer_case():
    return PlantCase.build(CHAIN_2N, model="layer")


def test_default_plant_tissue_names_its_model():
    assert tissue_model_of(default_plant_tissue("bed")) == "bed"
    layer = default_plant_tissue("layer")
    assert isinstance(layer, LayerTissueParams) and tissue_model_of(layer) == "layer"
    # the same number of states as the bed's on the Plant (no more than its 390)
    assert layer.n_slices == default_plant_tissue("bed").n_slices


def test_layer_plant_has_the_beds_state_count_and_the_wall_range(layer_case):
    bed = PlantCase.build(CHAIN_2N, model="bed")
    assert layer_case.plant.x.numel() == bed.plant.x.numel() == 390
    H = layer_case.plant.inputs[layer_case.plant.index("inputs", "plant.H")]
    lo, hi = default_plant_tissue("layer").thickness_range_m
    assert (H.min, H.max) == (lo, hi)


@pytest.mark.parametrize("H", [0.018, 0.046])
def test_rest_state_balances_the_pull_and_the_layers_static_contact(layer_case, H):
    """At rest on a wall H: F_c = F_my(h) - m g from the magnet alone, and the tissue's force
    at the rest indentation is the layer's static contact at that depth and wall."""
    D, h, delta = layer_case.gap_for_force_m(2.0, H)
    D = max(D, 0.002)                    # the thick wall needs the stator below the skin
    x, y = layer_case.rest(D, H)
    plant = layer_case.plant
    F_c = y[plant.index("outputs", "plant.F_c")]
    delta = y[plant.index("outputs", "plant.delta")]
    mp = layer_case.params.magnet
    pull = layer_case.pull_N(centre_distance_m(H, D, mp.e_s_m, mp.e_r_m, delta))
    assert F_c == pytest.approx(pull - layer_case.weight_N, rel=1e-6)
    # the relaxed contact of the layer at that depth and wall, solved apart (active set) on
    # the matrix the model carries (its low-rank thickness interpolation: against the spline
    # of the full matrices, which static_state uses by default, the force at a fixed depth
    # differs by up to 0.7 % at 18 mm, docs/models.md 2.10)
    tp = layer_case.params.tissue
    states = static_state(tp, delta, H, K=_model_matrix(tp, H))
    f = layer_case.tissue.function()
    u = np.zeros(layer_case.tissue.u.numel())
    u[layer_case.tissue.index("inputs", "tissue.delta")] = delta
    u[layer_case.tissue.index("inputs", "tissue.H")] = H
    F_static = float(f(states, u, layer_case.tissue.p0())[1][
        layer_case.tissue.index("outputs", "tissue.F_n")])
    assert F_c == pytest.approx(F_static, rel=1e-6)


def _model_matrix(params, H):
    """K_H as the model evaluates it (K0 + U C(H) V^T on the cells under the capsule)."""
    K0, U, C, V = thickness_factors(params)
    phi = thickness_weights(H, params.thickness_grid_m)
    K = influence_at(params, H)
    K[np.flatnonzero(_grid(params)[3])] = K0 + U @ sum(f * Cm for f, Cm in zip(phi, C)) @ V.T
    return K


def test_the_wall_thickness_reaches_the_tissue(layer_case):
    """The same force sinks the capsule deeper into a thicker wall (the FE: 0.177 / 0.225 /
    0.268 mm on 18 / 30 / 46 mm at 2 N sliding); the bed's depth does not depend on H."""
    depths = [layer_case.gap_for_force_m(2.0, H)[2] for H in (0.018, 0.030, 0.046)]
    assert depths[0] < depths[1] < depths[2]
    assert depths[2] / depths[0] > 1.2
    bed = PlantCase.build(CHAIN_2N, model="bed")
    assert bed.gap_for_force_m(2.0, 0.018)[2] == pytest.approx(
        bed.gap_for_force_m(2.0, 0.046)[2], rel=1e-9)


def test_an_unknown_tissue_model_is_refused_in_one_line(tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text("tissue:\n  model: winkler\n")
    with pytest.raises(ParameterError) as info:
        tissue_model(params)
    message = str(info.value)
    assert "\n" not in message and str(params) in message and "tissue.model" in message
    assert "'winkler'" in message and "layer" in message and "bed" in message
    with pytest.raises(ParameterError, match="is not a tissue model"):
        default_plant_tissue("winkler")


def test_tissue_model_defaults_and_reads(tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text("tissue:\n  model: layer\n")
    assert tissue_model(params) == "layer"
    params.write_text("fit: {}\n")
    assert tissue_model(params) == "layer"        # the section's default (said at WARNING)
