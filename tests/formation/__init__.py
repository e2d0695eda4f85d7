"""Tests of model formation from image measurements (postcal form)."""
