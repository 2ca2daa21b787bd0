"""FRF fits, baselines and the population prior, against cases with a known answer."""
import numpy as np
import pytest

from deccasadi.experiments.frf_fit import (ATYPICAL_Z, FRFModel, atypical_words, fit_frf, loo_group_mean,
                                           noise_ceiling, other_amplitude, population_comparison, population_prior,
                                           profile_check, systematic_heldout, theta_se, PRIOR_MIN_PEOPLE, _residual)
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


def test_the_other_amplitude_baseline_scales_the_persons_own_frf_by_the_other_peoples_ratio():
    # noise-free people with one amplitude ratio: the person's other amplitude times the group's
    # ratio is exact, whatever the person's own shape
    data, _, _ = _population(8, 0.0, np.random.default_rng(4))
    assert other_amplitude(data, "P0", "closed") == pytest.approx(1.0)
    # a person whose 0.5° FRF is twice what the ratio says: 0.5° predicted from 1° misses by
    # half of it (frf_vaf 1 − 1/4), 1° predicted from 0.5° is twice the truth (frf_vaf 0): mean 3/8
    me = data[("P0", "closed")]
    data[("P0", "closed")] = {(s, a): (2 * v if a == 0.5 else v) for (s, a), v in me.items()}
    # (exactly so only because the person's own FRFs stay out of the group's ratio)
    assert other_amplitude(data, "P0", "closed") == pytest.approx(0.375)


def _heldout_records(data, predict):
    """Person records as person_fit writes them, the held-out prediction of each amplitude
    (fitted on the other) ``predict(person, key, measured)``."""
    recs = []
    for (s, e), me in data.items():
        ho = {a: {"H": {f"{k[0]}_{k[1]}": predict(s, k, me[k]) for k in me if k[1] != a}} for a in (0.5, 1.0)}
        recs.append({"subject": s, "eyes": e, "success": True, "heldout": ho})
    return recs


def test_systematic_heldout_finds_a_misprediction_the_people_share_and_only_that():
    data, _, _ = _population(12, 0.0, np.random.default_rng(5))
    rng = np.random.default_rng(6)
    # every prediction of the 0.5° FRFs 20 % low and 30° late: a shared misprediction, which the
    # other people's factor removes exactly (K = 1.25·e^{+30°i} at the 0.5° signals, 1 at 1°)
    shared = systematic_heldout(_heldout_records(
        data, lambda s, k, m: m * (0.8 * np.exp(-1j * np.pi / 6) if k[1] == 0.5 else 1.0)), data)["closed"]
    assert shared["heldout_frf_vaf"]["median"] < 0.9
    assert shared["corrected"]["median"] == pytest.approx(1.0)
    assert shared["n_better"] == 12
    np.testing.assert_allclose(shared["factor"]["hip_0.5"]["gain"], 1.25)
    np.testing.assert_allclose(shared["factor"]["hip_0.5"]["phase_deg"], 30.0, atol=1e-6)
    np.testing.assert_allclose(shared["factor"]["shoulder_1.0"]["gain"], 1.0)
    # person-specific errors of zero mean: the others' factor is ≈ 1 and cannot help the person
    errs = {s: 1 + 0.3 * (rng.normal(size=11) + 1j * rng.normal(size=11)) for s, _ in data}
    own = systematic_heldout(_heldout_records(data, lambda s, k, m: m * errs[s]), data)["closed"]
    assert abs(own["median_gain"]) < 0.02
    assert own["corrected"]["median"] < 0.97
    # too few people: nothing said
    few = {k: v for k, v in list(data.items())[:PRIOR_MIN_PEOPLE]}
    assert systematic_heldout(_heldout_records(few, lambda s, k, m: m), few) == {}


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


