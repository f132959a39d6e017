# The design cohort: 200 virtual patients (lapcam.pipeline.estimation.patients, default
# CohortConfig: stiffness and time scale log-normal, 95 % within a factor 2 of Table I's 2 N row;
# wall 18-46 mm, mean 26 mm; FlexiForce gain error and hysteresis per patient). Each patient
# starts at rest at the 2 N gap of its own wall (clipped to the arm's range) and goes through
#   - wall_step_up: the design's disturbance, a sudden 10 mm thickening at 0.5 s from the
#     patient's own wall (the template is closed_loop/thickness_step.yaml with its input replaced),
#   - thickness_step: closed_loop/thickness_step.yaml as written (from the patient's wall),
#   - traverse_50mm_s: 100 mm at 50 mm/s over the scenario's own 20 -> 46 mm wall,
# with the default controller (results/controller/controller.json), the controller retuned from
# the patient's insertion measurement (lapcam.pipeline.estimation), and D held (open loop):
# 200 x 3 x 3 = 1800 runs of 2-3.5 simulated seconds. That is a cluster's job (README: Sweeps);
# experiments/cohort_small.yaml is the quick check.
format: 1
description: design cohort, 200 patients
cohort:
  n_patients: 200
  seed: 2026
scenarios:
  - path: closed_loop/thickness_step.yaml
    name: wall_step_up
    overrides:
      inputs: {plant.H: {step: {time_s: 0.5, before: 0.026, after: 0.036}}}
      run: {stop_time_s: 2.0}
  - closed_loop/thickness_step.yaml
  - path: closed_loop/traverse_50mm_s.yaml
    wall: scenario
controllers: [default, retuned, open]
default_controller: ../results/controller/controller.json
