# The thinnest insufflated wall of Rivas et al. (18 mm), Table I tissue.
name: thin
wall_thickness_m: 0.018
seed: 5
