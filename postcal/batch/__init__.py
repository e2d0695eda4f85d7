"""Many blocks in one run, locally in worker processes or on a Dask cluster."""
