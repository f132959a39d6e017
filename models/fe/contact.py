"""Frictional contact of a rigid cylinder on the layer's surface nodes: an active-set solver.

One time step, load control. The capsule (radius r) has its centre at ``c = (X, r - delta)``:
X is prescribed (the motion), the indentation delta is an unknown fixed by the normal force per
unit length P. Surface node j, at ``p_j = x_j + u_j``, gets the force ``f_j = lambda_j n_j +
q_j t_j`` from the capsule, ``n_j`` the unit vector from c to p_j (out of the cylinder), ``t_j``
its tangent (+x under the capsule). The node's displacement is affine in all forces:
``u = base + G f`` (history plus step compliance times the surface influence, see
:mod:`.layer`).

Conditions (Signorini and Coulomb, nodal Lagrange multipliers, so the penetration at the nodes
is zero to the solver's tolerance, not a penalty's compliance):

- gap ``|p_j - c| - r >= 0``, ``lambda_j >= 0``, one of them zero;
- stick: the tangential increment of p_j relative to the capsule is zero and
  ``|q_j| <= mu_s lambda_j``; slip: ``q_j = -mu_d lambda_j sign(slip_j)``;
- ``sum_j f_j,y = -P``.

Active-set iteration: with the sets (contact, stick) and the directions n, t frozen, the
conditions are linear in (lambda, q_stick, delta); solve, update n and t from the new positions
(the gap's geometric nonlinearity), move nodes between the sets (negative lambda out, negative
gap in, stick beyond the cone to slip, slip that reverses to stick), and repeat until the sets
do not change and the gap residual is below the tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from lapcam.models.errors import LapcamError


class ContactError(LapcamError):
    """The contact iteration did not converge."""


@dataclass
class ContactState:
    """Sets and forces carried from one step to the next (indices into the run's strip)."""

    active: set = field(default_factory=set)
    stick: set = field(default_factory=set)
    slip_sign: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ContactResult:
    delta_m: float
    nodes: np.ndarray          #: candidate nodes (strip indices)
    forces: np.ndarray         #: (n, 2) force on the tissue per unit length [N/m]
    normal: np.ndarray         #: (n,) lambda [N/m]
    tangential: np.ndarray     #: (n,) q [N/m]
    n_dir: np.ndarray          #: (n, 2)
    t_dir: np.ndarray          #: (n, 2)
    positions: np.ndarray      #: (n, 2) current node positions
    gap_m: np.ndarray          #: (n,)
    active: np.ndarray         #: (n,) bool
    stick: np.ndarray          #: (n,) bool
    iterations: int


def solve_step(*, x_ref: np.ndarray, nodes: np.ndarray, base: np.ndarray, G: np.ndarray,
               prev_positions: np.ndarray, X: float, X_prev: float, delta_prev: float,
               delta_guess: float, P: float, r: float, mu_s: float, mu_d: float,
               state: ContactState, gap_tol_m: float, max_iter: int = 60) -> ContactResult:
    """One step's contact. ``x_ref`` (n,) reference x of the candidate ``nodes``; ``base``
    (n, 2) their displacement without new force; ``G`` (2n, 2n) their step compliance;
    ``prev_positions`` (n, 2) positions at the previous step."""
    n = len(nodes)
    ref = np.stack([x_ref, np.zeros(n)], axis=1)
    index = {int(k): i for i, k in enumerate(nodes)}
    active = {index[k] for k in state.active if k in index}
    stick = {index[k] for k in state.stick if k in index} & active
    sign = {index[k]: s for k, s in state.slip_sign.items() if k in index}
    delta = float(delta_guess)
    lam = np.zeros(n)
    q = np.zeros(n)
    f = np.zeros((n, 2))
    pos = ref + base
    if not active:                           # first contact: the nodes the capsule overlaps
        c = np.array([X, r - delta])
        gap = np.linalg.norm(pos - c, axis=1) - r
        active = set(np.flatnonzero(gap < 0).tolist())
        if not active:
            active = {int(np.argmin(gap))}
        stick = set() if mu_s == 0 and mu_d == 0 else set(active)
    frictionless = mu_s == 0 and mu_d == 0
    if frictionless:
        stick = set()
    dX = X - X_prev
    for it in range(1, max_iter + 1):
        c = np.array([X, r - delta])
        d = pos - c
        dist = np.linalg.norm(d, axis=1)
        nd = d / dist[:, None]
        td = np.stack([-nd[:, 1], nd[:, 0]], axis=1)
        A = sorted(active)
        S = [j for j in A if j in stick]
        L = [j for j in A if j not in stick]
        nA, nS = len(A), len(S)
        # force map: f (2n) = M z, z = [lambda_A, q_S, delta]
        A_ = np.array(A, int)
        S_ = np.array(S, int)
        M = np.zeros((n, 2, nA + nS + 1))
        dirs = nd[A_].copy()
        slipping = np.array([j not in stick for j in A], bool)
        if slipping.any():
            sg = np.array([sign.get(j, -1.0) for j in A_[slipping]])
            dirs[slipping] -= mu_d * sg[:, None] * td[A_[slipping]]
        M[A_, :, np.arange(nA)] = dirs
        if nS:
            M[S_, :, nA + np.arange(nS)] = td[S_]
        M = M.reshape(2 * n, nA + nS + 1)
        GM = (G @ M).reshape(n, 2, -1)
        refbase = ref + base
        # gap rows (A): n_j . (p_j - c) = r, delta enters c
        rows_A = np.einsum("jk,jkm->jm", nd[A_], GM[A_])
        rows_A[:, -1] += nd[A_, 1]
        rhs_A = r + nd[A_, 0] * X + nd[A_, 1] * r - np.einsum("jk,jk->j", nd[A_], refbase[A_])
        # stick rows (S): t_j . (p_j - p_prev_j - (c - c_prev)) = 0
        rows_S = np.einsum("jk,jkm->jm", td[S_], GM[S_]) if nS else np.zeros((0, nA + 1))
        if nS:
            rows_S[:, -1] += td[S_, 1]
        rhs_S = (np.einsum("jk,jk->j", td[S_], prev_positions[S_]) + td[S_, 0] * dX
                 + td[S_, 1] * delta_prev - np.einsum("jk,jk->j", td[S_], refbase[S_])) \
            if nS else np.zeros(0)
        row_P = M[1::2].sum(axis=0)          # sum of vertical forces on the tissue = -P
        rows = np.vstack([rows_A, rows_S, row_P[None, :]])
        rhs = np.concatenate([rhs_A, rhs_S, [-P]])
        z = np.linalg.solve(rows, rhs)
        lam[:] = 0.0
        q[:] = 0.0
        lam[A] = z[:nA]
        q[S] = z[nA:nA + nS]
        for j in L:
            q[j] = -mu_d * sign.get(j, -1.0) * lam[j]
        delta = float(z[-1])
        f = (M @ z).reshape(n, 2)
        pos = ref + base + (G @ f.ravel()).reshape(n, 2)
        c = np.array([X, r - delta])
        gap = np.linalg.norm(pos - c, axis=1) - r
        slip_inc = np.einsum("ij,ij->i", td, pos - prev_positions - (c - np.array(
            [X_prev, r - delta_prev])))
        changed = False
        out = [j for j in A if lam[j] < 0]
        if out:
            active -= set(out)
            stick -= set(out)
            changed = True
        inn = [j for j in range(n) if j not in active and gap[j] < -gap_tol_m]
        if inn:
            active |= set(inn)
            # a node that touches during the step cannot have stuck for all of it: it starts
            # slipping the way it moves relative to the capsule (stick may follow)
            for j in inn:
                sign[j] = float(np.sign(slip_inc[j])) if abs(slip_inc[j]) > 0 else -1.0
            changed = True
        for j in S:
            if j in active and abs(q[j]) > mu_s * lam[j] * (1 + 1e-9):
                stick.discard(j)
                sign[j] = -np.sign(q[j]) if q[j] != 0 else -1.0
                changed = True
        for j in ([] if frictionless else L):
            if j in active and slip_inc[j] * sign.get(j, -1.0) < -1e-3 * gap_tol_m:
                stick.add(j)
                changed = True
        resid = max((abs(gap[j]) for j in active), default=0.0)
        if not changed and resid < gap_tol_m:
            break
    else:
        raise ContactError(f"contact iteration did not converge in {max_iter} iterations "
                           f"(X = {X:.6g} m, gap residual {resid:.3g} m)")
    act = np.zeros(n, bool)
    act[sorted(active)] = True
    stk = np.zeros(n, bool)
    stk[sorted(stick)] = True
    state.active = {int(nodes[j]) for j in active}
    state.stick = {int(nodes[j]) for j in stick}
    state.slip_sign = {int(nodes[j]): float(s) for j, s in sign.items() if j in active}
    return ContactResult(delta, np.asarray(nodes), f, lam, q, nd, td, pos, gap, act, stk, it)
