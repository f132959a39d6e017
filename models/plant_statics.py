"""The plant at rest: rest states, the static bed, the rest relation between gap, wall and force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from lapcam.models.base import ComponentModel
from lapcam.models.geometry import centre_distance_m, stator_gap_m
from lapcam.models.magnet import build_magnet
from lapcam.models.parameters import VoigtChain
from lapcam.models.plant import (
    PlantParams,
    build_plant,
    build_tissue_model,
    default_plant_tissue,
    rest_state,
    static_bed_force_N,
)
from lapcam.models.tissue import chain_start_values
from scipy.optimize import brentq

# (tissue model, number of Voigt elements, pan slices) -> the PlantCase built for that structure
_BUILT: dict[tuple[str, int, int], "PlantCase"] = {}


@dataclass
class PlantCase:
    """A plant (one tissue chain) and its components."""

    params: PlantParams
    plant: ComponentModel
    tissue: ComponentModel
    magnet: ComponentModel

    @classmethod
    def build(cls, chain: VoigtChain | None = None, n_slices: int | None = None,
              model: str = "bed") -> "PlantCase":
        """The plant on its default mesh with tissue ``model`` ("bed" or "layer"), ``chain``
        as the tissue (default: the default chain) and ``n_slices`` pan slices (default: the
        plant's).

        The composed model is built once per process and structure (number of Voigt
        elements, slices); a chain is a copy with the tissue parameters' start values (hence
        ``p0()``) and ``params.tissue.chain`` replaced. The copies share the expressions, and
        with them every rootfinder and Jacobian built on them (models.base.SymbolicCache):
        building those for the 390-state plant costs more than using them. The copy's state
        start values stay the rest of the chain the model was built with; rest states come
        from :meth:`rest`."""
        tissue = default_plant_tissue(model)
        if n_slices is not None:
            tissue = replace(tissue, n_slices=n_slices)
        if chain is not None:
            tissue = replace(tissue, chain=chain)
        key = (model, tissue.chain.n_elements, tissue.n_slices)
        if key not in _BUILT:
            params = PlantParams(tissue=tissue)
            _BUILT[key] = cls(params, build_plant(params), build_tissue_model(params.tissue),
                              build_magnet(params.magnet))
        base = _BUILT[key]
        if chain is None or chain == base.params.tissue.chain:
            return base
        values = chain_start_values(chain)

        def swap(model):
            return replace(model, parameters=tuple(replace(v, start=values[v.name])
                                                   if v.name in values else v
                                                   for v in model.parameters))
        params = replace(base.params, tissue=replace(base.params.tissue, chain=chain))
        return cls(params, swap(base.plant), swap(base.tissue), base.magnet)

    def inputs(self, D_m: float, H_m: float) -> np.ndarray:
        u = np.array([v.start for v in self.plant.inputs], dtype=float)
        u[self.plant.index("inputs", "plant.D")] = D_m
        u[self.plant.index("inputs", "plant.H")] = H_m
        return u

    def rest(self, D_m: float, H_m: float):
        """(x, outputs) of the rest state at gap D and wall H, or None if the capsule falls."""
        u = self.inputs(D_m, H_m)
        x = rest_state(self.plant, self.tissue, self.magnet, u=u)
        if x is None:
            return None
        y = np.array(self.plant.function()(x, u, self.plant.p0())[1]).ravel()
        return x, y

    def pull_N(self, h_m: float) -> float:
        """Coaxial magnetic pull F_my(h) [N] of the plant's magnet model."""
        um = np.zeros(self.magnet.u.numel())
        um[self.magnet.index("inputs", "magnet.h")] = h_m
        y = self.magnet.function()([], um, self.magnet.p0())[1]
        return float(y[self.magnet.index("outputs", "magnet.F_y")])

    # -- the static bed and the rest relation, without rebuilding solvers ---------------------
    @property
    def weight_N(self) -> float:
        return self.params.capsule.mass_kg * self.params.capsule.g_m_per_s2

    def magnet_model(self):
        """:class:`lapcam.models.magnet_statics.MagnetModel` of this plant's magnet (cached)."""
        if getattr(self, "_magnet_model", None) is None:
            from lapcam.models.magnet_statics import MagnetModel
            self._magnet_model = MagnetModel(self.params.magnet)
        return self._magnet_model

    def bed_force_N(self, delta_m: float, H_m: float = 0.026) -> float:
        """Static normal force F_n [N] of the plant's own (discretised) tissue at indentation
        delta on a wall ``H_m`` thick (the bed does not feel it): the tissue model's ODE solved
        for its steady state at v = omega = 0 (Newton, the same solve ``rest_state`` makes, with
        its shared rootfinder), its F_n output."""
        return static_bed_force_N(self.plant, self.tissue, delta_m, H_m=H_m)

    def gap_for_force_m(self, F_target_N: float, H_m: float) -> tuple[float, float, float]:
        """The rest state's gap for a contact force, exactly and with no range limit:
        (D [m], h [m], delta [m]) with ``bed_force(delta) = F``, ``F_my(h) = F + m g`` and
        ``D = h - H - e_s - e_r + delta`` (docs/models.md 2.4). D may be negative: the force then
        needs the stator closer than the skin allows."""
        tp, mp = self.params.tissue, self.params.magnet
        delta = brentq(lambda dl: self.bed_force_N(dl, H_m) - F_target_N, 1e-9,
                       0.5 * tp.radius_m,
                       xtol=1e-13, rtol=1e-12)
        h = self.magnet_model().distance_for_pull_m(F_target_N + self.weight_N)
        return stator_gap_m(h, H_m, mp.e_s_m, mp.e_r_m, delta), h, delta

    def static_force_N(self, D_m: float, H_m: float) -> float:
        """Contact force [N] at rest from the rest relation ``F_my(h(delta)) - m g =
        bed_force(delta)`` (brentq on delta): ``rest_force_N`` without building the full
        rest state. 0 if the pull does not exceed the weight at delta = 0 (the capsule falls)."""
        mp = self.params.magnet
        mm = self.magnet_model()

        def residual(dl):
            return (mm.pull_N(centre_distance_m(H_m, D_m, mp.e_s_m, mp.e_r_m, dl)) - self.weight_N
                    - self.bed_force_N(dl, H_m))

        hi = 0.5 * self.params.tissue.radius_m
        if not residual(1e-9) > 0:
            return 0.0
        if residual(hi) > 0:
            return math.inf
        return self.bed_force_N(brentq(residual, 1e-9, hi, xtol=1e-13, rtol=1e-12), H_m)

    def rest_force_N(self, D_m: float, H_m: float) -> float:
        """Contact force F_c [N] at rest. Without a rest state: 0 if the pull does not exceed
        the weight at delta = 0 (the capsule falls), +inf if it does (the capsule would sink
        deeper than rest_state's search range r/2: far more force than any limit)."""
        r = self.rest(D_m, H_m)
        if r is not None:
            return float(r[1][self.plant.index("outputs", "plant.F_c")])
        mp = self.params.magnet
        weight = self.params.capsule.mass_kg * self.params.capsule.g_m_per_s2
        return math.inf if self.pull_N(centre_distance_m(H_m, D_m, mp.e_s_m, mp.e_r_m, 0.0)) > weight else 0.0

