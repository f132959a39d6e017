# Pan (Section IV): the capsule turned about the tissue normal at four rates under 2 N; the
# tissue torque against time. A pan slice at axial position l slides at omega * l; the
# innermost slices of the Tissue FMU (l = +-10 mm) are the slowest (5.2 mm/s at pi/6 rad/s),
# so motion_s is three transits of the capsule diameter at that slice's speed (at most 7 s).
experiment: pan
motion: pan
tissue_parameters: table1
eta_reading: kNs_per_m
indentation_s: 1.0
output_interval_s: 0.01
runs:
  - {normal_force_N: 2.0, omega_rad_per_s: 0.5235987755982988, motion_s: 7.0}   # pi/6
  - {normal_force_N: 2.0, omega_rad_per_s: 0.7853981633974483, motion_s: 5.0}   # pi/4
  - {normal_force_N: 2.0, omega_rad_per_s: 1.5707963267948966, motion_s: 2.5}   # pi/2
  - {normal_force_N: 2.0, omega_rad_per_s: 3.141592653589793, motion_s: 1.5}    # pi
