# Parameters of the pipeline stages, one section per stage (SI units unless a key names another).
# Each section is read into a frozen dataclass by its stage; an unknown key is an error.

make_creep_data:
  seed: 20180601            # the bundled data set is a pure function of this seed and Table I
  n_specimens: 5            # paper, Section II: five porcine specimens
  n_repeats: 5              # paper: each test repeated 5 times
  duration_s: 20.0          # length of each creep test
  frame_rate_Hz: 150.0      # camera reading the dial indicator (XIMEA xiQ, 150 fps)
  resolution_mm: 0.0254     # dial indicator division; readings are rounded to it
  reading_noise_mm: 0.0127  # sd of white Gaussian reading noise (half a division)
  specimen_compliance_cv: 0.20  # specimen scatter of each element's 1/E_i (mean over specimens = Table I)
  specimen_tau_cv: 0.10     # specimen scatter of each element's tau_i (mean over specimens = Table I)
  repeat_amplitude_cv: 0.03 # repeat-to-repeat scatter of the whole curve (mean over repeats = 1)

fit:
  max_elements: 4           # chains of 1..max_elements Voigt elements are fitted per load
  tau_start_min_s: 0.005    # log-spaced grid of starting retardation times [s]: from ...
  tau_start_max_s: 50.0     # ... to, with
  n_tau_starts: 10          # this many grid points; every n-combination is screened
  n_refined_starts: 3       # best screened starts refined by Levenberg-Marquardt
  max_iterations: 200       # Levenberg-Marquardt iterations per start and step
  confidence_level: 0.95    # of the Wald intervals in parameters.csv
  min_tests_per_load: 2     # a load with fewer tests (repeats) is a data error
  # Quality gate: a load that fails it stops `lapcam fit` (exit 2) unless --allow-poor-fit.
  # Bundled data: at most 1.3 % (0.5 N; 0.3 % from 1 N up); the pipeline test's 4 tests of
  # 10 s per load: at most 5.1 %.
  max_deviation_running_mean_pct_of_final: 10.0  # |running mean of (data - fit)| [% of final]
  min_duration_s: 5.0       # shortest record [s] (Table I's slowest retardation time is ~10 s)

tissue:                     # the tissue model of the loop (docs/models.md 2.2, 2.10): Plant and PlantTissue FMUs, design, estimation, sweeps
  model: layer                # bed (Winkler bed) or layer (viscoelastic bonded layer, FE-consistent)

export_fmus:
  nominal_load_N: 2.0       # tissue parameters are taken at this normal force (docs/models.md 1)

design:                     # lapcam design: force controller (docs/models.md 2.5-2.6)
  set_point_N: 2.0          # contact-force set point
  F_min_N: 0.5              # fall limit of the band
  F_max_N: 5.0              # damage limit of the band
  sample_time_s: 0.01       # FlexiForce sampling, 100 Hz = controller rate
  force_sensor_lag_s: 0.005 # first-order acquisition filter of the force sensor
  computation_delay_samples: 1  # command applied one sample after the measurement
  arm_natural_frequency_Hz: 4.0 # robot arm on D: 2nd order
  arm_damping: 0.8
  arm_rate_limit_m_per_s: 0.030 # 30 mm/s
  D_min_m: 0.0              # arm range on D
  D_max_m: 0.060
  default_wall_m: 0.026     # operating points: default wall, and (Rivas et al.) ...
  thin_wall_m: 0.018        # ... thinnest and ...
  thick_wall_m: 0.046       # ... thickest insufflated walls
  disturbance_step_m: 0.010 # wall-thickness step the loop must reject
  settling_tolerance_N: 0.1 # settled: |F_c - F_op| within this from then on
  settling_time_spec_s: 1.0
  phase_margin_spec_deg: 45.0
  gain_margin_spec_dB: 6.0
  controller_type: PI       # PI or PID (derivative with first-order filter)
  derivative_filter_s: 0.02
  kp_min_m_per_N: 1.0e-4    # log-spaced gain search grid
  kp_max_m_per_N: 0.05
  ki_min_m_per_Ns: 1.0e-4
  ki_max_m_per_Ns: 0.5
  n_grid: 40
  kd_ratios_s: [0.0]        # PID only: Kd = ratio * Kp
  margin_buffer_deg: 3.0    # the design keeps this much beyond the PM spec ...
  margin_buffer_dB: 1.0     # ... and the GM spec (model error)
  step_duration_s: 3.0      # length of the simulated disturbance responses

closed_loop:                # lapcam closed-loop: scenario metrics (set point and band: design)
  fall_force_N: 0.01        # contact lost below (the pull no longer carries the weight)
  decoupling_offset_m: 0.010  # |x_s - x| above: capsule left behind
  settling_tolerance_N: 0.1 # settled: |F_c - F_final| within this
  loop_block: loop          # name of the ForceControlLoop block in the scenario files
  workers: 2                # processes running the scenario x mode runs in parallel (1: serial)
  max_outside_band_fraction: 0.02  # closed-loop acceptance: <= 2 % of a run outside [F_min, F_max]

sweep:                      # lapcam sweep: virtual-patient cohort sweeps on dask
  workers: 2                # local cluster: worker processes without --workers
  threads_per_worker: 1     # the master is single-threaded Python: one thread per process
  allowed_failures: 3       # a task whose worker died is rescheduled this often, then fails
  worker_memory_limit: auto # dask memory_limit per local worker ("auto": RAM / workers)
  fmu_cache_dir: ""         # worker FMU cache folder; "" = <system temp>/lapcam-fmu-cache
  confidence_level: 0.95    # Wilson intervals of rates, bootstrap intervals of means
  bootstrap_samples: 2000   # percentile-bootstrap resamples of each mean
  bootstrap_seed: 0
  percentiles: [5, 50, 95]  # of min/max F_c, time outside the band, RMS error
  table_interval_s: 2.0     # runs.h5 is rewritten at most this often while results arrive

