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

export_fmus:
  nominal_load_N: 2.0       # tissue parameters are taken at this normal force (DESIGN.md 1)

design:                     # lapcam design: force controller (DESIGN.md 2.5-2.6, issue 5)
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

closed_loop:                # lapcam closed-loop: scenario metrics (issue 5)
  set_point_N: 2.0
  F_min_N: 0.5              # band of time_outside_band_s
  F_max_N: 5.0              # overload above
  fall_force_N: 0.01        # contact lost below (the pull no longer carries the weight)
  decoupling_offset_m: 0.010  # |x_s - x| above: capsule left behind
  settling_tolerance_N: 0.1 # settled: |F_c - F_final| within this
  loop_block: loop          # name of the ForceControlLoop block in the scenario files
