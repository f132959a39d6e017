# Anchoring after insertion: the stator arrives at D = 20 mm (light contact, ~0.65 N) and the
# controller brings the force to the 2 N set point.
format: 1
system: system.yaml
description: anchoring from light contact
blocks:
  - type: force_sensor
    name: force_sensor
    force_input: plant.F_c
    seed: 1
  - type: force_control_loop
    name: loop
    tick_s: 0.005
    controller: {design: results/controller/controller.json, D0_m: 0.020}
run:
  stop_time_s: 2.0
