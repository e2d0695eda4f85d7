"""Tests of the statistics against independently computed values (postcal.stats)."""
