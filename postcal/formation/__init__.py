"""Model formation from image measurements: relative orientation and intersection."""
