"""Shared fixtures: a default body and parameter set, and one simulator per model spec."""
import os

import numpy as np
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

from deccasadi.model.body import Body  # noqa: E402
from deccasadi.model.dec import ModelSpec  # noqa: E402
from deccasadi.model.parameters import ParameterSet  # noqa: E402
from deccasadi.sim.simulator import Simulator  # noqa: E402

_SIMS = {}


def simulator(**spec) -> Simulator:
    """A cached simulator for ``ModelSpec(**spec)`` (building and compiling is the slow part)."""
    key = tuple(sorted(spec.items()))
    if key not in _SIMS:
        _SIMS[key] = Simulator(ModelSpec(**spec))
    return _SIMS[key]


@pytest.fixture(scope="session")
def get_sim():
    """``get_sim(**spec)``: a simulator shared by the whole session for that spec."""
    return simulator


@pytest.fixture(scope="session")
def body():
    return Body.winter()


@pytest.fixture(scope="session")
def start(body):
    return ParameterSet.from_preset("start", body)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


SMALL = {"period": 4.0, "cycles": 3, "conditions": ("low", "high")}


def small_problem(fitted, truth, noise=0.0, seed=0, base=None, spec=None, **kw):
    """A fast identification problem: 4-s BalRoom-like cycles, 3 cycles, two conditions.

    ``truth`` is a ParameterSet that generates the data (noise: SD in rad per sample).
    """
    from deccasadi.fit.identify import IdentificationProblem
    from deccasadi.model.stimuli import condition
    from deccasadi.data.condition import FitCondition

    spec = spec or ModelSpec()
    sim = simulator(**{k: getattr(spec, k) for k in ("dt", "smooth", "effects", "vision")})
    rng = np.random.default_rng(seed)
    conds = []
    for c in SMALL["conditions"]:
        st = condition(c, dt=spec.dt, period=SMALL["period"])
        r = sim.run(truth, st, SMALL["cycles"])
        if noise:
            r.LS = r.LS + rng.normal(0, noise, r.LS.shape)
            r.TS = r.TS + rng.normal(0, noise, r.TS.shape)
        conds.append(FitCondition(c, st, r.average()))
    # the parameters that are not fitted keep their true values (a proper self-fit)
    base = base if base is not None else truth
    return IdentificationProblem(conds, base=base, fitted=fitted, spec=spec, cycles=SMALL["cycles"], **kw)


@pytest.fixture(scope="session")
def make_small_problem():
    return small_problem


def freiburg_data():
    """The Freiburg data folder. Missing: skip locally, but fail in CI (``CI=true``), where the
    data are present and the tests that read them must run."""
    from deccasadi.experiments.freiburg import default_data_dir

    d = default_data_dir()
    if not (d / "freiburg_np_frf.csv").exists():
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(f"CI: the Freiburg data are missing at {d} (the tests that read them must run in CI)")
        pytest.skip(f"Freiburg data folder not present ({d})")
    return d


@pytest.fixture
def freiburg_dir():
    return freiburg_data()
