"""Whole experiments as problems: the Freiburg posture lab's tilt FRFs."""
