# The lapcam pipeline: `make run` (= dvc repro with the venv on PATH). Each stage calls one
# `lapcam` subcommand, the stage's name with hyphens for underscores; its deps are the data it
# reads and the code it runs (every lapcam module it imports: `python -m
# lapcam.pipeline.stage_deps STAGE` lists them, and tests/test_dvc_pipeline.py fails if a stage
# misses one), its params are its params.yaml section. Results folders are whole outputs; metrics and plots inside them are declared
# at the end.
stages:
  bundled_data:
    desc: "the bundled creep data set (used when data/raw/creep holds no CSV)"
    cmd: lapcam bundled-data --out data/bundled/creep
    deps:
      - models/__init__.py
      - models/errors.py
      - models/parameters.py
      - models/table1_creep_parameters.csv
      - models/tissue_models.py
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/creep/__init__.py
      - pipeline/creep/raw_format.py
      - pipeline/creep/synthetic.py
      - pipeline/files.py
      - pipeline/stages/__init__.py
      - pipeline/stages/make_creep_data.py
    params:
      - make_creep_data
    outs:
      - data/bundled/creep
  ingest:
    desc: "validate the creep CSVs into HDF5 (a bad file stops here; the previous store is kept)"
    cmd: lapcam ingest --raw data/raw/creep --bundled data/bundled/creep --out data/processed/creep.h5
    deps:
      - data/raw/creep
      - data/bundled/creep
      - models/__init__.py
      - models/errors.py
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/creep/__init__.py
      - pipeline/creep/ingest.py
      - pipeline/creep/raw_format.py
      - pipeline/creep/store.py
      - pipeline/files.py
      - pipeline/stages/__init__.py
      - pipeline/stages/ingest.py
    outs:
      - data/processed/creep.h5:
          persist: true
  fit:
    desc: "Voigt chains (Eq. 1) per load"
    cmd: lapcam fit --data data/processed/creep.h5 --out results/fit --timings results/timings
    deps:
      - data/processed/creep.h5
      - models/__init__.py
      - models/errors.py
      - models/parameters.py
      - models/table1_creep_parameters.csv
      - models/tissue_models.py
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/cost.py
      - pipeline/creep/__init__.py
      - pipeline/creep/fit.py
      - pipeline/creep/store.py
      - pipeline/files.py
      - pipeline/stages/__init__.py
      - pipeline/stages/fit.py
    params:
      - fit
    outs:
      - results/fit
  fmus:
    desc: "FMI 3.0 FMUs with the fitted tissue"
    cmd: lapcam fmus --out fmus --fit-table results/fit/parameters.csv
    deps:
      - results/fit
      - fmus/__init__.py
      - fmus/build_cache.py
      - fmus/cosimulation.c
      - fmus/cosimulation.py
      - fmus/dense_jacobian.py
      - fmus/export.py
      - fmus/model_description.py
      - fmus/units.py
      - fmus/wrapper.py
      - models/__init__.py
      - models/base.py
      - models/capsule.py
      - models/errors.py
      - models/fe/__init__.py
      - models/fe/layer.py
      - models/fe/mesh.py
      - models/geometry.py
      - models/layer_kernel.py
      - models/magnet.py
      - models/parameters.py
      - models/plant.py
      - models/plant_tissue.py
      - models/specimen.py
      - models/table1_creep_parameters.csv
      - models/tissue.py
      - models/tissue_layer.py
      - models/tissue_models.py
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/files.py
      - pipeline/stages/__init__.py
      - pipeline/stages/export_fmus.py
    params:
      - export_fmus
      - tissue
    outs:
      - fmus/CreepSpecimen.fmu
      - fmus/Tissue.fmu
      - fmus/Capsule.fmu
      - fmus/Magnet.fmu
      - fmus/Plant.fmu
      - fmus/PlantTissue.fmu
  interaction:
    desc: "the paper's rig experiments (Fig. 4)"
    cmd: lapcam interaction --out results/interaction --fmus fmus
    deps:
      - experiments/interaction
      - fmus/Tissue.fmu
      - fmus/__init__.py
      - fmus/build_cache.py
      - fmus/cosimulation.c
      - fmus/cosimulation.py
      - fmus/dense_jacobian.py
      - fmus/export.py
      - fmus/model_description.py
      - fmus/units.py
      - fmus/wrapper.py
      - models/__init__.py
      - models/base.py
      - models/capsule.py
      - models/errors.py
      - models/fe/__init__.py
      - models/fe/layer.py
      - models/fe/mesh.py
      - models/geometry.py
      - models/layer_kernel.py
      - models/magnet.py
      - models/parameters.py
      - models/plant.py
      - models/plant_tissue.py
      - models/rig.py
      - models/specimen.py
      - models/table1_creep_parameters.csv
      - models/tissue.py
      - models/tissue_layer.py
      - models/tissue_models.py
      - models/tissue_steady.py
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/cost.py
      - pipeline/control/__init__.py
      - pipeline/control/arguments.py
      - pipeline/control/arm.py
      - pipeline/cosim/__init__.py
      - pipeline/cosim/block_types.py
      - pipeline/cosim/blocks.py
      - pipeline/cosim/compiled_step.py
      - pipeline/cosim/errors.py
      - pipeline/cosim/evaluation.py
      - pipeline/cosim/events.py
      - pipeline/cosim/fmu.py
      - pipeline/cosim/graph.py
      - pipeline/cosim/integration.py
      - pipeline/cosim/jacobian.py
      - pipeline/cosim/linalg.py
      - pipeline/cosim/master.py
      - pipeline/cosim/names.py
      - pipeline/cosim/native.py
      - pipeline/cosim/plan.py
      - pipeline/cosim/radau.py
      - pipeline/cosim/recording.py
      - pipeline/cosim/ssp.py
      - pipeline/cosim/system.py
      - pipeline/cosim/system_file.py
      - pipeline/files.py
      - pipeline/parallel.py
      - pipeline/scenarios/__init__.py
      - pipeline/scenarios/interaction.py
      - pipeline/stages/__init__.py
      - pipeline/stages/interaction.py
    params:
      - interaction
    outs:
      - results/interaction
  fe:
    desc: "open finite-element study (Section IV): continuum reference against the bed and Eqs. 2-4"
    cmd: lapcam fe --out results/fe --timings results/timings --fit-table results/fit/parameters.csv --interaction results/interaction/summary.csv
    deps:
      - results/fit
      - results/interaction
      - models/__init__.py
      - models/base.py
      - models/errors.py
      - models/fe/__init__.py
      - models/fe/comparison.py
      - models/fe/config.py
      - models/fe/contact.py
      - models/fe/experiments.py
      - models/fe/layer.py
      - models/fe/material.py
      - models/fe/mesh.py
      - models/fe/study.py
      - models/layer_kernel.py
      - models/paper_contact.py
      - models/parameters.py
      - models/rig.py
      - models/table1_creep_parameters.csv
      - models/tissue.py
      - models/tissue_layer.py
      - models/tissue_layer_fe.py
      - models/tissue_models.py
      - models/tissue_steady.py
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/cost.py
      - pipeline/files.py
      - pipeline/parallel.py
      - pipeline/stages/__init__.py
      - pipeline/stages/fe.py
    params:
      - fe
    outs:
      - results/fe
  design:
    desc: "force controller (python-control)"
    cmd: lapcam design --out results/controller --fit-table results/fit/parameters.csv
    deps:
      - results/fit
      - models/__init__.py
      - models/base.py
      - models/capsule.py
      - models/errors.py
      - models/fe/__init__.py
      - models/fe/layer.py
      - models/fe/mesh.py
      - models/geometry.py
      - models/layer_kernel.py
      - models/magnet.py
      - models/magnet_statics.py
      - models/parameters.py
      - models/plant.py
      - models/plant_statics.py
      - models/table1_creep_parameters.csv
      - models/tissue.py
      - models/tissue_layer.py
      - models/tissue_models.py
      - models/tissue_steady.py
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/cost.py
      - pipeline/control/__init__.py
      - pipeline/control/controller_file.py
      - pipeline/control/design.py
      - pipeline/control/design_config.py
      - pipeline/control/envelope.py
      - pipeline/control/law.py
      - pipeline/control/linearisation.py
      - pipeline/control/loop.py
      - pipeline/control/operating_points.py
      - pipeline/files.py
      - pipeline/stages/__init__.py
      - pipeline/stages/design.py
    params:
      - design
      - tissue
    outs:
      - results/controller
  closed_loop:
    desc: "closed- vs open-loop scenarios"
    cmd: lapcam closed-loop --out results/closed_loop --timings results/timings
    deps:
      - results/controller
      - experiments/closed_loop
      - fmus/Plant.fmu
      - fmus/__init__.py
      - fmus/model_description.py
      - fmus/units.py
      - models/__init__.py
      - models/base.py
      - models/capsule.py
      - models/errors.py
      - models/fe/__init__.py
      - models/fe/layer.py
      - models/fe/mesh.py
      - models/geometry.py
      - models/layer_kernel.py
      - models/magnet.py
      - models/magnet_statics.py
      - models/parameters.py
      - models/plant.py
      - models/plant_statics.py
      - models/table1_creep_parameters.csv
      - models/tissue.py
      - models/tissue_layer.py
      - models/tissue_models.py
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/cost.py
      - pipeline/control/__init__.py
      - pipeline/control/arguments.py
      - pipeline/control/arm.py
      - pipeline/control/controller_file.py
      - pipeline/control/design_config.py
      - pipeline/control/force_control.py
      - pipeline/control/law.py
      - pipeline/control/safety.py
      - pipeline/control/sensors.py
      - pipeline/cosim/__init__.py
      - pipeline/cosim/block_types.py
      - pipeline/cosim/blocks.py
      - pipeline/cosim/compiled_step.py
      - pipeline/cosim/errors.py
      - pipeline/cosim/evaluation.py
      - pipeline/cosim/events.py
      - pipeline/cosim/fmu.py
      - pipeline/cosim/graph.py
      - pipeline/cosim/integration.py
      - pipeline/cosim/jacobian.py
      - pipeline/cosim/linalg.py
      - pipeline/cosim/master.py
      - pipeline/cosim/names.py
      - pipeline/cosim/native.py
      - pipeline/cosim/plan.py
      - pipeline/cosim/radau.py
      - pipeline/cosim/recording.py
      - pipeline/cosim/ssp.py
      - pipeline/cosim/system.py
      - pipeline/cosim/system_file.py
      - pipeline/files.py
      - pipeline/parallel.py
      - pipeline/scenarios/__init__.py
      - pipeline/scenarios/closed_loop.py
      - pipeline/stages/__init__.py
      - pipeline/stages/closed_loop.py
    params:
      - closed_loop
      - design.set_point_N      # the force band the loop is judged on is the design's
      - design.F_min_N
      - design.F_max_N
    outs:
      - results/closed_loop
  estimation:
    desc: "virtual patients: tissue estimated at insertion, controller retuned and judged"
    cmd: lapcam estimation --cohort --out results/estimation --timings results/timings --controller results/controller/controller.json --no-progress
    deps:
      - results/controller
      - fmus/__init__.py
      - fmus/build_cache.py
      - models/__init__.py
      - models/base.py
      - models/capsule.py
      - models/errors.py
      - models/fe/__init__.py
      - models/fe/config.py
      - models/fe/contact.py
      - models/fe/layer.py
      - models/fe/material.py
      - models/fe/mesh.py
      - models/fe/study.py
      - models/geometry.py
      - models/layer_kernel.py
      - models/magnet.py
      - models/magnet_statics.py
      - models/parameters.py
      - models/plant.py
      - models/plant_statics.py
      - models/table1_creep_parameters.csv
      - models/tissue.py
      - models/tissue_layer.py
      - models/tissue_layer_steady.py
      - models/tissue_models.py
      - models/tissue_steady.py
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/cost.py
      - pipeline/control/__init__.py
      - pipeline/control/arguments.py
      - pipeline/control/controller_file.py
      - pipeline/control/design.py
      - pipeline/control/design_config.py
      - pipeline/control/envelope.py
      - pipeline/control/law.py
      - pipeline/control/linearisation.py
      - pipeline/control/loop.py
      - pipeline/control/operating_points.py
      - pipeline/control/sensors.py
      - pipeline/estimation/__init__.py
      - pipeline/estimation/config.py
      - pipeline/estimation/estimator.py
      - pipeline/estimation/fe_truth.py
      - pipeline/estimation/insertion.py
      - pipeline/estimation/layer_map.py
      - pipeline/estimation/patients.py
      - pipeline/estimation/results.py
      - pipeline/estimation/retune.py
      - pipeline/files.py
      - pipeline/parallel.py
      - pipeline/stages/__init__.py
      - pipeline/stages/estimate.py
    params:
      - estimation
      - design
      - fe
      - tissue
    outs:
      - results/estimation
  report:
    desc: "the tuning report (reports/index.html)"
    cmd: lapcam report --out reports --fit results/fit --interaction results/interaction --fe results/fe --controller results/controller --closed-loop results/closed_loop --estimation results/estimation --fmi-tools benchmarks/results/cosim_comm_step.csv
    deps:
      - benchmarks/results/cosim_comm_step.csv
      - results/fit
      - results/interaction
      - results/fe
      - results/controller
      - results/closed_loop
      - results/estimation
      - fmus/__init__.py
      - fmus/model_description.py
      - fmus/units.py
      - models/__init__.py
      - models/base.py
      - models/capsule.py
      - models/errors.py
      - models/fe/__init__.py
      - models/fe/comparison.py
      - models/fe/config.py
      - models/fe/contact.py
      - models/fe/experiments.py
      - models/fe/layer.py
      - models/fe/material.py
      - models/fe/mesh.py
      - models/fe/study.py
      - models/geometry.py
      - models/layer_kernel.py
      - models/magnet.py
      - models/magnet_statics.py
      - models/paper_contact.py
      - models/parameters.py
      - models/plant.py
      - models/plant_statics.py
      - models/table1_creep_parameters.csv
      - models/tissue.py
      - models/tissue_layer.py
      - models/tissue_layer_steady.py
      - models/tissue_models.py
      - models/tissue_steady.py
      - pipeline/__init__.py
      - pipeline/cli.py
      - pipeline/config.py
      - pipeline/cost.py
      - pipeline/control/__init__.py
      - pipeline/control/arguments.py
      - pipeline/control/arm.py
      - pipeline/control/controller_file.py
      - pipeline/control/design.py
      - pipeline/control/design_config.py
      - pipeline/control/envelope.py
      - pipeline/control/law.py
      - pipeline/control/linearisation.py
      - pipeline/control/loop.py
      - pipeline/control/operating_points.py
      - pipeline/control/sensors.py
      - pipeline/cosim/__init__.py
      - pipeline/cosim/block_types.py
      - pipeline/cosim/blocks.py
      - pipeline/cosim/compiled_step.py
      - pipeline/cosim/errors.py
      - pipeline/cosim/evaluation.py
      - pipeline/cosim/events.py
      - pipeline/cosim/fmu.py
      - pipeline/cosim/graph.py
      - pipeline/cosim/integration.py
      - pipeline/cosim/jacobian.py
      - pipeline/cosim/linalg.py
      - pipeline/cosim/master.py
      - pipeline/cosim/names.py
      - pipeline/cosim/native.py
      - pipeline/cosim/plan.py
      - pipeline/cosim/radau.py
      - pipeline/cosim/recording.py
      - pipeline/cosim/ssp.py
      - pipeline/cosim/system.py
      - pipeline/cosim/system_file.py
      - pipeline/estimation/__init__.py
      - pipeline/estimation/config.py
      - pipeline/estimation/estimator.py
      - pipeline/estimation/fe_truth.py
      - pipeline/estimation/insertion.py
      - pipeline/estimation/layer_map.py
      - pipeline/estimation/patients.py
      - pipeline/estimation/results.py
      - pipeline/estimation/retune.py
      - pipeline/files.py
      - pipeline/scenarios/__init__.py
      - pipeline/scenarios/closed_loop.py
      - pipeline/stages/__init__.py
      - pipeline/stages/report.py
      - pipeline/sweep/__init__.py
      - pipeline/sweep/cohort.py
      - pipeline/sweep/config.py
      - pipeline/sweep/fmu_cache.py
      - pipeline/sweep/outputs.py
      - pipeline/sweep/runs.py
      - pipeline/sweep/runs_table.py
      - pipeline/sweep/statistics.py
    outs:
      - reports
metrics:
  - results/fit/metrics.json
  - results/controller/margins.json
  - results/closed_loop/summary.json
  - results/estimation/metrics.json
plots:
  - results/fe/fig4a.png
  - results/fe/fig4b.png
  - results/fe/indentation.png
  - results/fit/creep_fit.png
  - results/interaction/linear_speed.png
  - results/interaction/normal_force.png
  - results/interaction/linear_speed_tau_s.png
  - results/interaction/normal_force_tau_s.png
  - results/interaction/pan.png
  - results/interaction/creep.png
  - results/closed_loop/anchoring.png
  - results/closed_loop/noise_burst.png
  - results/closed_loop/pan_pi.png
  - results/closed_loop/pan_pi_over_2.png
  - results/closed_loop/pan_pi_over_6.png
  - results/closed_loop/sensor_dropout.png
  - results/closed_loop/thickness_step.png
  - results/closed_loop/tissue_soft.png
  - results/closed_loop/tissue_stiff.png
  - results/closed_loop/traverse_10mm_s.png
  - results/closed_loop/traverse_50mm_s.png
  - results/estimation/estimation.png
