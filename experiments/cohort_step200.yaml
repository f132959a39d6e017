# 200 virtual patients through cohort_small's short scenario (lapcam.pipeline.estimation.patients, default
# CohortConfig; seed 8 as cohort_small, so its 8 patients are a different draw): the 10 mm
# wall-thickness step of closed_loop/thickness_step.yaml moved to 0.1 s and cut at 0.5 s, from
# each patient's own wall; default and retuned controller: 400 runs + 200 estimations, about
# 4 minutes on this 2-core machine with 2 workers (benchmarks/bench_sweep.py times it).
format: 1
description: 200 patients, 0.5 s wall step
cohort:
  n_patients: 200
  seed: 8
scenarios:
  - path: closed_loop/thickness_step.yaml
    name: thickness_step_short
    overrides:
      inputs: {plant.H: {step: {time_s: 0.1, before: 0.026, after: 0.036}}}
      run: {stop_time_s: 0.5}
controllers: [default, retuned]
default_controller: ../results/controller/controller.json
