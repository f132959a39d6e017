# Creep through the rig: the capsule's static indentation against time under each Table I
# load (no motion). The tissue's slowest element has a retardation time of 10 s (2.6 s at
# 0.5 N), so 40 s reach 98 % of the static depth. Independent references (models/rig.py):
# the closed-form static depth (F_load = L A_seg(delta) / sum 1/k_i) and the quasi-static
# rigid-contact creep delta(t); Eq. 1 scaled to the static depth is drawn for comparison only
# (the capsule is no 20 mm x 20 mm specimen: its contact area grows as it sinks).
experiment: creep
motion: creep
tissue_parameters: table1
eta_reading: kNs_per_m
indentation_s: 0.0
output_interval_s: 0.05
runs:
  - {normal_force_N: 0.5, motion_s: 40.0}
  - {normal_force_N: 1.0, motion_s: 40.0}
  - {normal_force_N: 2.0, motion_s: 40.0}
  - {normal_force_N: 3.0, motion_s: 40.0}
  - {normal_force_N: 4.0, motion_s: 40.0}
  - {normal_force_N: 5.0, motion_s: 40.0}
  - {normal_force_N: 6.0, motion_s: 40.0}
