# Plant.fmu driven as experiments/fmu_inputs/Plant_gap_step.csv drives it: the stator gap D
# steps from 10 mm to 12 mm at t = 0.5 s, the stator held still (x_s, psi_s 0), wall 26 mm.
# The reference of the co-simulation interface's test (tests/fmus/test_cosimulation.py).
format: 1
description: Plant.fmu, open loop, D steps 10 -> 12 mm at 0.5 s
fmus:
  plant: ../../fmus/Plant.fmu
inputs:
  plant.D: {step: {time_s: 0.5, before: 0.010, after: 0.012}}
  plant.x_s: 0.0
  plant.psi_s: 0.0
  plant.H: 0.026
run:
  stop_time_s: 2.0
  output_interval_s: 0.01
  rtol: 1.0e-6
