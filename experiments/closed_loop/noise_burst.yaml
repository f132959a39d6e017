# A 1 s burst of force-sensor noise (sigma 0.5 N instead of 0.02 N) at a 26 mm wall.
format: 1
system: system.yaml
description: burst of sensor noise
blocks:
  - type: force_sensor
    name: force_sensor
    force_input: plant.F_c
    seed: 1
    noise_bursts: [[1.0, 2.0, 0.5]]
  - type: force_control_loop
    name: loop
    tick_s: 0.005
    controller: {design: results/controller/controller.json, D0_m: 0.00935}
run:
  stop_time_s: 3.0
