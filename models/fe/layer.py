"""The tissue layer's finite-element operator and its surface influence matrix.

Plane strain, small strain, biquadratic (9-node) quadrilaterals: quadratic elements keep the
nearly incompressible layer (nu = 0.45, lambda/mu = 9) free of the volumetric locking of
bilinear ones, and their edge loads (1/6, 2/3, 1/6) are positive, so nodal contact forces are.

Why an influence matrix. The layer is one homogeneous material whose elements all have the same
Poisson's ratio (see :mod:`.material`). Each backward-Euler step is then an elastic problem with
the same unit-modulus stiffness K1 (scaled by the step modulus 1/J_dt) loaded by the history
strain, and the history strain of every quadrature point is the strain of a nodal field (the
element strains are sums of K1^-1 applied to past loads, which vanish on the fixed base). So the
displacement of the surface is ``u_s(n+1) = H_s(n) + J_dt * G1 f(n+1)`` with ``G1 = (K1^-1)``
restricted to the surface degrees of freedom and f the contact forces: the internal variables
can be carried as surface fields only, exactly. K1 is factorised once per mesh (splu).

Why a translation-invariant kernel. Along a uniformly meshed strip of a long layer the response
at surface node i to a unit load at node j depends only on x_i - x_j (and on whether j is an
element corner or an element middle node) as long as both are far from the domain's ends. So G1
is built from four solves (unit x and y loads at a corner and at a middle node at the centre of
the kernel mesh) instead of one per surface degree of freedom (thousands per run, 50 ms each
on this machine).
Applied to a load at node j, the kernel is the response of a layer whose ends lie at least the
kernel's end distance from j: the domain-length check (:func:`lapcam.models.fe.study`) varies that
distance and shows it does not matter; a test compares shifted columns with direct solves.
"""

from __future__ import annotations

import logging

import numpy as np
import skfem as fem
from lapcam.models.fe.mesh import LayerGeometry
from scipy.sparse.linalg import splu
from skfem.models.elasticity import lame_parameters, linear_elasticity

log = logging.getLogger(__name__)


class LayerOperator:
    """Unit-modulus plane-strain stiffness of a layer fixed on its base (y = -thickness)."""

    def __init__(self, geometry: LayerGeometry, nu: float):
        self.geometry, self.nu = geometry, float(nu)
        mesh = geometry.mesh()
        self.basis = fem.Basis(mesh, fem.ElementVector(fem.ElementQuad2()))
        lam, mu = lame_parameters(1.0, self.nu)
        # plane strain: the 2-D Lame form with the 3-D constants (eps_zz = 0)
        self.K = fem.asm(linear_elasticity(lam, mu), self.basis).tocsr()
        H = geometry.thickness_m
        base = self.basis.get_dofs(lambda x: np.isclose(x[1], -H, atol=1e-12 * H + 1e-15))
        self.fixed = np.unique(base.all())
        free = np.ones(self.basis.N, bool)
        free[self.fixed] = False
        self.free = np.flatnonzero(free)
        self.lu = splu(self.K[self.free][:, self.free].tocsc())
        top = self.basis.get_dofs(lambda x: np.isclose(x[1], 0.0, atol=1e-12 * H + 1e-15))
        ux, uy = top.all("u^1"), top.all("u^2")
        order = np.argsort(self.basis.doflocs[0, ux])
        self.surface_x_m = self.basis.doflocs[0, ux][order]
        self.surface_dofs = np.stack([ux[order], uy[order]], axis=1)   # (n_surface, 2)
        if not np.allclose(self.basis.doflocs[0, self.surface_dofs[:, 1]], self.surface_x_m):
            raise RuntimeError("surface x and y degrees of freedom do not pair up")
        self._position = np.full(self.basis.N, -1)
        self._position[self.free] = np.arange(len(self.free))
        self._columns: dict[int, np.ndarray] = {}
        self.tributary_m = self._tributary_lengths()

    @property
    def n_dofs(self) -> int:
        return self.basis.N

    def _tributary_lengths(self) -> np.ndarray:
        """Surface length carried by each surface node (the integral of its edge shape
        function: h/6 at each end of an edge, 2h/3 at its middle): nodal force / tributary
        length is the nodal pressure."""
        x = self.surface_x_m
        w = np.zeros_like(x)
        for k in range(0, len(x) - 2, 2):         # edges: corner, middle, corner
            h = x[k + 2] - x[k]
            w[k] += h / 6
            w[k + 1] += 2 * h / 3
            w[k + 2] += h / 6
        return w

    def solve(self, load: np.ndarray) -> np.ndarray:
        """Displacements (unit modulus) for nodal loads ``load`` (shape (n_dofs,) or
        (n_dofs, m)); zero on the fixed base."""
        load = np.asarray(load, float)
        u = np.zeros_like(load)
        u[self.free] = self.lu.solve(np.ascontiguousarray(load[self.free]))
        return u

    def reactions(self, u: np.ndarray) -> np.ndarray:
        """Nodal reactions at the fixed base for a displacement field (unit modulus):
        ``K u`` on the fixed degrees of freedom (no load is applied there)."""
        return (self.K @ u)[self.fixed]

    def base_reaction_totals(self, u: np.ndarray) -> tuple[float, float]:
        r = self.K @ u
        fixed = np.zeros(self.basis.N, bool)
        fixed[self.fixed] = True
        x_dofs = np.zeros(self.basis.N, bool)
        x_dofs[np.asarray(self.basis.nodal_dofs[0]).ravel()] = True
        x_dofs[np.asarray(self.basis.dofs.facet_dofs[0]).ravel()] = True
        x_dofs[np.asarray(self.basis.dofs.interior_dofs[0]).ravel()] = True
        return float(r[fixed & x_dofs].sum()), float(r[fixed & ~x_dofs].sum())

    def surface_load(self, nodes: np.ndarray, forces: np.ndarray) -> np.ndarray:
        """Full nodal load vector of forces (n, 2) at surface nodes ``nodes``."""
        f = np.zeros(self.basis.N)
        f[self.surface_dofs[np.asarray(nodes, int)].ravel()] = np.asarray(forces, float).ravel()
        return f


