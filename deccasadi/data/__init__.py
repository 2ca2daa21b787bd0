"""Measured data in the forms the fit needs: trial files, fit conditions, the Freiburg
lab's FRF estimator and FRF files."""
