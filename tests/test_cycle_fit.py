"""Fitting the cycles themselves (``per_cycle``): each measured cycle against the same simulated
cycle, for data whose cycles are not a periodic steady state (docs/model.md, "Fitting the
cycles themselves")."""
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from deccasadi.data.condition import FitCondition
from deccasadi.data.io import Trial
from deccasadi.fit.identify import IdentificationProblem
from deccasadi.loop import discover as disc
from deccasadi.metrics import cycle_error_vector, error_vector
from deccasadi.model.body import Body
from deccasadi.model.dec import ModelSpec
from deccasadi.model.parameters import ParameterSet
from deccasadi.model.stimuli import condition
from deccasadi.sim.synthetic import simulate_trial

PERIOD = 4.0
LAG = {"tau_act_a": 0.017, "tau_act_h": 0.017}  # tips subject 6's hip loop into a 2.8-Hz limit cycle


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), K=st.integers(2, 7), wls=st.floats(0.1, 3.0))
def test_for_a_periodic_model_the_per_cycle_error_is_the_averages_plus_the_datas_own_spread(seed, K, wls):
    """Σ_k ‖m − y_k‖² = K ‖m − ȳ‖² + Σ_k ‖y_k − ȳ‖²: when the model's cycles are equal the
    per-cycle error (weighted w/(‖ȳ‖√K)) is E of the averages plus (1/K) Σ_k ‖y_k − ȳ‖²/‖ȳ‖²,
    a constant of the data — so both objectives have the same optimum. Checked on random cycles
    and a random periodic model (offsets and weights included)."""
    rng = np.random.default_rng(seed)
    stim = condition("med", dt=0.01, period=4.0)
    n = stim.n
    idx = sorted(rng.choice(np.arange(1, 8), K, replace=False).tolist())
    y = {k: rng.normal(size=(K, n)) + np.sin(np.arange(n) / 7.0) + rng.normal() for k in ("LS", "TS")}
    meas = {k: v.mean(axis=0) for k, v in y.items()}
    cond = FitCondition("c", stim, meas, cycles={"indices": idx, **y})
    one = {k: rng.normal(size=n) + rng.normal() for k in ("LS", "TS")}
    sim = SimpleNamespace(cycles=8, **{k: np.tile(v, 8) for k, v in one.items()})
    w = {"LS": wls, "TS": 1.0}
    e_pc = float(np.sum(cycle_error_vector(sim, cond, w) ** 2))
    avg = {k: v - v.mean() for k, v in one.items()}
    e_avg = float(np.sum(error_vector(avg, cond.measured, w) ** 2))
    spread = sum(w[k] ** 2 * np.sum((y[k] - y[k].mean(axis=0)) ** 2) / (K * np.sum(cond.measured[k] ** 2))
                 for k in ("LS", "TS"))
    assert e_pc == pytest.approx(e_avg + spread, rel=1e-10)


def _oscillating(conds=("low", "high"), noise=2e-4):
    body = Body.winter()
    truth = ParameterSet.from_preset("subject6", body)
    trials = []
    for i, c in enumerate(conds):
        t, d, m = simulate_trial(truth, body, c, 8, noise, 5 + i, ("activation_lag",), LAG, period=PERIOD)
        trials.append(Trial(f"<{c}>", t, d, m))
    return truth, trials


@pytest.fixture(scope="module")
def oscillating():
    return _oscillating()


def test_the_nlp_compares_each_cycle_as_the_forward_simulation_does(oscillating):
    """Two transcriptions of the per-cycle error: the NLP's lifted residual (its A, C, d with the
    offsets at their least-squares values, every step) and the forward simulation's
    ``cycle_error_vector`` — equal at the truth and at a point off it; and the per-cycle NLP
    holds one block per fitted cycle."""
    truth, trials = oscillating
    conds = [tr.fit_condition(0.01, 1, disc.CYCLES_A) for tr in trials]
    prob = IdentificationProblem(conds, base=truth.replace(**LAG), fitted=("tau_act_a", "tau_act_h", "g_fs"),
                                 spec=ModelSpec(effects=("activation_lag",)), fit_every=1, per_cycle=True)
    ms = prob.transcription()
    assert len(ms.obj.d) == sum(2 * c.stimulus.n * len(disc.CYCLES_A) for c in conds)
    for x in ({k: prob.base[k] for k in prob.fitted}, {"tau_act_a": 0.012, "tau_act_h": 0.02, "g_fs": 1.1}):
        r, _ = ms.residual_jacobian(ms.theta_from_params({**dict(zip(ms.model.param_names, ms.p_base)), **x}))
        np.testing.assert_allclose(r, prob.residuals(x), rtol=1e-6, atol=1e-9 * np.abs(r).max())


