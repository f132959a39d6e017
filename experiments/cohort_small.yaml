# The quick check of `lapcam sweep`: 8 virtual patients (lapcam.pipeline.estimation.patients,
# default CohortConfig: stiffness and time scale log-normal, factor 2; wall 18-46 mm, mean
# 26 mm), one short scenario: the 10 mm wall-thickness step of closed_loop/thickness_step.yaml
# moved to 0.1 s and cut at 0.5 s (the dip and the start of the recovery). The step starts from
# each patient's own wall. Default and retuned controller: 16 runs.
format: 1
description: quick check, 8 patients, 0.5 s wall step
cohort:
  n_patients: 8
  seed: 8
scenarios:
  - path: closed_loop/thickness_step.yaml
    name: thickness_step_short
    overrides:
      inputs: {plant.H: {step: {time_s: 0.1, before: 0.026, after: 0.036}}}
      run: {stop_time_s: 0.5}
controllers: [default, retuned]
default_controller: ../results/controller/controller.json
