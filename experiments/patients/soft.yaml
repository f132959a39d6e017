# Half as stiff as Table I (every element), mean wall.
name: soft
stiffness_scale: 0.5
wall_thickness_m: 0.026
seed: 3
