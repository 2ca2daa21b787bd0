"""Closing the loop: where a fit's residual sits, and which missing effect explains it."""
