"""FRF fits, baselines and the population prior, against cases with a known answer."""
import numpy as np
import pytest

from deccasadi.experiments.frf_fit import (FRFModel, fit_frf, loo_group_mean, noise_ceiling, population_prior,
                                           PRIOR_MIN_PEOPLE)
from deccasadi.experiments.freiburg import frf_vaf
from deccasadi.model.parameters import ParameterSet

SEGS = ("hip", "shoulder")


def _population(n, noise, rng, ratio=1.3):
    """People who share one FRF shape with a person-specific complex scale, the 0.5° FRF
    ``ratio`` times the 1° one, and complex noise of SD ``noise``·|H| at 1° (twice at 0.5°: a
    constant remnant)."""
    f = np.linspace(0.05, 2.2, 11)
    base = {s: (2.0 if s == "hip" else 1.0) / (1 + 1j * f / 0.5) for s in SEGS}
    data, noise_power, total = {}, [], []
    for i in range(n):
        c = (1 + 0.2 * rng.normal()) * np.exp(0.2j * rng.normal())
        me, npow, tot = {}, 0.0, 0.0
        for s in SEGS:
            for a, g in ((0.5, ratio), (1.0, 1.0)):
                clean = c * g * base[s]
                sd = noise * np.abs(base[s]) * (1.0 / a)
                me[(s, a)] = clean + sd / np.sqrt(2) * (rng.normal(size=11) + 1j * rng.normal(size=11))
                npow += float(np.sum(sd ** 2))
                tot += float(np.sum(np.abs(me[(s, a)]) ** 2))
        data[(f"P{i}", "closed")] = me
        noise_power.append(npow)
        total.append(tot)
    return data, np.array(noise_power), np.array(total)


def test_noise_ceiling_estimates_the_noise_that_was_put_in():
    rng = np.random.default_rng(1)
    data, npow, tot = _population(30, 0.15, rng)
    est = np.array([noise_ceiling(data, f"P{i}", "closed") for i in range(30)])
    truth = 1 - npow / tot
    # a per-person estimate from 22 complex numbers is noisy; its median must be right
    assert abs(np.median(est) - np.median(truth)) < 0.03, (np.median(est), np.median(truth))
    # and it must see the difference between low and high noise
    data2, npow2, tot2 = _population(30, 0.4, np.random.default_rng(2))
    est2 = np.median([noise_ceiling(data2, f"P{i}", "closed") for i in range(30)])
    assert est2 < np.median(est) - 0.1


def test_leave_one_out_group_mean_is_perfect_for_identical_people_and_excludes_the_person():
    rng = np.random.default_rng(0)
    H = {(s, a): rng.normal(size=11) + 1j * rng.normal(size=11) for s in SEGS for a in (0.5, 1.0)}
    data = {(f"P{i}", "open"): {k: v.copy() for k, v in H.items()} for i in range(5)}
    assert loo_group_mean(data, "P0", "open") == pytest.approx(1.0)
    data[("P0", "open")] = {k: 2 * v for k, v in H.items()}  # the person themself must not count
    assert loo_group_mean(data, "P0", "open") == pytest.approx(frf_vaf(H, data[("P0", "open")]))


def test_population_prior_comes_from_the_other_people_only():
    rng = np.random.default_rng(3)
    th = {f"P{i}": rng.normal([0.0, 1.0], [0.1, 0.5]) for i in range(20)}
    th["ME"] = np.array([50.0, 50.0])  # an outlier: the person's own fit must not move their prior
    c, w, sd_noise = population_prior(th, "ME", noise_sd=0.2)
    others = np.array([v for k, v in th.items() if k != "ME"])
    np.testing.assert_allclose(c, np.median(others, axis=0))
    sd = 1.4826 * np.median(np.abs(others - np.median(others, axis=0)), axis=0)
    np.testing.assert_allclose(w, 0.2 / sd)
    few = {k: th[k] for k in list(th)[:PRIOR_MIN_PEOPLE - 1]}
    assert population_prior({**few, "ME": th["ME"]}, "ME", 0.2) is None


@pytest.fixture(scope="module")
def frf_truth():
    """Noise-free FRFs of the model itself at a known parameter set (time-domain, lab estimator)."""
    base = ParameterSet.from_preset("start").replace(g_fs=1.5, t_fs=0.004)
    fitted = ("kp_a", "td_a", "g_fs")
    m = FRFModel("closed", fitted, base)
    truth = {"kp_a": base["kp_a"] * 1.25, "td_a": base["td_a"] * 0.8, "g_fs": 1.1}
    H = m.time_domain.model_frf({**m.params(np.zeros(m.par.n)), **truth})
    return m, truth, H


def test_fit_frf_recovers_the_parameters_of_model_generated_frfs(frf_truth):
    """The search model alone is 5e-4 (of the power) away from the simulation, enough for a
    2 % bias in td_a; the defect-correction rounds must remove it."""
    m, truth, H = frf_truth
    res = fit_frf(m, H, starts=[np.zeros(m.par.n)], n_random=0, max_iter=60)
    assert res["frf_vaf"] > 0.999
    for k, v in truth.items():
        assert res["params"][k] == pytest.approx(v, rel=0.005), k


def test_a_strong_prior_holds_the_fit_at_its_centre_and_a_weak_one_lets_the_data_decide(frf_truth):
    m, truth, H = frf_truth
    centre = np.zeros(m.par.n)  # the start set
    strong = fit_frf(m, H, starts=[centre], n_random=0, max_iter=60, prior=(centre, np.full(m.par.n, 1e4)))
    np.testing.assert_allclose(strong["theta"], centre, atol=1e-3)
    weak = fit_frf(m, H, starts=[centre], n_random=0, max_iter=60, prior=(centre, np.full(m.par.n, 1e-6)))
    for k, v in truth.items():
        assert weak["params"][k] == pytest.approx(v, rel=0.005), k
