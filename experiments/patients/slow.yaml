# Creep twice as slow (every retardation time doubled), mean wall.
name: slow
time_scale: 2.0
wall_thickness_m: 0.026
seed: 4