estimation:                 # lapcam estimation: tissue estimation at insertion, retune
  window_s: 3.0             # insertion test: D held this long after first touch
  sample_time_s: 0.01       # force sensor and ribbon potentiometers, 100 Hz
  n_potentiometers: 2       # ribbon potentiometers, each reading the contact arc; mean used
  anchoring_force_N: 2.0    # the held gap aims at this force on the template tissue
  n_hall_at_touch: 10       # Hall readings averaged at first touch to see the wall
  hall_sample_time_s: 0.007 # Hall-effect distance estimate, one per 7 ms (docs/models.md 2.5)
  truth_rtol: 1.0e-6        # CVODES tolerances of a simulated plant's window (bed; fe_truth false)
  truth_atol: 1.0e-8
  fe_truth: true            # layer tissue: the truth from FE runs (fe: section); false: the plant
  fe_truth_cache: true      # keep FE truth runs by content in $LAPCAM_BUILD_CACHE/fe-truth/
  template_load_N: 2.0      # Table I row the estimator scales
  force_calibration: hall   # hall: FlexiForce offset from the Hall-sensor force; none: raw
  calibration_start_s: 1.0  # quasi-static part of the window (calibration, wall)
  fit_start_s: 0.02         # samples before this are left out (contact still forming)
  gn_max_iterations: 40     # Gauss-Newton / Levenberg
  gn_step_tolerance: 1.0e-9 # on the log scales
  gn_initial_damping: 1.0e-3
  max_abs_log_scale: 3.0    # scales kept in [e^-3, e^3]
  ci_z: 1.96                # 95 % intervals
  check_force_N: 2.0        # truth checks: static indentation and steady drag at this force ...
  check_speed_m_per_s: 0.020  # ... and this sliding speed
  retune_n_grid: 20         # gain grid of the retune (per axis; the design stage uses 40)
  D_margin_m: 0.002         # range of D kept in reserve when choosing a feasible set point
  set_point_step_N: 0.05    # a lowered set point is rounded down to this
  cohort: {}                # CohortConfig overrides for --cohort (pipeline/patients.py)
  cohort_size: 20           # `lapcam estimation --cohort` (the pipeline's stage): patients ...
  cohort_seed: 0            # ... sampled with this seed
  workers: 2                # processes estimating patients in parallel

interaction:                # lapcam interaction: the paper's rig experiments (Fig. 4)
  workers: 2                # processes running the runs in parallel (1 = in the stage's process)
  rtol: 1.0e-6              # master's relative tolerance (absolute: rtol x each state's nominal)
  native_rtol: 1.0e-8       # CVODES rtol = atol of --backend native (min with rtol)

fe:                         # lapcam fe: the open finite-element study (docs/models.md 2.7, docs/fe_study.md)
  specimen_height_m: 0.030  # h0 of the creep specimens (assumption: the paper's FE thickness)
  nu: 0.45                  # Poisson's ratio of every chain element (assumption; 0.49 sensitivity)
  thickness_m: 0.030        # the paper's FE layer, fixed on its far side
  thickness_study_m: [0.018, 0.030, 0.046]  # wall thickness runs (Rivas et al.: 18-46 mm)
  radius_m: 0.0125          # capsule (docs/models.md 2.3)
  length_m: 0.080
  mu_static: 0.1            # the paper's FE friction
  mu_dynamic: 0.075
  indentation_s: 1.0        # the paper's first step
  travel_m: 0.040           # motion: the same travel at every speed (settle check in runs.csv)
  h_surface_m: 0.00025      # element size along the surface strip (9-node quads: nodes every h/2)
  h_max_m: 0.004            # largest element of the graded mesh
  mesh_ratio: 1.2           # growth of the graded elements
  end_distance_m: 0.060     # strip to domain end (domain_length check doubles it)
  travel_step_m: 0.000025   # capsule travel per motion step (backward Euler is first order)
  dt_first_s: 0.0005        # indentation: first step, growth, largest step
  dt_growth: 1.15
  dt_max_s: 0.02
  creep_duration_s: 40.0    # specimen creep test
  settle_tolerance: 0.01    # settled: F_x (1 mm running mean) within 1 % of its final value
  refinement_factor: 2.0    # mesh and time-step refinement: three levels, this ratio apart
  hertz_h_surface_m: 0.0001 # Hertz check mesh at the contact (half-width 2 mm)
  fig4a_force_N: 5.0        # Fig. 4(a): normal force and speeds
  fig4a_speeds_m_per_s: [0.010, 0.020, 0.050, 0.100]
  fig4b_speed_m_per_s: 0.050  # Fig. 4(b): speed and normal forces
  fig4b_forces_N: [1.0, 2.0, 3.0, 4.0, 5.0]
  thickness_force_N: 2.0    # wall thickness runs
  thickness_speed_m_per_s: 0.050
  indentation_forces_N: [0.5, 1.0, 2.0, 4.0, 6.0]  # indentation group: pressed at rest by each force ...
  indentation_duration_s: 20.0  # ... for this long (the FE's press steps as for every run)
  indentation_sample_times_s: [1.0, 5.0, 20.0]  # comparison.csv's indentation rows (<= the duration)
  layer_grid: plant         # the layer model's grid for the comparison: plant (40 cells), fmu (60) or none (not run)
  layer_workers: 1          # processes running the layer model beside the FE (0: after it, in the stage's)
