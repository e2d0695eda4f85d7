"""Tests of the ground floor: model geometry, the design, invariants (postcal.core)."""
