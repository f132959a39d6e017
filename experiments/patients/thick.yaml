# The thickest insufflated wall of Rivas et al. (46 mm), Table I tissue: at 2 N the stator
# would have to sit below the skin (D < 0).
name: thick
wall_thickness_m: 0.046
seed: 6