def test_theta_se_is_the_spread_of_least_squares_estimates_and_huge_where_the_data_say_nothing():
    """Monte Carlo on a linear model y = Jθ + e, e ~ N(0, σ²): the SD of the least-squares
    estimates over replicates is σ·sqrt(diag((JᵀJ)⁻¹)); a column of zeros (a parameter without
    effect) must get an error that is huge, not the zero a pseudo-inverse gives."""
    rng = np.random.default_rng(4)
    J = rng.normal(size=(44, 3)) * [1.0, 0.1, 3.0]
    sigma = 0.2
    est = np.array([np.linalg.lstsq(J, sigma * rng.normal(size=44), rcond=None)[0] for _ in range(4000)])
    np.testing.assert_allclose(theta_se(J.T @ J, sigma), est.std(axis=0), rtol=0.05)
    J0 = np.c_[J, np.zeros(44)]
    se = theta_se(J0.T @ J0, sigma)
    np.testing.assert_allclose(se[:3], theta_se(J.T @ J, sigma), rtol=1e-6)
    assert se[3] > 1e3 * se[:3].max()


def _people(n, rng, tau=0.3):
    """n people: true θ̃ ~ N(0, τ²) in two parameters, each estimated with its own noise (SE
    0.05–0.6, known), as maximum-likelihood fits of people are."""
    out = {}
    for i in range(n):
        se = rng.uniform(0.05, 0.6, 2)
        th = rng.normal(0, tau, 2) + rng.normal(0, se)
        out[f"P{i}"] = {"theta": th, "se": se, "params": {"a": float(np.exp(th[0])), "b": float(np.exp(th[1]))}}
    return out


def test_population_comparison_is_calibrated_for_precise_and_imprecise_people_alike():
    """Under the null (everybody drawn from one population) z must be standard normal within the
    precise people and within the imprecise ones: the others' spread holds their estimation
    noise, which the true spread τ must not (a z from the others' raw spread alone has SD 0.80
    for the precise third and 1.24 for the imprecise one here, checked)."""
    rng = np.random.default_rng(5)
    fits = _people(300, rng)
    z, se = [], []
    for s in list(fits)[:150]:
        c = population_comparison(fits, s, ("a", "b"))
        z += [c["a"]["z"], c["b"]["z"]]
        se += list(fits[s]["se"])
    z, se = np.array(z), np.array(se)
    lo, hi = se < np.quantile(se, 1 / 3), se > np.quantile(se, 2 / 3)
    for part in (lo, hi):
        assert 0.85 < z[part].std() < 1.15, z[part].std()
    assert np.mean(np.abs(z) >= ATYPICAL_Z) < 0.02


def test_population_comparison_flags_a_person_outside_the_others_and_only_where_the_data_say_so():
    rng = np.random.default_rng(6)
    fits = _people(40, rng)
    # a precise person far outside in a (6 τ), typical in b
    fits["ME"] = {"theta": np.array([1.8, 0.0]), "se": np.array([0.05, 0.05]), "params": {"a": 6.05, "b": 1.0}}
    c = population_comparison(fits, "ME", ("a", "b"))
    assert c["a"]["atypical"] and c["a"]["z"] > 4 and not c["b"]["atypical"]
    assert c["a"]["percentile"] == 100.0 and c["a"]["n_others"] == 40
    assert c["a"]["others_median"] == pytest.approx(np.median([f["params"]["a"] for k, f in fits.items() if k != "ME"]))
    (w,) = atypical_words(c)
    assert w.startswith("a 6.05 above the others' median") and "higher than 40 of 40" in w
    # the same value, but the person's data do not determine it: not atypical
    fits["ME"]["se"] = np.array([2.0, 0.05])
    assert not population_comparison(fits, "ME", ("a", "b"))["a"]["atypical"]
    # the person's own fit never enters their reference (an outlier among the others does not move
    # another person's comparison more than one person of 40 can)
    c_other = population_comparison(fits, "P0", ("a", "b"))
    del fits["ME"]
    assert c_other["a"]["z"] == pytest.approx(population_comparison(fits, "P0", ("a", "b"))["a"]["z"], abs=0.15)
    few = {k: fits[k] for k in list(fits)[:PRIOR_MIN_PEOPLE]}
    assert population_comparison(few, "P0", ("a", "b")) is None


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


