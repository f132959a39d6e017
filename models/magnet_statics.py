"""The stator-rotor magnet's statics: coaxial pull, its stiffness and inverse, lateral peak.
"""

from __future__ import annotations

import casadi as ca
from lapcam.models.errors import ParameterError
from lapcam.models.magnet import MagnetParams, build_magnet
from scipy.optimize import brentq, minimize_scalar


class MagnetModel:
    """The plant's magnet model (``lapcam.models.magnet.build_magnet``) evaluated numerically.

    ``pull_N(h)``: coaxial vertical pull F_my(h) [N]; ``stiffness_N_per_m(h)``: ``-dF_my/dh``
    (CasADi derivative); ``distance_for_pull_m(F)``: h with F_my(h) = F (brentq, F_my falls
    monotonically with h); ``lateral_peak_offset_m(h)``: the offset |x_s - x| of greatest lateral
    pull at distance h.
    """

    def __init__(self, params: MagnetParams | None = None):
        self.params = MagnetParams() if params is None else params
        model = build_magnet(self.params)
        dx, h = ca.SX.sym("dx"), ca.SX.sym("h")
        u = ca.SX.zeros(model.u.numel())
        u[model.index("inputs", "magnet.dx")] = dx
        u[model.index("inputs", "magnet.h")] = h
        _, y = model.function()(ca.SX(0, 1), u, ca.DM(model.p0()))
        F_y = y[model.index("outputs", "magnet.F_y")]
        F_x = y[model.index("outputs", "magnet.F_x")]
        self._pull = ca.Function("pull", [h], [ca.substitute(F_y, dx, 0)])
        self._stiff = ca.Function("stiffness", [h], [-ca.substitute(ca.jacobian(F_y, h), dx, 0)])
        self._lateral = ca.Function("lateral", [dx, h], [F_x])
        self.h_min_m, self.h_max_m = self.params.h_min_m, self.params.h_max_m

    def pull_N(self, h_m: float) -> float:
        return float(self._pull(h_m))

    def stiffness_N_per_m(self, h_m: float) -> float:
        return float(self._stiff(h_m))

    def distance_for_pull_m(self, F_N: float) -> float:
        lo, hi = self.h_min_m * (1 + 1e-9), min(self.h_max_m, 1.0) * (1 - 1e-9)
        if not self.pull_N(hi) < F_N < self.pull_N(lo):
            raise ParameterError(f"MagnetModel: no distance in [{lo}, {hi}] m gives a pull of "
                                 f"{F_N} N")
        return brentq(lambda h: self.pull_N(h) - F_N, lo, hi, xtol=1e-12, rtol=1e-12)

    def lateral_peak_offset_m(self, h_m: float) -> float:
        """Offset dx > 0 [m] at which the lateral pull towards the stator is greatest."""
        res = minimize_scalar(lambda d: -abs(float(self._lateral(d, h_m))), bounds=(1e-6, 2 * h_m),
                              method="bounded", options={"xatol": 1e-7})
        return float(res.x)

