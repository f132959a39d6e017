# Table I at 2 N on the mean 26 mm wall (the design's nominal plant). SI units.
name: nominal
template_load_N: 2.0
stiffness_scale: 1.0
time_scale: 1.0
wall_thickness_m: 0.026
seed: 1