def test_a_map_fit_started_at_the_maximum_likelihood_fit_moves_towards_the_prior(frf_truth):
    """A MAP fit's candidates are judged by the MAP objective, in time (Σ|ΔH|² of the simulation
    plus the prior's rows): started at the exact maximum-likelihood fit (the truth, noise-free
    data), a prior centred elsewhere must pull the estimate towards its centre — judged by
    Σ|ΔH|² alone the start always won and was returned as the MAP estimate."""
    m, truth, H = frf_truth
    centre = np.zeros(m.par.n)  # the start set
    th_ml = m.par.theta({**m.params(centre), **truth})
    d0 = np.linalg.norm(th_ml - centre)
    for wv, corrected in ((3.0, False), (0.3, True)):
        # a weak prior moves the optimum less than the search model's own error (5e-4 of the
        # power): only a first fit already corrected at the start finds it (the person fits)
        w = np.full(m.par.n, wv)
        res = fit_frf(m, H, starts=[th_ml], n_random=0, max_iter=60, prior=(centre, w), correct_start=corrected)
        J_start = float(np.sum((w * th_ml) ** 2))  # Σ|ΔH|² = 0 at the truth
        assert res["status"] != "start" and res["objective"] < J_start * (0.9 if wv > 1 else 0.999), wv
        assert np.linalg.norm(res["theta"] - centre) < d0 * (0.9 if wv > 1 else 0.999) and res["frf_vaf"] < 1.0
    # without a prior, the exact fit stays where it is
    ml = fit_frf(m, H, starts=[th_ml], n_random=0, max_iter=60)
    np.testing.assert_allclose(ml["theta"], th_ml, atol=1e-3)


def test_the_profile_check_agrees_with_the_curvature_where_the_objective_is_quadratic(frf_truth):
    """Two computations of one standard error: the curvature at the fit, σ·sqrt(diag((JᵀJ)⁻¹))
    of the search model, and the profile of the time-domain objective — the fit again with the
    parameter held 4 SE away, its deviance d, SE = distance/sqrt(d). With little noise the
    objective is quadratic there and the two must agree (d ≈ 16); the held fit holds the
    parameter (to 1e-9)."""
    m, truth, H = frf_truth
    rng = np.random.default_rng(5)
    sigma = 2e-3 * float(np.sqrt(np.mean([np.mean(np.abs(v) ** 2) for v in H.values()])))
    noisy = {k: v + sigma * (rng.normal(size=v.shape) + 1j * rng.normal(size=v.shape)) for k, v in H.items()}
    fit = fit_frf(m, noisy, starts=[np.zeros(m.par.n)], n_random=0, max_iter=60)
    _, J = _residual(m, noisy, list(noisy), stable=False)(fit["theta"], jac=True)
    se = theta_se(J.T @ J, sigma)
    i = m.fitted.index("kp_a")
    comp = {"kp_a": {"atypical": True, "z": 4.0, "theta": float(fit["theta"][i]), "se_theta": float(se[i]),
                     "others_median_theta": float(fit["theta"][i] - 4 * se[i]), "tau_theta": 0.0}}
    profile_check(m, noisy, fit["theta"], comp, sigma)
    v = comp["kp_a"]
    assert v["profile"] == "checked" and v["z_local"] == 4.0
    assert v["se_profile"] == pytest.approx(se[i], rel=0.2), (v["se_profile"], se[i])
    assert v["deviance_at_median"] == pytest.approx(16, rel=0.4)
    assert 0 < v["z"] <= v["z_local"]  # the check only ever widens the SE
    held = fit_frf(m, noisy, starts=[fit["theta"]], n_random=0, max_iter=20, fixed={i: comp["kp_a"]["others_median_theta"]})
    assert held["theta"][i] == pytest.approx(comp["kp_a"]["others_median_theta"], abs=2e-9)


def test_cubic_describing_gain_of_a_sinusoid_is_three_quarters_of_its_amplitude_squared():
    """Statistical linearisation of φ³ for φ = A sin ωt: Σφ⁴/Σφ² = (3/8 A⁴)/(1/2 A²) = 3A²/4,
    the classic describing function of a cubic; zero signal: the small-signal gain 0."""
    from deccasadi.model.linear import cubic_gain

    t = np.arange(4000) * 0.01
    for A in (0.003, 0.02):
        assert cubic_gain(A * np.sin(2 * np.pi * 0.5 * t))[0] == pytest.approx(0.75 * A ** 2, rel=1e-9)
    assert cubic_gain(np.zeros(10))[0] == 0.0


