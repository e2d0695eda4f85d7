"""The independent-model block adjustment, plain or self-calibrating, and its tests."""