class SurfaceKernel:
    """Surface influence of unit nodal loads at unit modulus, as a function of the offset.

    The kernel mesh is uniform (element size ``h_surface_m``) within ``near_m`` of x = 0 and
    graded outwards to ``reach_m + end_distance_m``; unit x and y loads at the corner node at
    x = 0 and at the middle node at x = h/2 give the response of every surface node. A run's
    strip nodes sit at ``x_k = x0 + k h/2`` (even k at element corners): within the uniform
    part the offsets fall on kernel nodes (exact), farther out the smooth far field is
    interpolated linearly between the kernel's surface nodes.
    """

    def __init__(self, thickness_m: float, h_surface_m: float, near_m: float, reach_m: float,
                 end_distance_m: float, nu: float, h_max_m: float, ratio: float = 1.2):
        n_near = int(np.ceil(near_m / h_surface_m))
        near = n_near * h_surface_m
        reach = max(reach_m, near)
        geometry = LayerGeometry(thickness_m, -reach - end_distance_m, reach + end_distance_m,
                                 -near, near, h_surface_m, h_max_m, ratio)
        self.operator = op = LayerOperator(geometry, nu)
        self.spacing_m = h_surface_m / 2.0
        self.near_m, self.reach_m = near, reach
        self.thickness_m, self.nu, self.end_distance_m = thickness_m, nu, end_distance_m
        x = op.surface_x_m
        centre = int(np.argmin(np.abs(x)))
        if abs(x[centre]) > 1e-9 * h_surface_m or abs(x[centre + 1] - self.spacing_m) > \
                1e-6 * h_surface_m:
            raise RuntimeError("kernel strip: no element corner at x = 0")
        loads = np.zeros((op.n_dofs, 4))
        for c, (node, d) in enumerate(((centre, 0), (centre, 1), (centre + 1, 0),
                                       (centre + 1, 1))):
            loads[op.surface_dofs[node, d], c] = 1.0
        u = op.solve(loads)
        surf = u[op.surface_dofs]                      # (n_surface, component, load)
        # per node type t (0 corner, 1 middle): offsets and the 2x2 responses there
        self.offsets = [x - x[centre + t] for t in range(2)]
        self.values = [surf[:, :, 2 * t:2 * t + 2] for t in range(2)]

    def matrix_at(self, x_rows: np.ndarray, x_cols: np.ndarray, col_type: np.ndarray) \
            -> np.ndarray:
        """G1 for surface points ``x_rows`` x loads at ``x_cols`` (types 0/1), (x, y) per
        node: shape (2 len(rows), 2 len(cols))."""
        d = np.asarray(x_rows, float)[:, None] - np.asarray(x_cols, float)[None, :]
        if np.abs(d).max(initial=0.0) > self.reach_m * (1 + 1e-9):
            raise RuntimeError(f"offset {np.abs(d).max():.4g} m beyond the kernel's reach "
                               f"{self.reach_m:.4g} m")
        out = np.empty((d.shape[0], d.shape[1], 2, 2))
        col_type = np.asarray(col_type)
        for t in range(2):
            cols = np.flatnonzero(col_type == t)
            if not len(cols):
                continue
            dd = d[:, cols]
            for a in range(2):
                for b in range(2):
                    out[:, cols, a, b] = np.interp(dd, self.offsets[t], self.values[t][:, a, b])
        return out.transpose(0, 2, 1, 3).reshape(2 * d.shape[0], 2 * d.shape[1])

    def matrix(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """G1 for strip node indices (node k at x = k h/2, even k at corners)."""
        rows, cols = np.asarray(rows, int), np.asarray(cols, int)
        return self.matrix_at(rows * self.spacing_m, cols * self.spacing_m, cols % 2)

    def tributary_m(self, nodes: np.ndarray) -> np.ndarray:
        """Surface length carried by strip nodes (h/3 at corners, 2h/3 at middles)."""
        h = 2 * self.spacing_m
        return np.where(np.asarray(nodes) % 2 == 0, h / 3, 2 * h / 3)