def test_a_cubic_ankle_stiffness_is_recovered_from_the_two_amplitudes():
    """The cubic ankle stiffness makes the tilt FRF amplitude dependent (a stiffer ankle at the
    larger tilt; which way H(0.5°)/H(1°) moves depends on the loop); the search model carries it
    through the describing gain of the recorded ankle angle. Truth: noise-free FRFs of the time-domain model with k3_a;
    the fit from k3_a = 0 must find it and the amplitude ratio it implies."""
    from deccasadi.data.frf import F_BINS

    # the foot-space tilt pathway open and nearly linear at both amplitudes (κ_fs 0.98 / 0.99): the
    # body stays near upright, the ankle angle follows the tilt, and little other amplitude dependence
    base = ParameterSet.from_preset("start").replace(g_fs=1.5, t_fs=1e-4)
    fitted = ("kp_a", "k3_a")
    m = FRFModel("closed", fitted, base, effects=("ankle_stiffness_cubic",))
    truth = {"kp_a": base["kp_a"] * 1.1, "k3_a": 8e5}
    H = m.time_domain.model_frf({**m.params(np.zeros(m.par.n)), **truth})
    H0 = m.time_domain.model_frf({**m.params(np.zeros(m.par.n)), "k3_a": 0.0, "kp_a": truth["kp_a"]})
    low = F_BINS < 0.4

    def ratio(h):
        return np.mean(np.abs(h[("hip", 0.5)][low]) / np.abs(h[("hip", 1.0)][low]))

    assert abs(ratio(H) - ratio(H0)) > 0.03  # the amplitude dependence the effect adds
    start = m.par.theta({"kp_a": base["kp_a"], "k3_a": 0.0})
    # the quasi-linear image holds κ at the recorded ankle angle, which shrinks as k3 stiffens the
    # ankle, so it overstates k3's effect and the defect-correction rounds approach k3 from below,
    # linearly (the error ×0.6 a round here): after the model's 8 rounds from k3 = 0, within 5 %
    assert m.rounds == 8
    res = fit_frf(m, H, starts=[start], n_random=0, max_iter=60)
    assert res["frf_vaf"] > 0.9995
    assert res["params"]["kp_a"] == pytest.approx(truth["kp_a"], rel=0.01)
    assert res["params"]["k3_a"] == pytest.approx(truth["k3_a"], rel=0.05)
    assert ratio(res["H"]) == pytest.approx(ratio(H), abs=0.005)