def test_the_averaged_problem_is_the_same_problem_on_the_cycle_averages(oscillating):
    """``averaged()``: per_cycle off, everything else the problem's (base, fitted, weights,
    effects, cycles) — its residual is the averages' error computed directly from a forward
    simulation, not the per-cycle one (which on a limit cycle is larger: the phase)."""
    truth, trials = oscillating
    conds = [tr.fit_condition(0.01, 1, disc.CYCLES_A) for tr in trials]
    w = {"LS": 2.0, "TS": 0.5}
    prob = IdentificationProblem(conds, base=truth.replace(**LAG), fitted=("tau_act_a", "g_fs"), weights=w,
                                 spec=ModelSpec(effects=("activation_lag",)), per_cycle=True)
    pa = prob.averaged()
    assert not pa.per_cycle and pa.fitted == prob.fitted and pa.cycles == 8 and pa.weights == prob.weights
    assert pa.spec.effects == ("activation_lag",) and pa.base.overrides == prob.base.overrides
    x = {"tau_act_a": 0.015, "g_fs": 1.05}
    sims = [prob.simulator.run(prob.params(x), c.stimulus, 8) for c in conds]
    want = np.concatenate([error_vector(s.average(1), c.measured, w) for s, c in zip(sims, conds)])
    np.testing.assert_allclose(pa.residuals(x), want, rtol=1e-10, atol=1e-14)
    assert float(np.sum(prob.residuals(x) ** 2)) > float(np.sum(want ** 2))


def test_a_problem_fitted_cycle_by_cycle_needs_the_cycles_and_says_which_condition_has_none():
    stim = condition("med", dt=0.01, period=4.0)
    c = FitCondition("med", stim, {"LS": np.sin(np.arange(stim.n)), "TS": np.cos(np.arange(stim.n))})
    with pytest.raises(Exception, match="condition med holds no individual cycles"):
        IdentificationProblem([c], per_cycle=True)
    c = FitCondition("med", stim, c.measured, cycles={"indices": [1, 7], "LS": np.ones((2, stim.n)),
                                                      "TS": np.ones((2, stim.n))})
    with pytest.raises(Exception, match="condition med fits its cycle 8, but only 6 cycles are simulated"):
        IdentificationProblem([c], per_cycle=True, cycles=6)


def test_the_white_noise_floor_of_one_cycle_on_periodic_data():
    """On a periodic truth with white noise of a known SD the per-cycle floor (``_white_noise``:
    the lowest 5-Hz band's median periodogram line above 10 Hz) is the noise's own σ²·n/‖ȳ‖²
    within the estimator's spread and its low bias (the lowest of eight bands: about −15 %)."""
    body = Body.winter()
    sd = 3e-4
    t, d, m = simulate_trial(ParameterSet.from_preset("subject3", body), body, "med", 8, sd, 3, period=8.0)
    c = Trial("<p>", t, d, m).fit_condition(0.01, 1, disc.CYCLES_A)
    got = disc._white_noise([c])
    for k in ("LS", "TS"):
        want = sd ** 2 * c.stimulus.n / float(np.sum(c.measured[k] ** 2))
        assert 0.7 < got[("med", k)] / want < 1.15, (k, got[("med", k)], want)


def test_an_oscillation_start_is_just_past_the_onset_and_inside_the_range():
    diag = {"onsets": [{"effect": "activation_lag", "consistent": False, "values": {"tau_act_a": 0.001}},
                       {"effect": "activation_lag", "consistent": True, "values": {"tau_act_h": 0.008}},
                       {"effect": "integral_control", "consistent": True, "values": {"ki_a": 1e6}}]}
    s = disc.oscillation_start(diag, "activation_lag")
    assert s == pytest.approx({"tau_act_a": 0.0, "tau_act_h": disc.OSC_START * 0.008})
    from deccasadi.model.parameters import REGISTRY

    assert disc.oscillation_start(diag, "integral_control") == {"ki_a": REGISTRY["ki_a"].upper}
    assert disc.oscillation_start(diag, "force_lag") is None
