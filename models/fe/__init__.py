"""The open finite-element study of the capsule on the abdominal wall (docs/models.md 2.7).

- :mod:`.mesh`: structured scikit-fem meshes of the layer (graded towards the surface) and of
  the creep specimen;
- :mod:`.material`: the Table I chain as a continuum (creep compliance, backward-Euler
  internal variables);
- :mod:`.layer`: the layer's plane-strain operator (splu) and its surface influence kernel;
- :mod:`.contact`: the rigid cylinder's frictional contact (active set, nodal multipliers);
- :mod:`.study`: the runs (specimen creep, Hertz, capsule runs) and their settled values.
"""
