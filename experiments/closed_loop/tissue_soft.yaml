# A tissue 0.5 x as stiff as Table I (2 N row: every E_i and eta_i scaled, tau_i kept), with
# the wall thinning 30 -> 20 mm over 0.5 s from 0.5 s (as thickness_step.yaml); the stator starts
# at D = 5.37 mm, the 2 N gap of the 30 mm wall on the fitted tissue (2.06 N on this one).
format: 1
system: system.yaml
description: tissue 0.5 x Table I, wall thins 30 -> 20 mm over 0.5 s
start_values:
  tissue.E1: 6513.3
  tissue.E2: 1926.1
  tissue.E3: 1933.2
  tissue.E4: 4922.95
  tissue.eta1: 173.95
  tissue.eta2: 164.8
  tissue.eta3: 165.4
  tissue.eta4: 49947.1
inputs:
  plant.H: {table: {time_s: [0.0, 0.5, 1.0], value: [0.030, 0.030, 0.020]}}
blocks:
  - type: force_sensor
    name: force_sensor
    force_input: plant.F_c
    seed: 1
  - type: force_control_loop
    name: loop
    tick_s: 0.005
    controller: {design: results/controller/controller.json, D0_m: 0.00537}
run:
  stop_time_s: 2.5
