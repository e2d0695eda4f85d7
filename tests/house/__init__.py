"""Tests of the package as a whole: its plan, its import cost, its documentation."""
