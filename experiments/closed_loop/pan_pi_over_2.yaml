# Pan at pi/2 rad/s for 2 s (stator yaw ramp), wall 26 mm.
format: 1
system: system.yaml
description: pan at pi/2 rad/s
blocks:
  - type: force_sensor
    name: force_sensor
    force_input: plant.F_c
    seed: 1
  - type: force_control_loop
    name: loop
    tick_s: 0.005
    controller: {design: results/controller/controller.json, D0_m: 0.00935}
    plan: {time_s: [0.0, 0.5, 2.5], x_s_m: [0.0, 0.0, 0.0], psi_s_rad: [0.0, 0.0, 3.141592653589793]}
run:
  stop_time_s: 3.0
