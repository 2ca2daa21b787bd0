"""The amplitude law on the people: a parameter's amplitude dependence shared by a population,
learnt from the other people's held-out amplitudes and tested on each person's, against
synthetic people whose FRFs hold a known factor between the amplitudes (and none)."""
import json
import numpy as np
import pytest

from deccasadi.errors import InputError
from deccasadi.experiments.frf_amplitude import amplitude_law
from deccasadi.experiments.frf_fit import FRFModel
from deccasadi.model.parameters import ParameterSet

BASE = ParameterSet.from_preset("start").replace(g_fs=1.5, t_fs=0.004)  # the foot-space pathway open
AMPS = (0.5, 1.0)


def _people(n=7, split=None, factor=1.0, noise=0.003, seed=3):
    """n people (kp_a, kd_a and g_ls spread ±10 % about BASE); ``split`` × ``factor`` at 0.5°
    only. FRFs from the time-domain model plus complex noise (``noise`` × the mean |H|, twice
    at 0.5°). Records as frf_study writes them, with each amplitude's 'held-out fit' the
    person's truth at that amplitude (the one-amplitude fit a perfect fit would give)."""
    rng = np.random.default_rng(seed)
    data, records = {}, []
    for i in range(n):
        s = f"P{i}"
        truth = {k: BASE[k] * float(rng.uniform(0.9, 1.1)) for k in ("kp_a", "kd_a", "g_ls")}
        H, ho = {}, {}
        for a in AMPS:
            t = dict(truth)
            if split and a == AMPS[0]:
                t[split] = t[split] * factor
            m = FRFModel("closed", tuple(t), BASE, amplitudes=(a,))
            for k, v in m.time_domain.model_frf(t).items():
                H[k] = v + noise * np.abs(v).mean() / a * (rng.normal(size=v.shape) + 1j * rng.normal(size=v.shape))
            ho[a] = {"params": t}
        data[(s, "closed")] = H
        records.append({"subject": s, "eyes": "closed", "success": True, "heldout": ho, "loo_group_mean": 0.5})
    return data, records


def test_a_shared_factor_is_learnt_from_the_others_and_predicts_each_person(monkeypatch):
    """g_ls × 0.85 at 0.5° in everybody: the factors per direction are 0.85 and 1/0.85 (product
    1: an amplitude law), the others' median predicts every person's held-out amplitude far
    better than the one-amplitude fit alone, and the law is supported; a wrong parameter
    (kp_a) removes less. A prediction that falls (made to, for P6 with kp_a) counts as a loss,
    not as a person left out."""
    from deccasadi.experiments import frf_amplitude as fa

    real = fa.law_predict_task

    def falls_for_p6(shared, index, payload):
        if payload[0] == "P6" and payload[3] == "kp_a":
            return {"index": index, "subject": "P6", "eyes": payload[1], "parameter": payload[3], "a": payload[4],
                    "b": payload[5], "factor": payload[7], "success": False, "fell": True, "reason": "FallError"}
        return real(shared, index, payload)

    monkeypatch.setattr(fa, "law_predict_task", falls_for_p6)
    monkeypatch.setenv("DECCASADI_INPROCESS", "1")  # the patch lives in this process, not in a worker
    data, records = _people(split="g_ls", factor=0.85)
    res = amplitude_law(data, records, {"closed": {}}, ["g_ls", "kp_a"], base=BASE)["closed"]
    r = res["g_ls"]
    assert r["n"] == 7 and r["n_fell"] == 0
    k = res["kp_a"]
    assert k["n"] == 7 and k["n_fell"] == 2
    assert k["people"]["P6"]["gain"] == -1.0 and k["people"]["P6"]["after"] is None
    assert k["heldout_frf_vaf_after"]["n"] == 6 and not k["supported"]
    assert r["factors"]["0.5->1"]["median"] == pytest.approx(1 / 0.85, rel=0.02)
    assert r["factors"]["1->0.5"]["median"] == pytest.approx(0.85, rel=0.02)
    assert r["reciprocity"] == pytest.approx(1.0, abs=0.03)
    assert r["median_heldout_gain"] > 0.8
    assert r["n_better"] == 7 and r["supported"]
    assert r["heldout_frf_vaf_after"]["median"] > r["heldout_frf_vaf_before"]["median"]
    assert 0.0 <= r["beats_loo_before"] <= r["beats_loo_after"] <= 1.0
    assert res["kp_a"]["median_heldout_gain"] < r["median_heldout_gain"] - 0.2


