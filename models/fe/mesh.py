"""Structured meshes of the tissue layer and of the creep specimen (scikit-fem generators).

The layer is a tensor-product quadrilateral mesh (:meth:`skfem.MeshQuad.init_tensor`): uniform
along the strip of surface the capsule can touch during a run, growing geometrically towards the
domain's ends, and graded in depth from the surface (fine, where the contact stresses vary over
a fraction of a millimetre) to the fixed base (coarse, where the field is smooth). Coordinates:
x along the surface (the direction of motion), y up; the undeformed surface is y = 0, the tissue
occupies -thickness <= y <= 0 and the capsule presses down from above.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import skfem as fem
from lapcam.models.errors import ParameterError


def graded_spacings(length: float, h_first: float, ratio: float, h_max: float) -> np.ndarray:
    """Spacings that start at ``h_first``, grow by ``ratio`` per cell up to ``h_max`` and add
    up to ``length`` exactly (all of them scaled by the same factor in the end, so the first
    cell stays within a few per cent of ``h_first``)."""
    if length <= 0:
        return np.zeros(0)
    spacings, h, total = [], h_first, 0.0
    while total < length * (1 - 1e-9):
        spacings.append(h)
        total += h
        h = min(h * ratio, h_max)
    spacings = np.array(spacings)
    # the last cell overshoots; dropping it or scaling all keeps the grading smooth
    if len(spacings) > 1 and total - length > 0.5 * spacings[-1]:
        spacings = spacings[:-1]
    return spacings * (length / spacings.sum())


def uniform_coordinates(start: float, stop: float, h: float) -> np.ndarray:
    """Points from ``start`` to ``stop`` with a spacing as close to ``h`` as fits exactly."""
    n = max(1, int(math.ceil((stop - start) / h - 1e-9)))
    return np.linspace(start, stop, n + 1)


@dataclass(frozen=True)
class LayerGeometry:
    """A tissue layer and its fine strip (SI units).

    ``x_min``..``x_max``: the domain; ``fine_min``..``fine_max``: the strip meshed uniformly
    with ``h_surface`` (every surface point the capsule can touch); ``h_max`` the largest cell,
    ``ratio`` the growth factor of the graded cells.
    """

    thickness_m: float
    x_min_m: float
    x_max_m: float
    fine_min_m: float
    fine_max_m: float
    h_surface_m: float
    h_max_m: float
    ratio: float = 1.2

    def __post_init__(self):
        if not (isinstance(self.h_surface_m, (int, float)) and math.isfinite(self.h_surface_m)
                and self.h_surface_m > 0):
            raise ParameterError(f"mesh size h_surface_m must be a finite number > 0, got "
                                 f"{self.h_surface_m!r}")
        if not self.h_max_m >= self.h_surface_m:
            raise ParameterError(f"mesh size h_max_m must be >= h_surface_m "
                                 f"({self.h_surface_m}), got {self.h_max_m!r}")
        if not self.thickness_m > 0:
            raise ParameterError(f"layer thickness must be > 0, got {self.thickness_m!r}")
        if not self.ratio > 1:
            raise ParameterError(f"mesh growth ratio must be > 1, got {self.ratio!r}")
        if not self.x_min_m <= self.fine_min_m < self.fine_max_m <= self.x_max_m:
            raise ParameterError("layer mesh: need x_min <= fine_min < fine_max <= x_max, got "
                                 f"{self.x_min_m}, {self.fine_min_m}, {self.fine_max_m}, "
                                 f"{self.x_max_m}")

    def x_coordinates(self) -> np.ndarray:
        mid = uniform_coordinates(self.fine_min_m, self.fine_max_m, self.h_surface_m)
        h = mid[1] - mid[0]
        right = self.fine_max_m + np.cumsum(graded_spacings(self.x_max_m - self.fine_max_m,
                                                            h * self.ratio, self.ratio,
                                                            self.h_max_m))
        left = self.fine_min_m - np.cumsum(graded_spacings(self.fine_min_m - self.x_min_m,
                                                           h * self.ratio, self.ratio,
                                                           self.h_max_m))
        return np.concatenate([left[::-1], mid, right])

    def y_coordinates(self) -> np.ndarray:
        depth = np.cumsum(graded_spacings(self.thickness_m, self.h_surface_m, self.ratio,
                                          self.h_max_m))
        return np.concatenate([-depth[::-1], [0.0]])

    def mesh(self) -> fem.MeshQuad:
        return fem.MeshQuad.init_tensor(self.x_coordinates(), self.y_coordinates())


def specimen_mesh(side_m: float, height_m: float, n: int = 2) -> fem.MeshHex:
    """A quarter of the 20 mm x 20 mm x h0 creep specimen (symmetry planes x = 0, y = 0),
    ``n`` hexahedra per edge: the compressed block is homogeneous, so a few cells are exact."""
    half = 0.5 * side_m
    return fem.MeshHex.init_tensor(np.linspace(0, half, n + 1), np.linspace(0, half, n + 1),
                                   np.linspace(0, height_m, n + 1))
