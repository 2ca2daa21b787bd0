"""Shared helpers of the study scripts: synthetic data and small-problem settings."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deccasadi.fit.identify import IdentificationProblem  # noqa: E402
from deccasadi.sim.simulator import Simulator  # noqa: E402
from deccasadi.model.stimuli import condition  # noqa: E402
from deccasadi.fit.transcription import FitCondition  # noqa: E402

#: --quick: an 8-s BalRoom-like cycle instead of 16 s, 4 cycles instead of 8
QUICK = {"period": 8.0, "cycles": 4}
FULL = {"period": 16.0, "cycles": 8}


def synthetic_conditions(truth, noise=0.0, seed=0, period=16.0, cycles=8, conditions=("low", "med", "high"),
                         sim=None, corr_time=0.0):
    """Fit conditions simulated with ``truth`` plus measurement noise (rad) on every sample:
    white, or with ``corr_time`` (s) > 0 exponentially correlated (``sim.synthetic``). The
    conditions carry their individual cycles (for the noise estimate of the intervals)."""
    from deccasadi.sim.synthetic import measurement_noise

    sim = sim or Simulator()
    rng = np.random.default_rng(seed)
    out = []
    for c in conditions:
        st = condition(c, dt=sim.spec.dt, period=period)
        r = sim.run(truth, st, cycles)
        if noise:
            r.LS = r.LS + measurement_noise(rng, r.LS.shape, noise, corr_time, sim.spec.dt)
            r.TS = r.TS + measurement_noise(rng, r.TS.shape, noise, corr_time, sim.spec.dt)
        n = st.n
        per = {k: getattr(r, k)[:cycles * n].reshape(cycles, n)[1:] for k in ("LS", "TS")}
        out.append((FitCondition(c, st, r.average(), cycles={"indices": list(range(1, cycles)), **per}), r))
    return out


def problem(conds, base, fitted=None, cycles=8, **kw):
    return IdentificationProblem([c for c, _ in conds], base=base, fitted=fitted, cycles=cycles, **kw)
