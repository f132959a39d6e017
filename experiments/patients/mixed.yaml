# Soft, fast tissue whose elements do not scale together (the fast elements 30 % stiffer,
# the slow one 20 % softer than the common scale), on a 34 mm wall; sensor gain error +3 %.
name: mixed
stiffness_scale: 0.7
time_scale: 0.7
element_stiffness_scales: [1.3, 1.3, 1.3, 0.8]
wall_thickness_m: 0.034
force_gain_error: 0.03
seed: 7
