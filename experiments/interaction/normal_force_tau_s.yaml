# Fig. 4(b) with the other reading of Table I (eta printed in s read as a retardation time):
# horizontal force during linear motion at 50 mm/s under five
# normal forces. Rig, phases and tissue parameters as in linear_speed.yaml: each run uses the
# Table I row of its own normal force (chain_for_load), eta read here as a retardation time in s.
# motion_s = 1.5 s: three transits of the capsule diameter (3 * 25 mm / 50 mm/s).
experiment: normal_force_tau_s
motion: linear
tissue_parameters: table1
eta_reading: tau_s
indentation_s: 1.0
output_interval_s: 0.01
runs:
  - {normal_force_N: 1.0, speed_m_per_s: 0.050, motion_s: 1.5}
  - {normal_force_N: 2.0, speed_m_per_s: 0.050, motion_s: 1.5}
  - {normal_force_N: 3.0, speed_m_per_s: 0.050, motion_s: 1.5}
  - {normal_force_N: 4.0, speed_m_per_s: 0.050, motion_s: 1.5}
  - {normal_force_N: 5.0, speed_m_per_s: 0.050, motion_s: 1.5}
