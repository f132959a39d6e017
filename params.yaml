# Parameters of the pipeline stages, one section per stage (SI units unless a key names another).
# Each section is read into a frozen dataclass by its stage; an unknown key is an error.

make_creep_data:
  seed: 20180601            # the bundled data set is a pure function of this seed and Table I

fit:
  max_elements: 4           # chains of 1..max_elements Voigt elements are fitted per load

export_fmus:
  nominal_load_N: 2.0       # tissue parameters are taken at this normal force (DESIGN.md 1)
