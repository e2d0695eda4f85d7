"""Tests of the results, the text report, the figures and the JSON schemas."""
