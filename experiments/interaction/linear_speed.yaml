# Fig. 4(a) of the seed paper: horizontal force during linear motion at four speeds.
# The balance rig (models/rig.py) presses the capsule into the tissue with a dead weight of
# normal_force_N; for the first indentation_s only the weight acts (the paper's first second),
# then the tissue is driven underneath at speed_m_per_s for motion_s.
#
# motion_s: long enough for the steady contact. At speed v, tissue under the capsule is
# replaced after a transit of the contact (< 2 r = 25 mm) in 2 r / v; three transits
# (75 mm of travel) leave no trace of the indentation step (checked by the stage: the drift of
# the horizontal force over the last 10 % of the motion is reported in steady_check.csv).
# Tissue parameters: the Table I row of each run's normal force (chain_for_load), with eta
# read as kN*s/m (docs/models.md 1); they are set as start values of tissue.E1.., tissue.eta1.. .
experiment: linear_speed
motion: linear            # linear (speed_m_per_s) | pan (omega_rad_per_s) | creep (neither)
tissue_parameters: table1 # table1, or the path of a `lapcam fit` parameters.csv
eta_reading: kNs_per_m    # kNs_per_m (the project's reading) | tau_s (sensitivity only)
indentation_s: 1.0
output_interval_s: 0.01
runs:
  - {normal_force_N: 5.0, speed_m_per_s: 0.010, motion_s: 7.5}
  - {normal_force_N: 5.0, speed_m_per_s: 0.020, motion_s: 3.75}
  - {normal_force_N: 5.0, speed_m_per_s: 0.050, motion_s: 1.5}
  - {normal_force_N: 5.0, speed_m_per_s: 0.100, motion_s: 1.0}
