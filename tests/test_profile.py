"""Profile-likelihood intervals (fit/profile.py) against the sandwich (Wald) intervals where
the model is close to linear, and their bad input."""
import numpy as np
import pytest

from deccasadi.errors import InputError
from deccasadi.fit.identifiability import analyze
from deccasadi.fit.profile import profile_intervals
from deccasadi.model.parameters import ParameterSet

FIT3 = ("g_ls", "td_a", "g_ga")


@pytest.fixture(scope="module")
def noisy_fit(make_small_problem):
    truth = ParameterSet.from_preset("subject3")
    prob = make_small_problem(FIT3, truth, noise=5e-4, seed=7)
    res = prob.fit("ipopt", start_points=[{n: truth[n] * 1.1 for n in FIT3}], workers=1)
    assert res["success"], res["message"]
    return prob, res["params"]


def test_profile_agrees_with_the_sandwich_interval_where_the_model_is_nearly_linear(noisy_fit):
    prob, params = noisy_fit
    ident = analyze(prob, params, converged=True)
    prof = profile_intervals(prob, params, ident, names=["td_a"])
    for n in ("td_a",):
        p = prof[n]
        j = ident.names.index(n)
        wald = 1.96 * ident.std_errors[j] / params[n]  # log half-width
        lo, hi = p["ci"]
        assert p["open"] == [False, False], p["notes"]
        assert lo < params[n] < hi
        # at this noise (a few per cent) the cost is close to quadratic: the two agree to 25 %
        np.testing.assert_allclose([np.log(params[n] / lo), np.log(hi / params[n])], [wald, wald], rtol=0.25)
        # the profile was evaluated beyond the ends: some refit on each side rose to ≥ 90 % of the threshold
        below = [r for v, r in p["points"] if v < params[n]]
        above = [r for v, r in p["points"] if v > params[n]]
        assert max(below) >= 0.9 * p["threshold"] and max(above) >= 0.9 * p["threshold"]


def test_profile_refuses_a_parameter_that_is_not_fitted(noisy_fit):
    prob, params = noisy_fit
    with pytest.raises(InputError, match="not a fitted parameter"):
        profile_intervals(prob, params, names=["K_hp"])
    with pytest.raises(InputError, match="level"):
        profile_intervals(prob, params, names=["g_ls"], level=0.5)
