"""Simulation: the closed loop compiled to C and run over whole trials; synthetic trials."""