def test_population_values_are_the_other_peoples_median_and_the_test_counts_gains():
    from deccasadi.experiments.frf_fit import population_effect_tests, population_values

    fits = {(f"P{i}", "closed"): {"k3_a": float(i)} for i in range(8)}
    fits[("P0", "closed")] = {"k3_a": 1e9}  # the person's own fit must not move their value
    fits[("P1", "open")] = {"k3_a": -5.0}  # nor another eye condition
    assert population_values(fits, "P0", "closed") == {"k3_a": 4.0}  # median of 1..7
    assert population_values(fits, "P0", "closed", min_people=8) is None
    # held-out Σ|ΔH|² of the base (float amplitude keys, as fitted) against the effect's (string keys, as
    # read back from a journal): gains (b − w)/b averaged over the two directions
    recs = [{"subject": f"P{i}", "eyes": "closed", "success": True,
             "heldout": {0.5: {"heldout_sse": 1.0, "heldout_frf_vaf": 0.7}, 1.0: {"heldout_sse": 2.0, "heldout_frf_vaf": 0.8}}}
            for i in range(8)]
    prec = [{"subject": f"P{i}", "eyes": "closed", "effect": "ankle_stiffness_cubic", "success": True,
             "values": {"k3_a": 1.0},
             "heldout": {"0.5": {"heldout_sse": 0.8 if i < 7 else 1.2, "heldout_frf_vaf": 0.75},
                         "1.0": {"heldout_sse": 1.6 if i < 7 else 2.4, "heldout_frf_vaf": 0.85}}} for i in range(8)]
    out = population_effect_tests(recs, prec)["ankle_stiffness_cubic"]
    assert out["n"] == 8 and out["n_better"] == 7
    assert out["median_heldout_gain"] == pytest.approx(0.2)
    assert out["wilcoxon_p"] < 0.05
    assert out["heldout_frf_vaf_with"]["median"] == pytest.approx(0.8)
    assert out["heldout_frf_vaf_without"]["median"] == pytest.approx(0.75)
    # people whose value is the null (to 1e-6 of k3's range of 5e6) are counted, not tested
    from deccasadi.model.effects import EFFECTS

    cubic = EFFECTS["ankle_stiffness_cubic"]
    assert cubic.at_null({"k3_a": 4.0}) and not cubic.at_null({"k3_a": 6.0})
    both = population_effect_tests(recs, prec, {"ankle_stiffness_cubic": ["Q0", "Q1"]})["ankle_stiffness_cubic"]
    assert both["n"] == 8 and both["n_at_null"] == 2 and both["values"]["k3_a"]["median"] == 1.0
    none = population_effect_tests(recs, [], {"ankle_stiffness_cubic": ["Q0"]})["ankle_stiffness_cubic"]
    assert none["n"] == 0 and none["n_at_null"] == 1 and none["values"] == {"k3_a": {"n": 1, "median": 0.0}}


def test_held_out_shares_count_only_people_with_both_figures():
    from deccasadi.experiments.frf_fit import _share_above

    recs = [{"heldout_frf_vaf": 0.8, "loo_group_mean": 0.7}, {"heldout_frf_vaf": 0.6, "loo_group_mean": 0.7},
            {"heldout_frf_vaf": None, "loo_group_mean": 0.7},  # one amplitude: nothing held out
            {"heldout_frf_vaf": 0.9, "loo_group_mean": float("nan")}]
    assert _share_above(recs, "heldout_frf_vaf", "loo_group_mean") == 0.5
    assert _share_above(recs[2:], "heldout_frf_vaf", "loo_group_mean") is None


def test_an_optimum_that_falls_in_time_gives_way_to_the_next_start_then_to_the_start(monkeypatch):
    """The rounds begin at the best start's optimum *whose time-domain simulation stands*; when
    every optimum falls, the first start (if it stands) is the answer, flagged ``status: start``
    (before: the person's fit failed although another start or the start itself stood)."""
    from types import SimpleNamespace

    import deccasadi.experiments.frf_fit as ff
    import deccasadi.fit.least_squares as ls
    from deccasadi.errors import FallError

    meas = {("hip", 1.0): np.full(11, 1.0 + 0j)}

    class Model:  # one parameter; H = θ at every bin; the time domain falls above θ = 1.5
        rounds, signals, signals_theta = 2, None, None
        par = SimpleNamespace(n=1, theta_lower=np.array([-5.0]), theta_upper=np.array([5.0]),
                              clip=lambda th: np.clip(th, -5, 5))

        def update_signals(self, th):
            if th[0] > 1.5:
                raise FallError(f"falls at {th[0]}")
            self.signals, self.signals_theta = True, np.asarray(th)
            return {k: np.full(11, complex(th[0])) for k in meas}

        def H(self, th, amplitudes=None):
            return {k: np.full(11, complex(th[0])) for k in meas}

        def params(self, th):
            return {"x": float(th[0])}

    optima = {}  # start -> (optimum, search cost): the best optimum (2.0) falls in time
    monkeypatch.setattr(ff, "_residual", lambda *a, **k: None)
    monkeypatch.setattr(ls, "ipopt_least_squares", lambda fun, s, lo, hi, max_iter=0: SimpleNamespace(
        theta=np.array([optima[float(s[0])][0]]), cost=optima[float(s[0])][1], converged=True, status="ok",
        iterations=3, predicted_decrease=0.0))
    optima.update({0.5: (2.0, 0.0), 0.8: (0.9, 0.01)})
    res = ff.fit_frf(Model(), meas, starts=[np.array([0.5]), np.array([0.8])], n_random=0)
    assert res["params"]["x"] == pytest.approx(0.9) and res["status"] == "ok"
    assert any("fall" in r for r in res["rounds"]) and res["frf_vaf"] == pytest.approx(1 - 0.01)
    # every optimum falls, the search model's signals already at the first start (as in a person's
    # fit from the group fit: its simulation not redone, so it was no candidate): the start stands
    optima.update({0.5: (2.0, 0.0), 0.8: (3.0, 0.01)})
    m = Model()
    m.signals, m.signals_theta = True, np.array([0.5])
    res = ff.fit_frf(m, meas, starts=[np.array([0.5]), np.array([0.8])], n_random=0)
    assert res["params"]["x"] == pytest.approx(0.5) and res["status"] == "start" and not res["converged"]
    assert res["frf_vaf"] == pytest.approx(1 - 0.25)
    optima.update({1.6: (2.0, 0.0)})  # and when the start falls too, the fit fails as before
    m.signals_theta = np.array([1.6])
    with pytest.raises(FallError):
        ff.fit_frf(m, meas, starts=[np.array([1.6])], n_random=0)


