"""The runs of the finite-element study: the specimen creep test, Hertz, and the capsule runs.

Units SI inside. A capsule run (docs/models.md 2.7): plane strain across the capsule axis; the
rigid cylinder is pressed into the layer by the normal force per unit length ``P = F_n / L``
for ``indentation_s`` (load control, the force applied as a step at t = 0), then moved at
constant speed v in +x while the force is held; Coulomb friction (mu_s, mu_d); forces per unit
length times L. Small strain throughout: the layer's stiffness and the gap use the undeformed
geometry plus the displacement (no geometric stiffening), justified by indentations of at most
a few millimetres on a 30 mm layer (strains of a few per cent).

Time stepping: backward Euler (see :mod:`.material`), geometric steps through the indentation
(the chain's fastest element has tau = 0.03 s) and steps of constant travel ``travel_step_m``
during the motion, so every speed resolves the surface the same way.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from lapcam.models.errors import ParameterError
from lapcam.models.fe.contact import ContactState, solve_step
from lapcam.models.fe.layer import SurfaceKernel
from lapcam.models.fe.material import ChainState, ContinuumChain
from lapcam.models.parameters import SPECIMEN_AREA_M2, VoigtChain


@dataclass(frozen=True)
class Discretisation:
    """Mesh and time steps of the capsule runs (SI units).

    ``h_surface_m``: element size along the surface strip (nodes every h/2, 9-node elements);
    ``h_max_m``, ``mesh_ratio``: the graded mesh's largest cell and growth factor;
    ``end_distance_m``: distance from the strip the capsule touches to the domain's ends;
    ``travel_step_m``: capsule travel per motion step; ``dt_first_s``, ``dt_growth``,
    ``dt_max_s``: the indentation's geometric steps.
    """

    h_surface_m: float = 0.0005
    h_max_m: float = 0.004
    mesh_ratio: float = 1.2
    end_distance_m: float = 0.060
    travel_step_m: float = 0.0002
    dt_first_s: float = 0.0005
    dt_growth: float = 1.15
    dt_max_s: float = 0.02

    def __post_init__(self):
        for key in ("h_surface_m", "h_max_m", "end_distance_m", "travel_step_m", "dt_first_s",
                    "dt_max_s"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value <= 0:
                raise ParameterError(f"fe.{key} must be a finite number > 0, got {value!r}")
        for key in ("mesh_ratio", "dt_growth"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                    not 1.0 <= value <= 3.0:
                raise ParameterError(f"fe.{key} must be a number in [1, 3], got {value!r}")
        if self.h_max_m < self.h_surface_m:
            raise ParameterError(f"fe.h_max_m ({self.h_max_m}) must be >= fe.h_surface_m "
                                 f"({self.h_surface_m})")


@dataclass(frozen=True)
class CapsuleRun:
    """One capsule run. ``label`` names it inside its experiment (as the bed's runs)."""

    experiment: str
    normal_force_N: float
    speed_m_per_s: float
    chain: VoigtChain
    eta_reading: str
    thickness_m: float = 0.030
    indentation_s: float = 1.0
    travel_m: float = 0.090
    radius_m: float = 0.0125
    length_m: float = 0.080
    mu_static: float = 0.1
    mu_dynamic: float = 0.075

    def __post_init__(self):
        if not (math.isfinite(self.normal_force_N) and self.normal_force_N > 0):
            raise ParameterError(f"normal force must be > 0 N, got {self.normal_force_N!r}")
        if not (math.isfinite(self.speed_m_per_s) and self.speed_m_per_s > 0):
            raise ParameterError(f"speed of a motion run must be > 0 m/s (the capsule moves "
                                 f"in +x), got {self.speed_m_per_s!r}")
        if not self.indentation_s > 0 or not self.travel_m > 0:
            raise ParameterError("indentation_s and travel_m must be > 0")

    @property
    def motion_s(self) -> float:
        return self.travel_m / self.speed_m_per_s

    @property
    def label(self) -> str:
        def g(x):
            return f"{x:g}".replace(".", "p").replace("-", "m")
        if self.experiment == "indentation":          # pressed at rest (experiments.py)
            return f"F{g(self.normal_force_N)}N_rest{g(self.indentation_s)}s"
        base = f"F{g(self.normal_force_N)}N_v{g(self.speed_m_per_s * 1e3)}mm_per_s"
        if self.experiment == "thickness":
            base += f"_H{g(self.thickness_m * 1e3)}mm"
        return base


def indentation_times(duration_s: float, disc: Discretisation) -> np.ndarray:
    """Step ends from 0 to ``duration_s``: geometric from dt_first by dt_growth, capped."""
    dts, dt, total = [], disc.dt_first_s, 0.0
    while total < duration_s * (1 - 1e-12):
        dt_ = min(dt, duration_s - total)
        if duration_s - total - dt_ < 0.3 * dt_:     # no sliver of a last step
            dt_ = duration_s - total
        dts.append(dt_)
        total += dt_
        dt = min(dt * disc.dt_growth, disc.dt_max_s)
    return np.cumsum(dts)


def indentation_step_count(duration_s: float, disc: Discretisation) -> int:
    """The number of :func:`indentation_times` steps (to within a few), counted without making
    them: the geometric steps until dt reaches dt_max, then steps of dt_max."""
    first, growth, cap = disc.dt_first_s, disc.dt_growth, disc.dt_max_s
    if first >= cap or growth == 1.0:
        return math.ceil(duration_s / min(first, cap))
    k = math.ceil(math.log(cap / first) / math.log(growth))     # steps before dt is capped
    ramp = first * (growth ** k - 1.0) / (growth - 1.0)         # the time they cover
    if ramp >= duration_s:
        return math.ceil(math.log(1.0 + duration_s * (growth - 1.0) / first) / math.log(growth))
    return k + math.ceil((duration_s - ramp) / cap)


# ---- the specimen creep test (uniaxial stress, 3-D) ------------------------------------------

def specimen_creep(chain: VoigtChain, load_N: float, height_m: float, nu: float,
                   duration_s: float, dt_first_s: float = 1e-4, dt_growth: float = 1.03,
                   dt_max_s: float = 0.25, n_cells: int = 2) -> dict:
    """The 20 mm x 20 mm x h0 specimen between frictionless platens under a force step.

    A quarter block of hexahedra (symmetry planes x = 0 and y = 0, the bottom platen u_z = 0,
    the force as a uniform traction on the top): uniaxial stress. The element strains are
    carried at the quadrature points and advanced by backward Euler. Returns time_s and the
    compression d [m] (mean top-face displacement)."""
    import skfem as fem
    from lapcam.models.fe.mesh import specimen_mesh
    from skfem.helpers import ddot, sym_grad
    from skfem.models.elasticity import (
        lame_parameters,
        linear_elasticity,
        linear_stress,
    )

    side = math.sqrt(SPECIMEN_AREA_M2)
    mat = ContinuumChain.from_specimen(chain, height_m, nu)
    mesh = specimen_mesh(side, height_m, n_cells)
    basis = fem.Basis(mesh, fem.ElementVector(fem.ElementHex1()))
    lam, mu = lame_parameters(1.0, nu)
    C1 = linear_stress(lam, mu)
    K1 = fem.asm(linear_elasticity(lam, mu), basis)
    top = fem.FacetBasis(mesh, basis.elem, facets=mesh.facets_satisfying(
        lambda x: np.isclose(x[2], height_m)))
    traction = load_N / SPECIMEN_AREA_M2

    @fem.LinearForm
    def load_form(v, w):
        return traction * v[2]

    @fem.LinearForm
    def history_form(v, w):
        return ddot(C1(w["hist"]), sym_grad(v))

    f_ext = fem.asm(load_form, top)
    dofs = basis.get_dofs
    fixed = np.unique(np.concatenate([
        dofs(lambda x: np.isclose(x[0], 0.0)).all("u^1"),
        dofs(lambda x: np.isclose(x[1], 0.0)).all("u^2"),
        dofs(lambda x: np.isclose(x[2], 0.0)).all("u^3")]))
    top_z = dofs(lambda x: np.isclose(x[2], height_m)).all("u^3")
    from scipy.sparse.linalg import splu
    free = np.setdiff1d(np.arange(basis.N), fixed)
    lu = splu(K1[free][:, free].tocsc())        # unit modulus: one factorisation for all steps
    nqp = basis.X.shape[1]
    state = ChainState(mat, (3, 3, mesh.nelements, nqp))
    times = [0.0]
    disp = [0.0]
    t, dt = 0.0, dt_first_s
    u = np.zeros(basis.N)
    while t < duration_s * (1 - 1e-12):
        dt_ = min(dt, duration_s - t)
        a, b, J = mat.step(dt_)
        h = state.history(a)
        rhs = J * f_ext + fem.asm(history_form, basis, hist=h)
        u[:] = 0.0
        u[free] = lu.solve(rhs[free])
        eps = _strain(basis, u)
        state.update(a, b, (eps - h) / J)
        t += dt_
        times.append(t)
        disp.append(float(np.mean(u[top_z])))
        dt = min(dt * dt_growth, dt_max_s)
    return {"time_s": np.array(times), "displacement_m": np.array(disp)}


def _strain(basis, u) -> np.ndarray:
    """Symmetric gradient of a vector field at the quadrature points, (dim, dim, nel, nqp)."""
    field_ = basis.interpolate(u)
    grad = field_.grad
    return 0.5 * (grad + grad.transpose(1, 0, 2, 3))


# ---- Hertz line contact on a thick elastic layer ---------------------------------------------

def hertz_check(radius_m: float = 0.0125, nu: float = 0.45, half_width_m: float = 0.002,
                thickness_factor: float = 100.0, h_surface_m: float = 0.0001,
                E_Pa: float = 1.0e4) -> dict:
    """Frictionless elastic line contact of the rigid cylinder on a layer ``thickness_factor``
    times the Hertz half-width, load chosen for that half-width. Returns FE and Hertz half-width
    and peak pressure (FE: a fit of p(x)^2 = p0^2 (1 - x^2/a^2) to the nodal pressures of the
    inner 80 % of the contact, so that neither the node spacing at the edge nor one node's
    pressure decides)."""
    E_star = E_Pa / (1 - nu * nu)
    P = half_width_m ** 2 * math.pi * E_star / (4 * radius_m)
    p0 = 2 * P / (math.pi * half_width_m)
    H = thickness_factor * half_width_m
    kernel = SurfaceKernel(H, h_surface_m, 4 * half_width_m, 4 * half_width_m, 2 * H, nu,
                           h_max_m=H / 10)
    n_half = int(round(1.6 * half_width_m / kernel.spacing_m / 2)) * 2
    nodes = np.arange(-n_half, n_half + 1) + n_half   # strip indices, even = corner
    x = (nodes - n_half) * kernel.spacing_m
    G = kernel.matrix(nodes, nodes) / E_Pa
    n = len(nodes)
    res = solve_step(x_ref=x, nodes=nodes, base=np.zeros((n, 2)), G=G,
                     prev_positions=np.stack([x, np.zeros(n)], axis=1), X=0.0, X_prev=0.0,
                     delta_prev=0.0, delta_guess=half_width_m ** 2 / (2 * radius_m), P=P,
                     r=radius_m, mu_s=0.0, mu_d=0.0, state=ContactState(),
                     gap_tol_m=1e-6 * half_width_m ** 2 / radius_m)
    p = res.normal * np.abs(res.n_dir[:, 1]) / kernel.tributary_m(nodes)
    act = res.active
    a_edge = np.abs(res.positions[act, 0]).max()
    inner = act & (np.abs(x) < 0.8 * a_edge)
    slope, intercept = np.polyfit(x[inner] ** 2, p[inner] ** 2, 1)
    p0_fe = math.sqrt(intercept)
    a_fe = math.sqrt(-intercept / slope)
    penetration = max(0.0, -res.gap_m[act].min())
    return {"a_fe_m": a_fe, "a_hertz_m": half_width_m, "p0_fe_Pa": p0_fe, "p0_hertz_Pa": p0,
            "force_balance": float(-res.forces[:, 1].sum() / P), "delta_m": res.delta_m,
            "penetration_m": penetration, "n_dofs": kernel.operator.n_dofs,
            "x_m": x, "p_Pa": p}


# ---- capsule runs ---------------------------------------------------------------------------

@dataclass
class KernelCache:
    """Kernels by layer and discretisation: built once per stage and shared by its runs."""

    items: dict = field(default_factory=dict)
    build_s: float = 0.0

    def get(self, thickness_m, disc: Discretisation, nu, reach_m, near_m) -> SurfaceKernel:
        key = (round(thickness_m, 9), disc.h_surface_m, disc.end_distance_m, nu,
               disc.h_max_m, disc.mesh_ratio)
        k = self.items.get(key)
        if k is None or k.reach_m < reach_m - 1e-12 or k.near_m < near_m - 1e-12:
            t0 = time.perf_counter()
            k = SurfaceKernel(thickness_m, disc.h_surface_m, near_m, max(reach_m, 0.15),
                              disc.end_distance_m, nu, disc.h_max_m, disc.mesh_ratio)
            self.build_s += time.perf_counter() - t0
            self.items[key] = k
        return k


RECORDED_UNITS = {"time_s": "s", "x_m": "m", "delta_m": "m", "F_n_N": "N",
                  "pressure_drag_N": "N", "friction_N": "N", "F_x_N": "N", "theta_F_rad": "rad",
                  "theta_B_rad": "rad", "penetration_m": "m", "n_contact": "1",
                  "n_stick": "1"}

#: Largest contact half-extent a run may reach (beyond it the run is an error): 0.85 r.
MAX_EXTENT = 0.85


def strip_nodes(run: CapsuleRun, spacing_m: float) -> tuple[int, int]:
    """(nodes before the capsule's start, all nodes) of a run's surface strip, nodes every
    ``spacing_m`` (h/2): the start's contact half-extent ahead, the travel and the front's
    half-extent behind, 1 mm more at each end."""
    wmax = MAX_EXTENT * run.radius_m
    n_before = 2 * int(math.ceil((wmax + 0.001) / (2 * spacing_m)))
    return n_before, n_before + int(math.ceil((run.travel_m + wmax + 0.001) / spacing_m)) + 1


def run_cost(run: CapsuleRun, disc: Discretisation) -> tuple[float, float]:
    """(work, bytes of the strip's dense influence matrix) of a capsule run, counted before it
    starts. The work is the strip's nodes squared times the steps, 4 times per halving of
    h_surface_m: measured on a 4 mm slide (benchmarks/bench_fe_mesh.py, docs/benchmarks.md)
    the kernel and the run together grew 1.7-4.3 times per halving from 0.25 to 0.0625 mm, the
    run alone 1.5-14 times, its share growing as h falls; and the work is linear in the steps.
    The matrix is (2 nodes)^2 float64 values."""
    _, n_nodes = strip_nodes(run, disc.h_surface_m / 2.0)
    n_steps = indentation_step_count(run.indentation_s, disc) \
        + math.ceil(run.travel_m / disc.travel_step_m - 1e-9)
    return float(n_nodes) ** 2 * n_steps, 8.0 * (2.0 * n_nodes) ** 2


def simulate_capsule(run: CapsuleRun, material: ContinuumChain, disc: Discretisation,
                     kernels: KernelCache, keep_forces: bool = False) -> dict:
    """Time series of one capsule run (every step), as {name: array} (RECORDED_UNITS).

    Each step's candidates are the strip nodes from the previous step's back edge to its front
    edge plus a margin (a few travel steps, at least 1 mm); if the contact reaches the edge of
    that window the step is solved again on a wider one."""
    r, L, v = run.radius_m, run.length_m, run.speed_m_per_s
    P = run.normal_force_N / L
    wmax = MAX_EXTENT * r
    reach = run.travel_m + 2 * wmax + 0.002
    kernel = kernels.get(run.thickness_m, disc, material.nu, reach, 2 * wmax + 0.002)
    s = kernel.spacing_m
    n_before, n_nodes = strip_nodes(run, s)
    nodes = np.arange(n_nodes)
    x_ref = (nodes - n_before) * s          # the capsule starts above x = 0 (a corner node)
    G_full = kernel.matrix_at(x_ref, x_ref, nodes % 2)    # unit modulus, the whole strip
    state = ChainState(material, 2 * n_nodes)
    u = np.zeros(2 * n_nodes)
    contact = ContactState()
    t_ind = indentation_times(run.indentation_s, disc)
    n_motion = int(math.ceil(run.travel_m / disc.travel_step_m - 1e-9))
    t_mot = run.indentation_s + np.arange(1, n_motion + 1) * (run.travel_m / n_motion) / v
    times = np.concatenate([t_ind, t_mot])
    out = {k: np.zeros(len(times) + 1) for k in RECORDED_UNITS}
    out["time_s"][1:] = times
    forces_log = []
    t_prev, X_prev, delta_prev = 0.0, 0.0, 0.0
    edges = (-wmax, wmax)
    base_margin = max(0.001, 3 * disc.travel_step_m)
    for k, t in enumerate(times, start=1):
        dt = t - t_prev
        X = max(0.0, t - run.indentation_s) * v
        a, b, J = material.step(dt)
        H = state.history(a)
        disp = H.reshape(n_nodes, 2)
        xs = x_ref + disp[:, 0] - X
        margin = base_margin
        while True:
            lo, hi = max(edges[0] - margin, -wmax), min(edges[1] + margin, wmax)
            cand = np.flatnonzero((xs >= lo) & (xs <= hi))
            ci = np.stack([2 * cand, 2 * cand + 1], axis=1).ravel()
            G = J * G_full[np.ix_(ci, ci)]
            prev_pos = np.stack([x_ref[cand] + u[2 * cand], u[2 * cand + 1]], axis=1)
            trial = ContactState(set(contact.active), set(contact.stick),
                                 dict(contact.slip_sign))
            res = solve_step(x_ref=x_ref[cand], nodes=cand, base=disp[cand], G=G,
                             prev_positions=prev_pos, X=X, X_prev=X_prev,
                             delta_prev=delta_prev,
                             delta_guess=delta_prev if k > 1 else 1e-4, P=P, r=r,
                             mu_s=run.mu_static, mu_d=run.mu_dynamic, state=trial,
                             gap_tol_m=1e-5 * max(delta_prev, 1e-4))
            act = res.active
            if not (act[0] or act[-1]):
                break
            if lo <= -wmax and hi >= wmax:
                raise ParameterError(f"{run.experiment}/{run.label}: the contact extends "
                                     f"beyond {MAX_EXTENT} r at t = {t:.4g} s")
            margin *= 3
        contact = trial
        response = G_full[:, ci] @ res.forces.ravel()
        u = state.update(a, b, response)
        s_rel = res.positions[:, 0] - X
        idx = np.flatnonzero(act)
        front, back = idx.max(), idx.min()
        s_F = 0.5 * (s_rel[front] + s_rel[front + 1])
        s_B = 0.5 * (s_rel[back] + s_rel[back - 1])
        edges = (s_rel[back], s_rel[front])
        out["x_m"][k] = X
        out["delta_m"][k] = res.delta_m
        out["F_n_N"][k] = -L * res.forces[:, 1].sum()
        out["pressure_drag_N"][k] = L * float(np.sum(res.normal * res.n_dir[:, 0]))
        out["friction_N"][k] = L * float(np.sum(res.tangential * res.t_dir[:, 0]))
        out["F_x_N"][k] = L * float(res.forces[:, 0].sum())
        out["theta_F_rad"][k] = math.asin(min(1.0, max(-1.0, s_F / r)))
        out["theta_B_rad"][k] = math.asin(min(1.0, max(-1.0, -s_B / r)))
        out["penetration_m"][k] = max(0.0, -res.gap_m[act].min())
        out["n_contact"][k] = act.sum()
        out["n_stick"][k] = res.stick.sum()
        if keep_forces:
            forces_log.append((cand, res.forces.copy(), X, res.delta_m))
        t_prev, X_prev, delta_prev = t, X, res.delta_m
    if keep_forces:
        out["_forces"] = forces_log
        out["_strip_x_m"] = x_ref
        out["_kernel"] = kernel
        out["_u"] = u
    return out


def steady_values(run: CapsuleRun, series: dict, settle_tolerance: float = 0.01,
                  window_fraction: float = 0.1) -> dict:
    """Settled values of a run and its settle time.

    Settled value: the mean over the last ``window_fraction`` of the travel (the nodal contact
    edges jump from node to node; the mean over many node spacings removes that). Settle time:
    the first instant after which the horizontal force, averaged over 1 mm of travel, stays
    within ``settle_tolerance`` of the settled value; a run counts as settled if that happens
    before the last quarter of its motion. Drift: the settled value minus the mean over the
    window before it, relative."""
    t = series["time_s"]
    t_end = t[-1]
    t0 = run.indentation_s
    T = t_end - t0
    last = t >= t_end - window_fraction * T - 1e-12
    before = (t >= t_end - 2 * window_fraction * T - 1e-12) & ~last
    values = {k: float(np.mean(series[k][last])) for k in
              ("delta_m", "F_n_N", "pressure_drag_N", "friction_N", "F_x_N", "theta_F_rad",
               "theta_B_rad")}
    Fx = series["F_x_N"]
    moving = t > t0
    tm, Fm = t[moving], Fx[moving]
    width = 0.001 / run.speed_m_per_s
    kernel_n = max(1, int(round(width / (tm[1] - tm[0])))) if len(tm) > 1 else 1
    smooth = np.convolve(Fm, np.ones(kernel_n) / kernel_n, mode="same")
    outside = np.abs(smooth - values["F_x_N"]) > settle_tolerance * abs(values["F_x_N"])
    valid = np.arange(len(tm)) < len(tm) - kernel_n // 2      # ignore the edge of 'same'
    bad = np.flatnonzero(outside & valid)
    t_settle = float(tm[bad[-1] + 1]) if len(bad) and bad[-1] + 1 < len(tm) else \
        (float(tm[0]) if not len(bad) else float("inf"))
    values["settle_time_s"] = t_settle
    values["settled"] = bool(t_settle <= t_end - 0.25 * T)
    values["drift_F_x"] = float(values["F_x_N"] / np.mean(Fx[before]) - 1) if before.any() \
        else float("nan")
    values["max_penetration_ratio"] = float(np.max(series["penetration_m"][1:]
                                                   / np.maximum(series["delta_m"][1:], 1e-12)))
    return values
