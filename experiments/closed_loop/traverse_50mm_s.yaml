# Traverse of 100 mm at 50 mm/s while the wall thickens from 20 mm to the thickest insufflated
# wall, 46 mm (Rivas et al.; linearly over the traverse). The stator starts at the 2 N gap of the
# 20 mm wall (D = 15.32 mm). A 40 mm wall leaves a held stator at 0.16 N: out of the band but
# still holding; beyond 45.2 mm a held stator's pull no longer carries the weight and the capsule
# falls. The controller closes the gap to D = 0 (reached at H = 35.4 mm, the thickest wall on
# which 2 N is reachable) and then holds 0.66 N at 46 mm, inside the band.
format: 1
system: system.yaml
description: 100 mm traverse at 50 mm/s, wall 20 -> 46 mm
inputs:
  plant.H: {table: {time_s: [0.0, 0.5, 2.5], value: [0.020, 0.020, 0.046]}}
blocks:
  - type: force_sensor
    name: force_sensor
    force_input: plant.F_c
    seed: 1
  - type: force_control_loop
    name: loop
    tick_s: 0.005
    controller: {design: results/controller/controller.json, D0_m: 0.01532}
    plan: {time_s: [0.0, 0.5, 2.5], x_s_m: [0.0, 0.0, 0.1], psi_s_rad: [0.0, 0.0, 0.0]}
run:
  stop_time_s: 3.5
