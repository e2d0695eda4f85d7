"""Tests of the independent-model adjustment, its stochastic model and its tests."""
