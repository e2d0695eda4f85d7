"""Tests of the simulator against its exact forward model."""
