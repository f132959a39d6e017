# plant.yaml with a robot arm between the controller and D: the 100 Hz command drives a
# 2nd-order arm (lapcam.pipeline.controller.Arm: 4 Hz, damping 0.8, 30 mm/s, 0-60 mm)
# whose position reaches the magnet gap as a continuous trajectory, as a real arm's
# does, instead of a jump of D at every sample. benchmarks/bench_cosim.py --arm.
# The composed Plant FMU alone, the stator gap D driven by a 100 Hz proportional force
# controller (closed-loop-sized); the wall thickens by 4 mm at t = 1 s.
description: Plant.fmu, the proportional controller driving a robot arm on D
fmus:
  plant: ../../fmus/Plant.fmu
inputs:
  plant.H: {step: {time_s: 1.0, before: 0.026, after: 0.030}}
  plant.x_s: {ramp: {start_s: 0.5, slope_per_s: 0.01, stop_s: 2.5}}
connections:
  - [controller.D, plant.D]
blocks:
  - class: lapcam.pipeline.cosim_blocks:ProportionalForceController
    arm: {}
    name: controller
    sample_time_s: 0.01
    force_input: plant.F_c
    set_point_N: 2.0
    gain_m_per_N: 0.002
    D0_m: 0.010
run:
  stop_time_s: 3.0
  output_interval_s: 0.01
  rtol: 1.0e-6
