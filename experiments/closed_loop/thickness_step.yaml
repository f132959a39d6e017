# A 10 mm step in wall thickness (26 -> 36 mm) at 0.5 s.
system: system.yaml
description: 10 mm wall-thickness step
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