def test_no_amplitude_dependence_gives_no_law():
    """No factor in the data: the learnt factors are 1 within the noise and the law is not
    supported (its held-out gains are fitting noise, of either sign)."""
    data, records = _people(seed=5)
    r = amplitude_law(data, records, {"closed": {}}, ["g_ls"], base=BASE)["closed"]["g_ls"]
    assert r["factors"]["0.5->1"]["median"] == pytest.approx(1.0, abs=0.03)
    assert not r["supported"]
    assert abs(r["median_heldout_gain"]) < 0.2


def test_bad_input_is_one_line(tmp_path):
    data, records = _people(n=1)
    amplitude_law(data, records, {"closed": {}}, ["g_ls"], base=BASE, run_dir=tmp_path)
    # resumed with other candidates: the journal's records are another run's, redone (not read as this one's)
    with pytest.warns(RuntimeWarning, match="law_factors.jsonl: 2 record\\(s\\) written by another run"):
        got = amplitude_law(data, records, {"closed": {}}, ["kp_a"], base=BASE, run_dir=tmp_path, resume=True)
    fresh = amplitude_law(data, records, {"closed": {}}, ["kp_a"], base=BASE, run_dir=tmp_path / "fresh")
    assert json.dumps(got, sort_keys=True) == json.dumps(fresh, sort_keys=True)
    with pytest.raises(InputError, match="^amplitude law, eyes closed: unknown parameter 'g_xx'"):
        amplitude_law(data, records, {"closed": {}}, ["g_xx"], base=BASE)
    with pytest.raises(InputError, match="no group fit"):
        amplitude_law(data, records, {}, ["g_ls"], base=BASE)
    with pytest.raises(InputError, match="no measured FRFs"):
        amplitude_law({}, records, {"closed": {}}, ["g_ls"], base=BASE)


def test_a_small_factor_is_found_not_left_at_one():
    """Every person's own factor, found by the defect-corrected 1-D search, for a small true
    factor (K_P,a × 0.97 at 0.5°: 1/0.97 from 0.5° to 1°, 0.97 back), for each of several
    people; the time-domain error at it is below the error at factor 1."""
    from deccasadi.experiments.frf_amplitude import law_factor_task

    data, records = _people(n=3, split="kp_a", factor=0.97, noise=1e-4, seed=11)
    shared = {"base": BASE, "group": {"closed": {}}}
    for r in records:
        for a, b, want in ((0.5, 1.0, 1 / 0.97), (1.0, 0.5, 0.97)):
            f = law_factor_task(shared, 0, (r["subject"], "closed", data[(r["subject"], "closed")], "kp_a", a, b,
                                            r["heldout"][a]["params"]))
            assert f["success"], f.get("reason")
            assert f["factor"] == pytest.approx(want, rel=3e-3)
            assert f["sse"] < 0.1 * f["sse_at_1"]


def test_the_factor_search_takes_the_valley_nearest_the_fit():
    """The 1-D search returns the minimum nearest its start even where a deeper valley lies
    elsewhere in the range, past a plateau (an unstable band's constant penalty): a search over
    the whole range from a measured person's fit landed there and reported no gain. It follows
    a minimum beyond its first window."""
    from deccasadi.experiments.frf_amplitude import _local_min

    def f(u):
        if u <= -0.45:
            return 4 * (u + 0.55) ** 2  # the deeper valley, at a factor 0.58
        if u < -0.2:
            return 50.0  # the unstable band's plateau
        return (u - 0.03) ** 2 + 1.0  # the valley nearest the fit

    assert _local_min(f, 0.0, np.log(0.1), np.log(10)) == pytest.approx(0.03, abs=1e-3)
    assert _local_min(lambda u: (u - 1.0) ** 2, 0.0, np.log(0.1), np.log(10)) == pytest.approx(1.0, abs=1e-3)
