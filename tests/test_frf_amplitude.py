"""Where the amplitude dependence enters: the per-amplitude split of one parameter, against
FRFs generated with a known parameter differing between the amplitudes (and with none)."""
import numpy as np
import pytest

from deccasadi.errors import InputError
from deccasadi.experiments.frf_amplitude import AmplitudeSplit, amplitude_scan
from deccasadi.experiments.frf_fit import FRFModel
from deccasadi.model.parameters import ParameterSet

FITTED = ("kp_a", "g_fs", "g_ls", "td_a", "g_ga")
BASE = ParameterSet.from_preset("start").replace(g_fs=1.5, t_fs=0.004)  # the foot-space pathway open
SHARED = {"kp_a": BASE["kp_a"] * 1.1, "g_ls": BASE["g_ls"] * 0.9}


def _data(split=None, factor=1.0, noise=0.01, seed=1):
    """One 'group' of FRFs from the time-domain model: ``split`` × ``factor`` at 0.5° only, and
    complex noise of ``noise`` × the mean |H| at 1° (twice at 0.5°: a constant remnant)."""
    rng = np.random.default_rng(seed)
    H = {}
    for a, f in ((0.5, factor), (1.0, 1.0)):
        m = FRFModel("closed", FITTED, BASE, amplitudes=(a,))
        t = {**m.params(np.zeros(m.par.n)), **SHARED}
        if split:
            t[split] = t.get(split, BASE[split]) * f
        for k, v in m.time_domain.model_frf(t).items():
            H[k] = v + noise * np.abs(v).mean() / a * (rng.normal(size=v.shape) + 1j * rng.normal(size=v.shape))
    return {("S1", "closed"): H}


def _scan(data):
    return amplitude_scan(data, "closed", base=BASE, group={"params": {}}, fitted=FITTED, max_iter=40)


def test_split_derivatives_match_finite_differences():
    """The split model's Jacobian: amplitude 0.5°'s FRF depends on the first copy of the split
    parameter only, 1°'s on the second only, and both on every shared one."""
    sm = AmplitudeSplit("closed", FITTED, BASE, "g_ls")
    th = sm.theta(np.r_[0.05, 0.02, -0.03, 0.01, 0.04]) + np.r_[0, 0, 0, 0, 0, 0.08]
    sm.update_signals(th)
    H, dH = sm.H(th, derivatives=True)
    j, e = FITTED.index("g_ls"), 5
    for i in range(sm.par.n):
        d = np.zeros(sm.par.n)
        d[i] = 1e-6
        Hp, Hm = sm.H(th + d), sm.H(th - d)
        for k in H:
            fd = (Hp[k] - Hm[k]) / 2e-6
            np.testing.assert_allclose(dH[k][:, i], fd, rtol=1e-4, atol=1e-7 * np.abs(H[k]).max())
    assert np.all(dH[("hip", 0.5)][:, e] == 0) and np.all(dH[("hip", 1.0)][:, j] == 0)
    assert np.any(dH[("hip", 0.5)][:, j] != 0) and np.any(dH[("hip", 1.0)][:, e] != 0)


def test_the_split_starts_at_the_shared_point_whatever_its_base():
    """θ̃ is relative to a model's base: the split model's start at a point is that point (its
    FRFs are the shared model's there), also when the point is not the split model's base."""
    b = BASE.replace(kp_a=BASE["kp_a"] * 1.2, g_ls=BASE["g_ls"] * 0.8)
    sm = AmplitudeSplit("closed", FITTED, BASE, "g_ls")
    th = sm.start(b)
    assert sm.params(th)["kp_a"] == pytest.approx(b["kp_a"]) and sm.params(th)["g_ls@1"] == pytest.approx(b["g_ls"])
    m = FRFModel("closed", FITTED, b)
    H0 = m.update_signals(np.zeros(m.par.n))
    H1 = sm.update_signals(th)
    for k in H0:
        np.testing.assert_allclose(H1[k], H0[k], rtol=1e-9, atol=1e-12)


