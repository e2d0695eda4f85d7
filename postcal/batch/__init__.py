"""Many blocks in one run, locally in worker processes or on a Dask cluster (``postcal batch``).

:mod:`.jobs` (the blocks: discovery, output folder names, job keys), :mod:`.workers` (worker
processes, Dask), :mod:`.summary` (the summary table and its printed form) and :mod:`.run`
(one block, and the whole batch).
"""
