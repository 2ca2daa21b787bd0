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

    ``noise`` optionally describes the measurement noise of that average, estimated from
    the spread of the individual cycles (:meth:`deccasadi.data.io.Trial.fit_condition`):
    ``{"LS": S, "TS": S}`` with S the one-sided power per DFT line of the averaged signal's
    noise (length n // 2 + 1, ``rfft`` order, normalised so that Σ over the full spectrum is
    the expected Σ noise² over the n samples). The identifiability analysis uses it for
    intervals that account for the noise's colour (docs/model.md, "Identifiability").
    """

    name: str
    stimulus: object
    measured: dict
    noise: dict | None = field(default=None)

    def __post_init__(self):
        n = self.stimulus.n
        for k in ("LS", "TS"):
            y = np.asarray(self.measured[k], float)
            if y.shape != (n,):
                raise InputError(f"condition {self.name}: measured {k} has {y.shape} samples, expected ({n},)")
            if not np.all(np.isfinite(y)):
                raise InputError(f"condition {self.name}: measured {k} has non-finite values")
            self.measured[k] = y - y.mean()
