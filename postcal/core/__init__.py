"""The ground floor: the domain types and their math, without I/O.

Nothing here imports pandas, pyarrow, yaml or the reading and writing modules:

- :mod:`~postcal.core.block`: the block and its control (Block, Control, the row kinds);
- :mod:`~postcal.core.rotations`: rotations and similarities;
- :mod:`~postcal.core.parameters`: the named deformation parameters and the p field;
- :mod:`~postcal.core.geometry`: model frames, direction tangents, heights;
- :mod:`~postcal.core.design`: the Jacobians, the tie pairs and their discrepancies;
- :mod:`postcal.stats` (the floor above): least squares (:mod:`~postcal.stats.normals`),
  estimability, the distributions of the tests, data snooping.
"""
