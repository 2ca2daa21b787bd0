"""One condition to fit: a stimulus on the model grid and the measured cycle average."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError

__all__ = ["FitCondition"]


@dataclass
class FitCondition:
    """One condition to fit: its stimulus (on the model grid) and the measured
    cycle-averaged, zero-mean LS and TS (one cycle, on the same grid).

    ``cycles`` optionally holds the individual cycles that were averaged: ``{"indices": [the
    cycles' numbers in the trial, 0-based], "LS": (K, n), "TS": (K, n)}`` on the model grid.
    Their spread about their mean, less the model's own cycle-to-cycle change, estimates the
    noise of the average, its spectrum included (docs/model.md, "Identifiability").
    """

    name: str
    stimulus: object
    measured: dict
    cycles: dict | None = field(default=None)

    def __post_init__(self):
        n = self.stimulus.n
        for k in ("LS", "TS"):
            y = np.asarray(self.measured[k], float)
            if y.shape != (n,):
                raise InputError(f"condition {self.name}: measured {k} has {y.shape} samples, expected ({n},)")
            if not np.all(np.isfinite(y)):
                raise InputError(f"condition {self.name}: measured {k} has non-finite values")
            self.measured[k] = y - y.mean()
        if self.cycles is not None:
            for k in ("LS", "TS"):
                c = np.asarray(self.cycles[k], float)
                if c.ndim != 2 or c.shape[1] != n or c.shape[0] != len(self.cycles["indices"]):
                    raise InputError(f"condition {self.name}: cycles {k} has shape {c.shape}, expected "
                                     f"({len(self.cycles['indices'])}, {n})")
                self.cycles[k] = c
