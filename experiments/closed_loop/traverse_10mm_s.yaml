# Traverse of 100 mm at 10 mm/s while the wall thickens from 20 to 40 mm (linearly, over the
# traverse); the stator starts at the 2 N gap of the 20 mm wall (D = 16 mm).
system: system.yaml
description: 100 mm traverse at 10 mm/s, wall 20 -> 40 mm
inputs:
  plant.H: {table: {time_s: [0.0, 0.5, 10.5], value: [0.020, 0.020, 0.040]}}
blocks:
  - class: lapcam.pipeline.controller:ForceSensor
    name: force_sensor
    force_input: plant.F_c
    seed: 1
  - class: lapcam.pipeline.controller:ForceControlLoop
    name: loop
    tick_s: 0.005
    controller: {design: results/controller/controller.json, D0_m: 0.016}
    plan: {time_s: [0.0, 0.5, 10.5], x_s_m: [0.0, 0.0, 0.1], psi_s_rad: [0.0, 0.0, 0.0]}
run:
  stop_time_s: 11.5
