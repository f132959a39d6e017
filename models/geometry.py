"""The stator-rotor geometry shared by the models and the pipeline (docs/models.md 2.4).

The magnets' centre distance h, the wall thickness H, the stator-to-skin gap D, the magnets'
depths in their housings e_s (stator) and e_r (rotor) and the capsule's indentation delta are
tied by one relation, ``h = H + D + e_s + e_r - delta``. Every place that needs one of these
from the others calls a function here, so the relation is written once. The functions take
floats or CasADi symbols; the order of the operations is fixed (same rounding everywhere).
"""

from __future__ import annotations


def centre_distance_m(wall_m, gap_m, e_s_m, e_r_m, delta_m):
    """Stator-rotor magnet centre distance ``h = H + D + e_s + e_r - delta`` [m]."""
    return wall_m + gap_m + e_s_m + e_r_m - delta_m


def stator_gap_m(distance_m, wall_m, e_s_m, e_r_m, delta_m):
    """Stator-to-skin gap ``D = h - H - e_s - e_r + delta`` [m] that gives distance h."""
    return distance_m - wall_m - e_s_m - e_r_m + delta_m


def wall_thickness_m(distance_m, gap_m, e_s_m, e_r_m, delta_m):
    """Wall thickness ``H = h - D - e_s - e_r + delta`` [m] seen at distance h and gap D."""
    return distance_m - gap_m - e_s_m - e_r_m + delta_m
