# A 10 mm change of wall thickness: the wall THINS from 30 to 20 mm over 0.5 s (20 mm/s, as a
# 50 mm/s traverse over a sloping wall gives), starting at 0.5 s. The stator starts at the 2 N
# gap of the 30 mm wall (D = 5.37 mm). With D held the pull rises as (h / (h - 10 mm))^4: F_c goes
# to about 5.5 N, above F_max (overload); the controller opens the gap by 10 mm (arm <= 30 mm/s).
# A SUDDEN 10 mm thinning overloads under any controller (the force jumps before the arm can
# move: controller.json, feasibility); the design's sudden step is a thickening.
format: 1
system: system.yaml
description: wall thins 30 -> 20 mm over 0.5 s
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
