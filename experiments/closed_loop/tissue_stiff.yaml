# A tissue 2 x as stiff as Table I (2 N row: every E_i and eta_i scaled, tau_i kept), with
# the wall thinning 30 -> 20 mm over 0.5 s from 0.5 s (as thickness_step.yaml); the stator starts
# at D = 5.37 mm, the 2 N gap of the 30 mm wall on the fitted tissue (1.97 N on this one).
format: 1
system: system.yaml
description: tissue 2 x Table I, wall thins 30 -> 20 mm over 0.5 s
start_values:
  tissue.E1: 26053.2
  tissue.E2: 7704.4
  tissue.E3: 7732.8
  tissue.E4: 19691.8
  tissue.eta1: 695.8
  tissue.eta2: 659.2
  tissue.eta3: 661.6
  tissue.eta4: 199788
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
