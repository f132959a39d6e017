# A tissue 0.5 x as stiff as Table I (2 N row: every E_i and eta_i scaled, tau_i kept), with the
# 10 mm wall step at 0.5 s.
system: system.yaml
description: tissue 0.5 x Table I, 10 mm wall step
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
  plant.H: {step: {time_s: 0.5, before: 0.026, after: 0.036}}
blocks:
  - class: lapcam.pipeline.controller:ForceSensor
    name: force_sensor
    force_input: plant.F_c
    seed: 1
  - class: lapcam.pipeline.controller:ForceControlLoop
    name: loop
    tick_s: 0.005
    controller: {design: results/controller/controller.json, D0_m: 0.010}
run:
  stop_time_s: 2.5
