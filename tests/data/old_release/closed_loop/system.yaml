# Closed-loop system: Plant.fmu, the FlexiForce sensor block, and one block
# (lapcam.pipeline.controller:ForceControlLoop) holding the Hall sensor, the force controller
# with its safety layer (gains from `lapcam design`), the robot arm on D and the motion plan.
# Scenario files name this file (system: system.yaml) and add the force sensor and the loop
# (their parameters differ per scenario) and the wall thickness.
description: Plant.fmu under force control (controller + safety layer, DESIGN.md 2.5-2.6)
fmus:
  plant: ../../fmus/Plant.fmu
inputs:
  plant.H: 0.026
connections:
  - [loop.D, plant.D]
  - [loop.x_s, plant.x_s]
  - [loop.psi_s, plant.psi_s]
run:
  stop_time_s: 2.0
  output_interval_s: 0.01
  rtol: 1.0e-6
