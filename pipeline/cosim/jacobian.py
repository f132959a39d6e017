"""The exact Jacobian of the coupled system from the FMUs' directional derivatives.

Per FMU k the blocks ``A_k = d xdot_k / d x_k``, ``B_k = d xdot_k / d u_k``,
``C_k = d y_k / d x_k``, ``D_k = d y_k / d u_k`` (``fmi3GetDirectionalDerivative``; dense output
rows by ``fmi3GetAdjointDerivative`` when the FMU has it); with the linear connection map
``u = L y + (external)`` the coupled Jacobian is ``J = A + B (I - L D)^-1 L C`` (sparse;
``I - L D`` is invertible because there is no algebraic loop). FMU columns that share no
derivative row (ModelStructure) are seeded together (:func:`column_groups`).
"""

from __future__ import annotations

import ctypes
import time as _time
from ctypes import c_double, c_uint32

import numpy as np
import scipy.sparse as sp
from lapcam.models.errors import ParameterError
from lapcam.pipeline.cosim.evaluation import Evaluator
from lapcam.pipeline.cosim.fmu import DBL, FmuInstance, ptr, vr_array
from lapcam.pipeline.cosim.graph import SignalGraph


def csr_summed(rows: list, cols: list, vals: list, n: int) -> sp.csr_matrix:
    """The n x n CSR matrix of coordinate lists, entries at one position summed (a state
    block's entry and the coupling B G on it), sorted, round-off fill dropped: entries at or
    below 1e-12 of the largest (exact zeros computed as 1e-20 through the feedthrough solve
    only cost LU fill; Newton's convergence needs J to ~1e-3, not to 1e-12). Built directly
    (sort by position, sum runs) instead of through SciPy's COO conversion, which took
    0.7 ms per Jacobian of the 390-state plant."""
    if not vals:
        return sp.csr_matrix((n, n))
    r, c, v = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    position = r.astype(np.int64) * n + c
    order = np.argsort(position, kind="stable")
    position, v = position[order], v[order]
    first = np.flatnonzero(np.concatenate(([True], position[1:] != position[:-1])))
    data, position = np.add.reduceat(v, first), position[first]
    big = np.max(np.abs(data)) if data.size else 0.0
    keep = np.abs(data) > 1e-12 * big
    data, position = data[keep], position[keep]
    indptr = np.searchsorted(position // n, np.arange(n + 1)).astype(np.int32)
    return sp.csr_matrix((data, (position % n).astype(np.int32), indptr), shape=(n, n))


def column_groups(f: FmuInstance, knowns: list[int], ys) -> dict:
    """Column groups for the derivative rows from the FMU's ModelStructure: columns
    (knowns) that share no derivative row are seeded together (Curtis-Powell-Reid), so
    d xdot / d known takes one directional derivative per group; the output rows (dense
    in the states, e.g. the normal force sums every cell) take one call per known with
    only the outputs as unknowns. Empty when the structure is not declared."""
    n, nk = f.nx, len(knowns)
    if not n or any(f.derivative_deps.get(d.name) is None for d in f.derivatives):
        return {}
    col_of = {vr: j for j, vr in enumerate(knowns)}
    deps_of_row = [[col_of[dep.valueReference] for dep in f.derivative_deps[d.name]
                    if dep.valueReference in col_of] for d in f.derivatives]
    # Derivative rows dense in the knowns (the composed Plant's capsule: its forces sum
    # every cell) would put every column in its own group; they are taken like the
    # output rows instead (one call per known, only these rows as unknowns), the rest
    # of the rows are grouped.
    dense_rows = [i for i, cols in enumerate(deps_of_row) if len(cols) > max(16, nk // 8)]
    dense_set = set(dense_rows)
    rows_of = [[] for _ in range(nk)]
    for i, cols in enumerate(deps_of_row):
        if i not in dense_set:
            for j in cols:
                rows_of[j].append(i)
    occupied, colors = [], []
    for j in range(nk):
        rows = np.array(rows_of[j], dtype=int)
        for c, occ in enumerate(occupied):
            if not occ[rows].any():
                occ[rows] = True
                colors[c].append(j)
                break
        else:
            occ = np.zeros(n, dtype=bool)
            occ[rows] = True
            occupied.append(occ)
            colors.append([j])
    if len(colors) >= 0.5 * nk:  # no gain
        return {}
    groups = []
    for cols in colors:
        r = np.concatenate([np.array(rows_of[j], dtype=int) for j in cols]) \
            if cols else np.zeros(0, int)
        c = np.concatenate([np.full(len(rows_of[j]), j, dtype=int) for j in cols])
        groups.append(dict(knowns=vr_array([knowns[j] for j in cols]), nk=len(cols),
                           seed=(c_double * len(cols))(*([1.0] * len(cols))),
                           rows=r, cols=c))
    yvrs = [f.variables[y[1]].valueReference for y in ys]
    dvrs = [f.derivatives[i].valueReference for i in dense_rows]
    return dict(groups=groups,
                group_rows=np.concatenate([g["rows"] for g in groups]),
                group_cols=np.concatenate([g["cols"] for g in groups]),
                deriv_unknowns=vr_array([v.valueReference for v in f.derivatives]),
                out_unknowns=vr_array(yvrs + dvrs), n_out=len(yvrs) + len(dvrs),
                n_y=len(yvrs), dense_rows=np.array(dense_rows, dtype=int))


class JacobianAssembler:
    """The Jacobians of one run: ``parts`` (per FMU: its state offset, knowns and unknowns,
    column groups and, for a partial refresh, the cached output rows), ``L``/``Lu`` (the
    connection map from outputs and from other inputs to the driven inputs)."""

    def __init__(self, graph: SignalGraph, evaluator: Evaluator):
        """Index maps for J = A + B (I - L D)^-1 L C (module docstring)."""
        self.rhs, self.nx, self.layout = evaluator.rhs, evaluator.nx, evaluator.layout
        self.n_jac, self.t_jac = 0, 0.0   # Jacobians assembled and their time [s]
        drive, var_of_slot = graph.drive, graph.var_of_slot
        self.u_list = list(drive)                     # driven inputs (inst, var)
        u_index = {u: i for i, u in enumerate(self.u_list)}
        # outputs used as sources of driven inputs
        y_list = []
        for u in self.u_list:
            for _, s in drive[u]:
                if s is not None and var_of_slot(s) is not None \
                        and var_of_slot(s) not in drive:
                    v = var_of_slot(s)
                    if v not in y_list:
                        y_list.append(v)
        self.y_list = y_list
        y_index = {y: i for i, y in enumerate(y_list)}
        nu, ny = len(self.u_list), len(y_list)
        L = np.zeros((nu, ny))
        Lu = np.zeros((nu, nu))  # inputs copied from other driven inputs (rare)
        for i, u in enumerate(self.u_list):
            for coef, s in drive[u]:
                if s is None:
                    continue
                v = var_of_slot(s)
                if v is None:
                    continue
                if v in drive:
                    Lu[i, u_index[v]] += coef
                else:
                    L[i, y_index[v]] += coef
        self.L, self.Lu = L, Lu
        self.parts = []
        for f, a, n in self.layout:
            us = [u for u in self.u_list if u[0] == f.name]
            ys = [y for y in y_list if y[0] == f.name]
            knowns = [v.valueReference for v in f.states] + \
                     [f.variables[u[1]].valueReference for u in us]
            unknowns = [v.valueReference for v in f.derivatives] + \
                       [f.variables[y[1]].valueReference for y in ys]
            part = dict(fmu=f, a=a, n=n, u_idx=[u_index[u] for u in us],
                        y_idx=[y_index[y] for y in ys], knowns=knowns,
                        unknowns=vr_array(unknowns), n_unknowns=len(unknowns))
            part.update(column_groups(f, knowns, ys))
            part["known_array"] = vr_array(knowns)
            self.parts.append(part)
        # A partial refresh keeps the output rows' state columns, saving one forward call per
        # state of an FMU without adjoints; it converges worse than a full J (stale coupling:
        # measured 47 vs 40 Jacobians, 54 vs 36 rejected steps on components_arm.yaml), so it
        # is used only where that saving is large (a tissue bed, not a 6-state capsule) and
        # the kept rows are few. The dense derivative rows are kept with the outputs: where
        # they are most of the FMU's rows (the layer tissue: 323 of 390, every cell's
        # pressure depends on every cell's creep) a partial J is mostly the old one, and
        # Newton fails on it (measured on a pi rad/s pan: 596 against 78 Newton failures).
        self.partial_jacobian_useful = any(
            p.get("n_out") and p["fmu"]._adj is None and p["n"] > 32
            and len(p.get("dense_rows", ())) <= p["n"] // 8 for p in self.parts)
        if any(p["fmu"]._dd is None and (p["n"] or p["u_idx"]) for p in self.parts):
            missing = [p["fmu"].name for p in self.parts if p["fmu"]._dd is None]
            raise ParameterError(f"FMU instances {missing} provide no directional derivatives")

    def jacobian_partial(self, t: float, x: np.ndarray) -> sp.csr_matrix:
        """J with fresh state blocks A and input columns (B, D) but the output rows' state
        columns C of the last full J, for FMUs whose derivative rows are seeded in groups
        (the tissue bed: 23 calls instead of 1000); a modified-Newton refresh."""
        return self.jacobian(t, x, keep_outputs=True)

    def jacobian(self, t: float, x: np.ndarray, keep_outputs: bool = False) -> sp.csr_matrix:
        """The coupled Jacobian at (t, x) (CSR, round-off fill dropped: :func:`csr_summed`);
        ``keep_outputs``: a partial refresh (:meth:`jacobian_partial`)."""
        self.n_jac += 1
        started = _time.perf_counter()
        self.rhs(t, x)  # sets states and inputs at (t, x)
        N, nu, ny = self.nx, len(self.u_list), len(self.y_list)
        A_rows, A_cols, A_vals = [], [], []
        B = np.zeros((N, nu))
        C = np.zeros((ny, N))
        D = np.zeros((ny, nu))
        seed = (c_double * 1)(1.0)
        known = (c_uint32 * 1)()
        for p in self.parts:
            if not p["knowns"] or not p["n_unknowns"]:
                continue
            if "groups" in p:
                self._colored_part(p, t, A_rows, A_cols, A_vals, B, C, D, known, seed,
                                   keep_outputs)
                continue
            self._forward_part(p, t, A_rows, A_cols, A_vals, B, C, D, known, seed)
        if nu:
            self._add_coupling(A_rows, A_cols, A_vals, B, C, D)
        J = csr_summed(A_rows, A_cols, A_vals, N)
        self.t_jac += _time.perf_counter() - started
        return J

    def _forward_part(self, p, t, A_rows, A_cols, A_vals, B, C, D, known, seed) -> None:
        """The blocks of an FMU without column groups: one directional derivative per known
        (state or connected input), a column of [d xdot / d known; d y / d known]."""
        f, a, n, nun = p["fmu"], p["a"], p["n"], p["n_unknowns"]
        nk = len(p["knowns"])
        sens = np.zeros((nk, nun))
        base = sens.ctypes.data
        dd, c, unknowns = f._dd, f.c, p["unknowns"]
        for j, vr in enumerate(p["knowns"]):
            known[0] = vr
            status = dd(c, unknowns, nun, known, 1, seed, 1,
                        ctypes.cast(base + 8 * j * nun, DBL), nun)
            if status > 1:
                f.check(status, "fmi3GetDirectionalDerivative", t)
        cols = sens.T                                  # (n + ny_k) x (n + nu_k)
        Ak = cols[:n, :n]
        r, cc = np.nonzero(Ak)
        A_rows.append(a + r)
        A_cols.append(a + cc)
        A_vals.append(Ak[r, cc])
        if p["y_idx"]:
            C[np.ix_(p["y_idx"], np.arange(a, a + n))] = cols[n:, :n]
        if p["u_idx"]:
            B[np.ix_(np.arange(a, a + n), p["u_idx"])] = cols[:n, n:]
            if p["y_idx"]:
                D[np.ix_(p["y_idx"], p["u_idx"])] = cols[n:, n:]

    def _add_coupling(self, A_rows, A_cols, A_vals, B, C, D) -> None:
        """The connections' term B G of J, G = (I - Lu - L D)^-1 L C = du/dx, appended to
        the coordinate lists of A."""
        nu = len(self.u_list)
        M = np.eye(nu) - self.Lu - self.L @ D
        G = np.linalg.solve(M, self.L @ C)            # du/dx, nu x N
        # B G as a sum of outer products over the inputs, on their nonzeros only: an
        # input of the tissue acts on every cell but depends on the capsule's few states,
        # the capsule's inputs on every cell; the dense N x N product is mostly zeros
        # Per FMU (its inputs act on its own state rows only): the block of B G on the
        # nonzero rows and columns, dense, so that the blocks of different FMUs do not
        # overlap and the conversion has few duplicates to sum
        # (the round-off of the solve for G, ~1e-20, is dropped here with the threshold
        # applied to J below, not carried as ~1e5 entries into the sparse conversion)
        big = max((np.max(np.abs(v)) for v in A_vals if v.size), default=0.0)
        blocks = []
        for p in self.parts:
            if not p["u_idx"] or not p["n"]:
                continue
            a, n, K = p["a"], p["n"], p["u_idx"]
            Bk = B[a:a + n, K]
            rk = np.flatnonzero(np.any(Bk != 0.0, axis=1))
            if rk.size:
                Bk = Bk[rk]
                Gk = G[K]
                # columns where B G can exceed the drop threshold at all (bound
                # sum_k |B_rk| |G_kj|): the tissue's inputs act on 384 rows but depend
                # on 6 capsule states, the rest of their G rows is round-off
                bound = np.max(np.abs(Bk), axis=0) @ np.abs(Gk)
                blocks.append((a + rk, Bk, Gk, bound))
        # big: the largest entry of A, at most that of J, so that nothing the drop below
        # would keep is left out here
        for rows, Bk, Gk, bound in blocks:
            ck = np.flatnonzero(bound > 1e-12 * big)
            if not ck.size:
                continue
            block = Bk @ Gk[:, ck]
            r, c = np.nonzero(np.abs(block) > 1e-12 * big)
            A_rows.append(rows[r])
            A_cols.append(ck[c])
            A_vals.append(block[r, c])

    def _colored_part(self, p, t, A_rows, A_cols, A_vals, B, C, D, known, seed,
                      keep_outputs: bool = False) -> None:
        """The blocks of an FMU with column groups (:func:`column_groups`): the grouped
        derivative rows, then the dense rows (outputs, dense derivative rows) by one adjoint
        call per row or one forward call per known."""
        f, a, n = p["fmu"], p["a"], p["n"]
        dd, c = f._dd, f.c
        sens = np.zeros(n)
        sptr = ptr(sens)
        # the entries of each group straight into coordinate lists (no dense n x n block:
        # scanning it for nonzeros cost more than the FMU calls)
        values = []
        for g in p["groups"]:
            f.check(dd(c, p["deriv_unknowns"], n, g["knowns"], g["nk"], g["seed"], g["nk"],
                       sptr, n), "fmi3GetDirectionalDerivative", t)
            values.append(sens[g["rows"]])
        rows, cols = p["group_rows"], p["group_cols"]
        v = np.concatenate(values) if values else np.zeros(0)
        state = (cols < n) & (v != 0.0)
        A_rows.append(a + rows[state])
        A_cols.append(a + cols[state])
        A_vals.append(v[state])
        if p["u_idx"]:
            inp = cols >= n
            B[a + rows[inp], np.asarray(p["u_idx"])[cols[inp] - n]] = v[inp]
        ny = p["n_out"]
        if ny and f._adj is not None:
            # the output rows (dense in the states) with one adjoint call each
            nk = len(p["knowns"])
            rows_out = np.zeros((ny, nk))
            base = rows_out.ctypes.data
            for r in range(ny):
                known[0] = p["out_unknowns"][r]
                status = f._adj(c, known, 1, p["known_array"], nk, seed, 1,
                                ctypes.cast(base + 8 * r * nk, DBL), nk)
                if status > 1:
                    f.check(status, "fmi3GetAdjointDerivative", t)
            out = rows_out.T
        elif ny:
            # the output rows (dense in the states: one call per known) are the costly part;
            # a partial refresh (keep_outputs) recomputes only their input columns (D)
            cached = p.get("out_cache") if keep_outputs else None
            out = np.zeros((len(p["knowns"]), ny)) if cached is None else cached.copy()
            base = out.ctypes.data
            for j, vr in enumerate(p["knowns"]):
                if cached is not None and j < n:
                    continue
                known[0] = vr
                status = dd(c, p["out_unknowns"], ny, known, 1, seed, 1,
                            ctypes.cast(base + 8 * j * ny, DBL), ny)
                if status > 1:
                    f.check(status, "fmi3GetDirectionalDerivative", t)
            p["out_cache"] = out
        if ny:
            n_y, dense = p["n_y"], p["dense_rows"]
            if n_y:
                C[np.ix_(p["y_idx"], np.arange(a, a + n))] = out[:n, :n_y].T
                if p["u_idx"]:
                    D[np.ix_(p["y_idx"], p["u_idx"])] = out[n:, :n_y].T
            if dense.size:   # the dense derivative rows: their A entries and B columns
                Ad = out[:n, n_y:].T                       # dense rows x states
                r, cc = np.nonzero(Ad)
                A_rows.append(a + dense[r])
                A_cols.append(a + cc)
                A_vals.append(Ad[r, cc])
                if p["u_idx"]:
                    B[np.ix_(a + dense, p["u_idx"])] = out[n:, n_y:].T
