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
