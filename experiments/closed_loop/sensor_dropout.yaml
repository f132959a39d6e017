# The force sensor drops out (its reading freezes) for 0.5 s while the wall thickens 26 -> 30 mm over 1 s:
# the controller holds the force estimated from the Hall distance.
format: 1
system: system.yaml
description: force-sensor dropout 0.5 s during a wall change
inputs:
  plant.H: {table: {time_s: [0.0, 1.0, 2.0], value: [0.026, 0.026, 0.030]}}
blocks:
  - type: force_sensor
    name: force_sensor
    force_input: plant.F_c
    seed: 1
    dropouts: [[1.2, 1.7, stale]]   # the reading freezes (the master takes no NaN outputs)
  - type: force_control_loop
    name: loop
    tick_s: 0.005
    controller: {design: results/controller/controller.json, D0_m: 0.00935}
run:
  stop_time_s: 3.0