@pytest.mark.parametrize("eyes", ["open", "closed"])
def test_search_model_derivatives_match_finite_differences(eyes):
    """The search FRFs' derivatives (the adjoint of the solve for the core states, through the
    delay weights, the dead zones' recorded gains and the cubic stiffness' gain) against
    central differences, for a delay, PD gains, sensory weights, a threshold, a low-pass corner
    and an effect's parameter."""
    fitted = ("td_a", "td_h", "kp_a", "kd_h", "g_ls", "t_ls", "g_fs", "fc_ih", "g_ih", "k3_a")
    base = ParameterSet.from_preset("start").replace(g_fs=1.5, t_fs=0.004, k3_a=2e5)
    m = FRFModel(eyes, fitted, base, effects=("ankle_stiffness_cubic",))
    th = np.random.default_rng(3).normal(0, 0.05, m.par.n)
    m.update_signals(th)
    H, dH = m.H(th, derivatives=True)
    h = 1e-6
    for i in range(m.par.n):
        d = np.zeros(m.par.n)
        d[i] = h
        Hp, Hm = m.H(th + d), m.H(th - d)
        for k in H:
            fd = (Hp[k] - Hm[k]) / (2 * h)
            np.testing.assert_allclose(dH[k][:, i], fd, rtol=1e-4, atol=1e-6 * np.abs(H[k]).max(),
                                       err_msg=f"{eyes} {k} d/d{m.fitted[i]}")
    # the gains' parameters enter: a zero derivative would pass a finite difference of a
    # model that ignores them, so each column must move some FRF
    for i in range(m.par.n):
        assert max(np.abs(dH[k][:, i]).max() for k in H) > 1e-6 * max(np.abs(H[k]).max() for k in H), m.fitted[i]


def test_robust_sd_is_scipys_normal_scaled_mad():
    """The one robust SD of the population comparison, the priors and the planted study against
    scipy's normal-consistent MAD (its factor to 4 digits), per column and over a vector, and it
    ignores one wild value that would double a plain SD."""
    from scipy.stats import median_abs_deviation

    from deccasadi.metrics import robust_sd

    x = np.random.default_rng(3).normal(size=(400, 3)) * [1.0, 0.1, 7.0]
    np.testing.assert_allclose(robust_sd(x, axis=0), median_abs_deviation(x, axis=0, scale="normal"), rtol=2e-5)
    np.testing.assert_allclose(robust_sd(x[:, 2]), median_abs_deviation(x[:, 2], scale="normal"), rtol=2e-5)
    y = np.append(x[:, 0], 1e3)
    assert np.std(y) > 2 * np.std(x[:, 0]) and abs(robust_sd(y) - robust_sd(x[:, 0])) < 0.02
