"""Tests of the factorisations and the solver record (postcal.linalg)."""
