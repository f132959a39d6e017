"""The truth of the insertion test from the finite-element study's runs, cached by content.

For a virtual patient (its chain, its wall H) three runs of the FE study's machinery
(:mod:`lapcam.models.fe.study`: :class:`CapsuleRun`, :func:`simulate_capsule`, the layer's
contact solver; no second FE):

- **insertion creep record**: the capsule pressed by a constant normal force ``hold_force_N``
  (a step at t = 0, the FE's load control) and held for the window, one motion step after it
  (not used): indentation, normal force and contact arc at every FE step. The held gap of the
  real test (D fixed, the pull rising as the capsule sinks) is mapped onto this run by holding
  the force the gap gives at rest from the first instant (``insertion.hold_force_N``); what
  that costs is in docs/validation.md.
- **drag**: the capsule pressed by ``check_force_N`` for the FE's ``indentation_s`` and slid
  at ``check_speed_m_per_s`` over the FE's ``travel_m``: the settled pressure drag and depth
  (:func:`steady_values`, the FE study's means over the last 10 % of the travel).
- **static indentation**: the relaxed contact (t -> infinity) at ``check_force_N``, the FE's
  own frictionless rigid-cylinder contact (nodal Lagrange multipliers) on the layer at its
  relaxed modulus ``1 / D(inf)`` -- the backward-Euler FE's limit, not a long run.

The potentiometers' arc is not taken from the FE: its contact angles resolve the edge only to
its node spacing (0.125 mm on the shipped mesh: the arc of a 2 N press moves in steps of 8 %,
and the node just outside stays out while the depth creeps on), so the arc the sensors read is
the layer's elastic contact arc at the FE's depth (:mod:`.layer_map`, at the patient's true
wall). The FE's nodal arc is kept (``fe_arc_m``) to compare.

Cache: every result is stored under ``$LAPCAM_BUILD_CACHE/fe-truth/<key>.npz`` with the key's
document inside it; the key is the SHA-256 of that document, which holds everything physical
(chain, wall, forces, speed, window, the ``fe:`` section) and the hash of the FE code's source
(the ``models/fe`` modules a run executes, and this module). Without LAPCAM_BUILD_CACHE nothing is cached. An entry
that does not load, or whose stored document is not the one its name stands for, is an error
(one line naming the file); nothing is written half (atomic writes).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from lapcam.models.errors import DataError, ParameterError
from lapcam.models.parameters import VoigtChain

#: Bumped when what an entry holds changes.
FE_TRUTH_FORMAT = 1
CACHE_ENV = "LAPCAM_BUILD_CACHE"
CACHE_FOLDER = "fe-truth"
RECORD_KEYS = ("time_s", "delta_m", "fe_arc_m", "F_n_N")
CHECK_KEYS = ("static_indentation_m", "drag_N", "drag_depth_m", "drag_horizontal_force_N")


#: The FE study's modules a truth run executes (the FE code hashed into the key).
FE_MODULES = ("__init__.py", "config.py", "contact.py", "layer.py", "material.py", "mesh.py",
              "study.py")


def fe_source_sha256() -> str:
    """SHA-256 over the FE code a truth run executes (``models/fe``: FE_MODULES) and this
    module, in that order."""
    import lapcam.models.fe as fe_pkg
    h = hashlib.sha256()
    folder = Path(fe_pkg.__file__).parent
    files = [folder / name for name in FE_MODULES] + [Path(__file__)]
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def key_document(chain: VoigtChain, wall_thickness_m: float, hold_force_N: float,
                 window_s: float, check_force_N: float, check_speed_m_per_s: float,
                 fe_config) -> dict:
    """Everything physical an FE truth depends on (module docstring)."""
    return {"format": FE_TRUTH_FORMAT,
            "chain": {"stiffness_N_per_m": [float(v) for v in chain.stiffness_N_per_m],
                      "viscosity_Ns_per_m": [float(v) for v in chain.viscosity_Ns_per_m]},
            "wall_thickness_m": float(wall_thickness_m), "hold_force_N": float(hold_force_N),
            "window_s": float(window_s), "check_force_N": float(check_force_N),
            "check_speed_m_per_s": float(check_speed_m_per_s),
            "fe": {k: (list(v) if isinstance(v, tuple) else v)
                   for k, v in asdict(fe_config).items()},
            "fe_source_sha256": fe_source_sha256()}


def key_of(doc: dict) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _runs(chain, H, fe_config, hold_force_N, window_s, check_force_N, check_speed_m_per_s):
    from lapcam.models.fe.study import CapsuleRun
    disc = fe_config.discretisation()
    common = dict(thickness_m=H, radius_m=fe_config.radius_m, length_m=fe_config.length_m,
                  mu_static=fe_config.mu_static, mu_dynamic=fe_config.mu_dynamic)
    creep = CapsuleRun("estimation_creep", hold_force_N, 1.0, chain, "kNs_per_m",
                       indentation_s=window_s, travel_m=disc.travel_step_m, **common)
    slide = CapsuleRun("estimation_drag", check_force_N, check_speed_m_per_s, chain,
                       "kNs_per_m", indentation_s=fe_config.indentation_s,
                       travel_m=fe_config.travel_m, **common)
    return disc, creep, slide


def compute_fe_truth(chain: VoigtChain, wall_thickness_m: float, hold_force_N: float,
                     window_s: float, check_force_N: float, check_speed_m_per_s: float,
                     fe_config) -> dict:
    """The three FE runs of one patient (module docstring): the creep record (RECORD_KEYS,
    arrays at the FE's steps within the window) and the checks (CHECK_KEYS), ``wall_s``."""
    from lapcam.models.fe.contact import ContactState, solve_step
    from lapcam.models.fe.material import ContinuumChain
    from lapcam.models.fe.study import (
        MAX_EXTENT,
        KernelCache,
        simulate_capsule,
        steady_values,
    )
    started = time.perf_counter()
    H = float(wall_thickness_m)
    disc, creep, slide = _runs(chain, H, fe_config, hold_force_N, window_s, check_force_N,
                               check_speed_m_per_s)
    material = ContinuumChain.from_specimen(chain, fe_config.specimen_height_m, fe_config.nu)
    kernels = KernelCache()
    # the sliding run first: its kernel reaches furthest, the others reuse it
    s_series = simulate_capsule(slide, material, disc, kernels)
    steady = steady_values(slide, s_series, fe_config.settle_tolerance)
    c_series = simulate_capsule(creep, material, disc, kernels, keep_forces=True)
    r, L = creep.radius_m, creep.length_m
    kernel = c_series["_kernel"]
    keep = c_series["time_s"] <= window_s * (1 + 1e-12)
    arc = r * (c_series["theta_F_rad"][keep] + c_series["theta_B_rad"][keep])
    # the relaxed contact: the FE contact solver on the layer at the relaxed modulus
    wmax = MAX_EXTENT * r
    n = 2 * int(math.ceil(wmax / kernel.spacing_m / 2))
    nodes = np.arange(-n, n + 1) + n
    xs = (nodes - n) * kernel.spacing_m
    G = kernel.matrix(nodes, nodes) / material.relaxed_modulus_Pa
    res = solve_step(x_ref=xs, nodes=nodes, base=np.zeros((len(nodes), 2)), G=G,
                     prev_positions=np.stack([xs, np.zeros(len(nodes))], axis=1), X=0.0,
                     X_prev=0.0, delta_prev=0.0, delta_guess=steady["delta_m"],
                     P=check_force_N / L, r=r, mu_s=0.0, mu_d=0.0, state=ContactState(),
                     gap_tol_m=1e-6 * max(steady["delta_m"], 1e-5))
    if res.active[0] or res.active[-1]:
        raise ParameterError(f"fe truth: the relaxed contact at {check_force_N} N extends "
                             f"beyond {MAX_EXTENT} r")
    return {"time_s": c_series["time_s"][keep], "delta_m": c_series["delta_m"][keep],
            "fe_arc_m": arc, "F_n_N": c_series["F_n_N"][keep],
            "static_indentation_m": float(res.delta_m),
            "drag_N": float(steady["pressure_drag_N"]), "drag_depth_m": float(steady["delta_m"]),
            "drag_horizontal_force_N": float(steady["F_x_N"]),
            "wall_s": time.perf_counter() - started}


def cache_folder() -> Path | None:
    root = os.environ.get(CACHE_ENV)
    return Path(root) / CACHE_FOLDER if root else None


def read_entry(path: Path, doc: dict) -> dict:
    """A cached truth, checked: a file that does not load, lacks an array or holds another
    key's document is a DataError naming it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            stored = json.loads(str(z["key_json"]))
            out = {k: np.array(z[k]) for k in RECORD_KEYS}
            out.update({k: float(z[k]) for k in CHECK_KEYS + ("wall_s",)})
    except Exception as exc:   # truncated zip, missing array, bad JSON: all one answer
        raise DataError(f"FE truth cache entry is corrupt ({type(exc).__name__}: {exc}); "
                        f"delete it to recompute", file=path) from None
    if stored != doc:
        diff = sorted(k for k in set(stored) | set(doc) if stored.get(k) != doc.get(k))
        raise DataError(f"FE truth cache entry holds the key of another parameter set "
                        f"(differs in {diff}); delete it to recompute", file=path)
    return out


def write_entry(path: Path, doc: dict, truth: dict) -> None:
    from lapcam.pipeline.files import atomic_write
    buf = io.BytesIO()
    np.savez(buf, key_json=np.array(json.dumps(doc, sort_keys=True)),
             **{k: np.asarray(truth[k], dtype=float) for k in RECORD_KEYS + CHECK_KEYS
                + ("wall_s",)})
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(buf.getvalue()))


def fe_truth(chain: VoigtChain, wall_thickness_m: float, hold_force_N: float, window_s: float,
             check_force_N: float, check_speed_m_per_s: float, fe_config,
             use_cache: bool = True) -> dict:
    """:func:`compute_fe_truth`, from the cache when an entry has the same key (module doc);
    ``cached`` True when it came from the cache."""
    doc = key_document(chain, wall_thickness_m, hold_force_N, window_s, check_force_N,
                       check_speed_m_per_s, fe_config)
    folder = cache_folder() if use_cache else None
    path = folder / f"{key_of(doc)}.npz" if folder is not None else None
    if path is not None and path.exists():
        out = read_entry(path, doc)
        out["cached"] = True
        return out
    out = compute_fe_truth(chain, wall_thickness_m, hold_force_N, window_s, check_force_N,
                           check_speed_m_per_s, fe_config)
    if path is not None:
        write_entry(path, doc, out)
    out["cached"] = False
    return out
