"""Statistics: least squares, estimability, distributions, tests, variance components."""
