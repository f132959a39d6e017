# Twice as stiff as Table I (every element), mean wall.
name: stiff
stiffness_scale: 2.0
wall_thickness_m: 0.026
seed: 2
