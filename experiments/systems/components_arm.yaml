# components.yaml with a robot arm between the controller and D: the 100 Hz command drives a
# 2nd-order arm (lapcam.pipeline.control.arm.Arm: 4 Hz, damping 0.8, 30 mm/s, 0-60 mm)
# whose position reaches the magnet gap as a continuous trajectory, as a real arm's
# does, instead of a jump of D at every sample. benchmarks/bench_cosim.py --arm.
# Capsule, tissue (on the Plant's mesh) and magnet FMUs connected as inside Plant.fmu
# (lapcam.models.plant): the same system as plant.yaml, wired by the master.
# The stator geometry h = H + D + e_s + e_r - delta (docs/models.md 2.4; e_s = 10 mm, e_r = 6 mm)
# is a linear combination in the connection list.
format: 1
description: Capsule + PlantTissue + Magnet, the proportional controller driving a robot arm on D
fmus:
  capsule: ../../fmus/Capsule.fmu
  tissue: ../../fmus/PlantTissue.fmu
  magnet: ../../fmus/Magnet.fmu
initial_states_from: ../../fmus/Plant.fmu   # the Plant's rest state (same state names)
inputs:
  stator.H: {step: {time_s: 1.0, before: 0.026, after: 0.030}}
  stator.x_s: {ramp: {start_s: 0.5, slope_per_s: 0.01, stop_s: 2.5}}
  stator.psi_s: 0.0
connections:
  - [capsule.delta, tissue.delta]
  - [capsule.v_x, tissue.v]
  - [capsule.omega, tissue.omega]
  - [stator.x_s - capsule.x, magnet.dx]
  - [stator.H + controller.D + 0.010 + 0.006 - capsule.delta, magnet.h]
  - [stator.psi_s - capsule.psi, magnet.dpsi]
  - [magnet.F_x, capsule.F_mx]
  - [magnet.F_y, capsule.F_my]
  - [magnet.T, capsule.T_m]
  - [tissue.F_n, capsule.F_n]
  - [tissue.F_x, capsule.F_x]
  - [tissue.T, capsule.T_t]
blocks:
  - type: proportional_force_controller
    arm: {}
    name: controller
    sample_time_s: 0.01
    force_input: tissue.F_n
    set_point_N: 2.0
    gain_m_per_N: 0.002
    D0_m: 0.010
run:
  stop_time_s: 3.0
  output_interval_s: 0.01
  rtol: 1.0e-6
