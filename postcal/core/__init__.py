"""The ground floor: domain types and their math, without I/O.

Nothing here imports pandas, pyarrow, yaml or the reading and writing modules: the block and
its control (:mod:`postcal.core.block`), rotations and similarities (:mod:`postcal.core.rotations`).
"""