def test_the_scan_names_the_parameter_that_differs_between_the_amplitudes_and_its_ratio():
    res = _scan(_data("g_ls", 1.15))
    best = res["candidates"][0]
    assert best["parameter"] == "g_ls" and res["significant"][0] == "g_ls"
    assert best["ratio"] == pytest.approx(1.15, rel=0.02)
    assert best["values"]["1"] == pytest.approx(SHARED["g_ls"], rel=0.02)
    assert best["reduction"] > 0.8  # down to the noise
    # the others can absorb part of it (significant), but the data tell them from the best
    assert res["indistinguishable"] == ["g_ls"]
    for c in res["candidates"]:
        assert 0.0 <= c["p_adjusted"] <= 1.0 and c["reduction"] <= best["reduction"]


def test_a_candidate_outside_the_fitted_set_is_fitted_shared_and_found():
    """A passive ankle stiffness 1.3× larger at 0.5° (short-range stiffness is larger for smaller
    movements): the scan adds kpas_a to the shared fit and names its split. (A small change of
    the FRFs: 0.2 % noise, so that it stands well above it.)"""
    res = amplitude_scan(_data("kpas_a", 1.3, noise=0.002), "closed", base=BASE, group={"params": {}}, fitted=FITTED,
                         candidates=("kpas_a", "kp_a", "g_ls"), max_iter=40)
    assert "kpas_a" in res["shared"]["params"]
    best = res["candidates"][0]
    assert best["parameter"] == "kpas_a" and best["ratio"] == pytest.approx(1.3, rel=0.02)
    assert best["reduction"] > 0.8 and res["indistinguishable"] == ["kpas_a"]


def test_the_scan_claims_nothing_when_every_parameter_is_shared():
    res = _scan(_data())
    assert res["significant"] == [] and res["indistinguishable"] == []
    assert all(c["reduction"] < 0.1 for c in res["candidates"])


def test_near_equivalent_splits_are_reported_together():
    """A larger gravitational ankle torque estimate and a smaller ankle P gain make nearly the
    same change of the FRFs: with 1 % noise the data cannot tell them apart, and say so."""
    res = _scan(_data("g_ga", 1.1))
    assert res["candidates"][0]["parameter"] in ("g_ga", "kp_a")
    assert set(res["indistinguishable"]) == {"g_ga", "kp_a"}


def test_bad_input_gets_one_line_errors():
    one = {("S1", "closed"): {k: v for k, v in _data(noise=0.0)[("S1", "closed")].items() if k[1] == 1.0}}
    with pytest.raises(InputError, match="one amplitude"):
        _scan(one)
    with pytest.raises(InputError, match="unknown parameter 'k_xx'"):
        amplitude_scan(_data(noise=0.0), "closed", base=BASE, group={"params": {}}, fitted=FITTED, candidates=("k_xx",))
    with pytest.raises(InputError, match="nobody has eye condition"):
        amplitude_scan(_data(noise=0.0), "open", base=BASE, group={"params": {}}, fitted=FITTED)


def test_fit_frf_trust_region_and_corrected_start():
    """``trust`` keeps every θ̃ within the box around the start; ``correct_start`` makes the
    start a candidate the fit can only improve on (its time-domain frf_vaf is never lower)."""
    from deccasadi.experiments.frf_fit import fit_frf, frf_vaf

    G = _data("g_ls", 1.15)[("S1", "closed")]
    m = FRFModel("closed", FITTED, BASE)
    th0 = np.zeros(m.par.n)
    v0 = frf_vaf(m.update_signals(th0), G)
    m = FRFModel("closed", FITTED, BASE)
    res = fit_frf(m, G, starts=[th0], n_random=0, max_iter=20, trust=0.02, correct_start=True)
    assert np.all(np.abs(res["theta"] - th0) <= 0.02 + 1e-9)
    assert res["frf_vaf"] >= v0 - 1e-12
    free = fit_frf(FRFModel("closed", FITTED, BASE), G, starts=[th0], n_random=0, max_iter=20, correct_start=True)
    assert np.max(np.abs(free["theta"] - th0)) > 0.02 and free["frf_vaf"] > res["frf_vaf"]
