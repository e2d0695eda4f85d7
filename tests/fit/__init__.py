"""Tests of the two fitters and the frozen reference values of whole solves (postcal.fit)."""
