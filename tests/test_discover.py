"""Closing the loop: residual attribution, and discovery on data with an undeclared effect."""
import numpy as np
import pytest

from deccasadi.model.body import Body
from deccasadi.sim.synthetic import simulate_trial
from deccasadi.model.effects import EFFECTS
from deccasadi.data.io import Trial
from deccasadi.model.parameters import ParameterSet
from deccasadi.loop.residuals import attribute, cross_correlation, stimulus_lines, whiteness
from deccasadi.model.stimuli import condition

FIT = ("g_fs", "g_ls", "g_ga", "td_a")
#: the library without force lag's known equivalent, activation lag (refitted beside force lag when
#: the score tests leave it out: the tests of other mechanisms on force-lag data would run it too)
NO_TWIN = tuple(n for n in EFFECTS if EFFECTS[n].library and n != "activation_lag")


def test_attribution_of_a_known_residual():
    st = condition("high", dt=0.01, period=8.0)
    lines = stimulus_lines(st)
    t = st.time()
    kf, kv = lines["FS"][0], lines["VS"][1]
    e = 3.0 * np.sin(2 * np.pi * kf * t / 8.0) + 1.0 * np.cos(2 * np.pi * kv * t / 8.0) + 2.0 * np.sin(2 * np.pi * 2 * t / 8.0)
    a = attribute(e, lines, 8.0, f_split=0.5)
    assert a["by_input"]["FS"] == pytest.approx(9 / 14, rel=1e-9)
    assert a["by_input"]["VS"] == pytest.approx(1 / 14, rel=1e-9)
    assert a["by_input"]["none"] == pytest.approx(4 / 14, rel=1e-9)  # harmonic 2: no perturbation
    f = np.array([kf, kv, 2]) / 8.0
    low = sum(p for p, fi in zip((9, 1, 4), f) if fi < 0.5) / 14
    assert a["by_band"]["low"] == pytest.approx(low, rel=1e-9)


def test_whiteness_and_cross_correlation():
    rng = np.random.default_rng(0)
    w = rng.normal(size=4000)
    assert whiteness(w)["white"]
    assert not whiteness(np.convolve(w, np.ones(20) / 20, "same"))["white"]
    u = rng.normal(size=4000)
    assert cross_correlation(np.roll(u, 5) + 0.1 * w, u)["significant"]
    assert cross_correlation(np.roll(u, 5) + 0.1 * w, u)["lag_steps"] == 5


def _trials(effect=None, values=None, seed=0, period=4.0, cycles=8, noise=2e-4):
    body = Body.winter()
    truth = ParameterSet.from_preset("subject2", body)
    out = []
    for i, c in enumerate(("low", "high")):
        eff = (effect,) if effect else ()
        t, d, m = simulate_trial(truth, body, c, cycles, noise, seed + i, eff, values or {}, period=period)
        out.append(Trial(f"<{c}>", t, d, m))
    # the fitted base parameters start from the thesis' start values, the rest are known
    base = truth.replace(**{k: ParameterSet.from_preset("start")[k] for k in FIT})
    return out, base


def test_the_refit_start_does_not_depend_on_the_documented_magnitude(monkeypatch):
    """Nothing of a generated case's truth may leak into the refit: the score-step start is the
    same whatever the effect's documented moderate magnitude is."""
    import dataclasses

    from deccasadi.loop import discover as D

    e = EFFECTS["torque_feedback"]
    step = {"g_tf": 0.42}
    a = D.score_step_start({"g_fs": 2.0}, e, step)
    e2 = dataclasses.replace(e, moderate={"g_tf": 0.01, "tau_tf": 17.0})
    b = D.score_step_start({"g_fs": 2.0}, e2, step)
    assert a == b
    assert a["g_tf"] == pytest.approx(0.42) and a["tau_tf"] == e.null()["tau_tf"]  # nuisance at its default
    # a step beyond a bound is clipped into the bounds, not to any magnitude
    c = D.score_step_start({}, e, {"g_tf": 7.0})
    assert 0.99 < c["g_tf"] < 1.0


def test_discovery_names_a_library_effect_at_an_undocumented_magnitude(tmp_path):
    """force_lag at 2.1× its documented magnitude, through the CLI entry (run directory, keys,
    figures): named, its time constant within 10 %, confidences in [0, 1]."""
    import json

    from deccasadi.data.io import write_trial
    from deccasadi.runs import run_discover

    tau = 2.1 * EFFECTS["force_lag"].moderate["tau_f"]
    trials, base = _trials("force_lag", {"tau_f": tau}, seed=11)
    paths = [write_trial(tmp_path / f"{tr.condition}.csv", tr.t, tr.data, tr.meta) for tr in trials]
    run_discover(paths, tmp_path / "run", fitted=FIT, base=base, n_refit=1, augment=False, progress=False)
    res = json.loads((tmp_path / "run" / "result.json").read_text())
    for k in ("baseline", "residual", "ranking", "selected", "after", "params", "augmentation", "indistinguishable"):
        assert k in res
    assert res["selected"] == "force_lag", res["verdict"]
    assert res["criterion"]["compared"] == "cycle averages"  # periodic data: the thesis' objective
    assert res["baseline"]["starts"] is None  # the base fit from the start set alone
    chosen = [c for c in res["candidates"] if c["effect"] == "force_lag"][0]
    assert abs(chosen["params"]["tau_f"] / tau - 1) < 0.1
    assert chosen["heldout_condition_gain"] > 0.5 and chosen["heldout_gain"] > 0.5
    for c in res["candidates"]:
        assert 0.0 <= c["explained_fraction"] <= 1.0
    assert 0.0 <= res["confidence"] <= 1.0
    assert res["after"]["objective"] < 0.2 * res["baseline"]["objective"]
    lo, hi = chosen["intervals"]["tau_f"]
    assert lo < tau < hi and hi < 2 * tau
    # the final estimate on all the cycles: a fit of that error from the fitting cycles' estimate
    fin = res["final"]
    assert fin["effect"] == "force_lag" and fin["params_start"]["tau_f"] == chosen["params"]["tau_f"]
    # the lower of the final fits' ends (no more than 0.1 % above the start point: the same point; a
    # converged end within 0.1 % of the lowest preferred); the second start only when the first leaves
    # more than RETRY_FLOOR x the noise floor; a continuation from the chosen end only when that did not converge
    from deccasadi.loop.discover import RETRY_FLOOR

    assert fin["second_start"] == (fin["starts"][0]["objective"] > RETRY_FLOOR * fin["noise_floor"])
    assert len(fin["starts"]) == 1 + fin["second_start"] + fin["continued"] and fin["start"] is not None
    low = min(x["objective"] for x in fin["starts"])
    assert fin["objective"] <= low * (1 + 1e-3)
    assert fin["converged"] or not any(x["converged"] and x["objective"] <= low * (1 + 1e-3) for x in fin["starts"])
    assert fin["objective"] <= fin["objective_start"] * (1 + 1e-3)
    assert abs(fin["params"]["tau_f"] / tau - 1) < 0.1 and res["params"]["tau_f"] == fin["params"]["tau_f"]
    lo, hi = fin["intervals"]["tau_f"]
    assert lo < tau < hi
    assert "Final estimate" in (tmp_path / "run" / "report.md").read_text()
    assert (tmp_path / "run" / "residual_spectrum.png").exists() and (tmp_path / "run" / "fit_before_after.png").exists()
    assert "held-out condition" in (tmp_path / "run" / "report.md").read_text()


def test_known_equivalences_are_recorded():
    from deccasadi.loop.discover import EQUIVALENCES

    pairs = [set(q["effects"]) for q in EQUIVALENCES]
    assert {"torque_feedback", "integral_control"} in pairs
    assert all(q["separate_by"] for q in EQUIVALENCES)


def test_refit_start_backtracks_along_the_score_step():
    """The refit starts at the fraction of the score step with the smallest forward error
    (here a fake error with its minimum at 10 % of the step; a fall is skipped)."""
    from deccasadi.loop.discover import STEP_FRACTIONS, _backtrack
    from deccasadi.errors import FallError

    e = EFFECTS["activation_lag"]
    full = {"g_fs": 2.0, "tau_act_a": 0.03, "tau_act_h": 0.02}
    seen = []

    class Fake:
        def evaluate(self, p):
            seen.append(p)
            a = p["tau_act_a"] / 0.03
            if a == pytest.approx(0.5):
                raise FallError("fell")
            return {"objective": (a - 0.1) ** 2 + 1.0}

    s = _backtrack(Fake(), full, e, {"tau_act_a": 0.1, "tau_act_h": 0.1})
    assert len(seen) == len(STEP_FRACTIONS)
    assert s["tau_act_a"] == pytest.approx(0.003) and s["tau_act_h"] == pytest.approx(0.002)
    assert s["g_fs"] == 2.0  # the base parameters stay where the base fit left them
    # an effect whose score test moved nothing keeps its start
    assert _backtrack(Fake(), full, e, {}) is full


def test_heldout_gain_when_the_base_or_the_candidate_falls():
    """A zoo case was lost when the base fitted without the held-out condition fell on it: the
    gain is then 1 for a candidate that stays up and 0 for one that falls too."""
    from deccasadi.loop.discover import heldout_gain

    assert heldout_gain(2.0, 0.5) == pytest.approx(0.75)
    assert heldout_gain(np.inf, 3.0) == 1.0
    assert heldout_gain(np.inf, np.inf) == 0.0
    assert heldout_gain(2.0, np.inf) == -np.inf
    assert heldout_gain(0.0, 1.0) == 0.0


def test_score_test_points_a_passive_coupling_to_the_cross_joint_family():
    """Data with an ankle–hip passive coupling (outside the library): among the augmentations
    the score test ranks a passive cross-joint term first, and the library effects below it
    (the one-signal shapes could not carry it: the zoo's misses before the family existed)."""
    from deccasadi.fit.identify import fit
    from deccasadi.loop import discover as D
    from deccasadi.model.effects import AUGMENTATIONS, LIBRARY

    trials, base = _trials("hip_ankle_coupling", {"k_ah": 80.0}, seed=5)
    condsA = D._conditions(trials, 0.01, D.CYCLES_A)
    probA = D._problem(condsA, base, FIT, (), 8)
    bf = fit(probA, "ipopt", starts=1, seed=0, workers=1)
    ranking, _ = D.score_candidates(condsA, probA.params(bf["params"]), FIT, list(LIBRARY) + list(AUGMENTATIONS), 8)
    augs = [d for d in ranking if d["augmentation"]]
    assert augs[0]["effect"] in ("aug_cross_ankle_hip_passive", "aug_cross_ankle_passive", "aug_cross_hip_passive"), \
        [d["effect"] for d in augs[:5]]
    assert augs[0]["p_value"] < 1e-6
    assert ranking[0]["augmentation"], [d["effect"] for d in ranking[:5]]


def _zoo():
    """problems/discovery_zoo.py as a module (it is a script, not part of the package)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("zoo", Path(__file__).parents[1] / "problems" / "discovery_zoo.py")
    zoo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(zoo)
    return zoo


def test_a_library_effect_on_the_bound_of_its_range_is_flagged():
    """A parameter pushed to a bound other than its null is flagged (the zoo's proprioceptive
    delay was claimed as torque feedback with τ_tf = 0.5 s, its floor); a null-valued bound, an
    interior value and the truths the zoo draws at random magnitudes are not."""
    from deccasadi.loop.discover import on_bound

    tf = EFFECTS["torque_feedback"]
    assert on_bound(tf, {"g_tf": 0.24, "tau_tf": 0.5 + 1e-12}) == ["tau_tf"]
    assert on_bound(tf, {"g_tf": 1.0, "tau_tf": 3.0}) == ["g_tf"]
    assert on_bound(tf, {"g_tf": 0.0, "tau_tf": 3.0}) == []  # g_tf = 0 is the null (the effect off)
    assert on_bound(tf, {"g_tf": 0.3, "tau_tf": 0.6}) == []
    assert on_bound(EFFECTS["tilt_scale"], {"s_fs": 3.0}) == ["s_fs"]
    assert on_bound(EFFECTS["activation_lag"], {"tau_act_a": 0.0, "tau_act_h": 0.02}) == []
    zoo = _zoo()
    rng = np.random.default_rng(0)
    for name in zoo.VISIBLE:
        for _ in range(300):
            eff = zoo.draw_case(rng, name, FIT, 0.0)[3]
            assert on_bound(EFFECTS[name], eff) == [], (name, eff)


def test_cycle_variation_tells_a_periodic_response_from_a_self_sustained_oscillation():
    """Periodic sway plus white noise: the cycles vary as much as the noise (ratio ≈ 1). The
    same trials with a 2.7-Hz oscillation whose phase drifts from cycle to cycle (not a
    harmonic of the 4-s cycle; amplitude 5x the noise SD): not periodic, the peak found there."""
    from deccasadi.loop.residuals import PERIODIC_RATIO, cycle_variation, periodicity_caveat

    trials, _ = _trials(seed=3)
    cv = cycle_variation(trials)
    assert cv["periodic"] and 0.8 < cv["ratio"] < 1.3, cv
    osc = []
    for tr in trials:
        data = dict(tr.data)
        data["TS"] = data["TS"] + 5 * 2e-4 * np.sin(2 * np.pi * 2.7 * tr.t)
        osc.append(Trial(tr.path, tr.t, data, tr.meta))
    cv = cycle_variation(osc)
    assert not cv["periodic"] and cv["ratio"] > 3 * PERIODIC_RATIO, cv
    assert abs(cv["peak_hz"] - 2.7) <= 0.25 and cv["signal"].endswith(":TS")
    assert "not a periodic steady state" in periodicity_caveat(cv) and periodicity_caveat(cycle_variation(trials)) is None
    assert 0.5 < cv["later_over_earlier"] < 2 and "self-sustained oscillation" in periodicity_caveat(cv)
    # a slow transient from the start (τ 3 s, 0.1 rad in the trunk) dies out over the cycles: said to be one
    slow = []
    for tr in trials:
        data = dict(tr.data)
        data["TS"] = data["TS"] + 0.1 * np.exp(-tr.t / 3.0)
        slow.append(Trial(tr.path, tr.t, data, tr.meta))
    cv = cycle_variation(slow)
    assert not cv["periodic"] and cv["later_over_earlier"] < 0.01, cv
    assert "dies out over the cycles" in periodicity_caveat(cv) and "a transient from the start" in periodicity_caveat(cv)
    # two cycles, the first skipped: one cycle cannot vary from the others, so nothing is told
    n = trials[0].samples_per_cycle
    short = [Trial(tr.path, tr.t[:2 * n], {k: v[:2 * n] for k, v in tr.data.items()}, tr.meta) for tr in osc]
    assert short[0].cycles == 2
    cv = cycle_variation(short)
    assert cv["periodic"] is None and periodicity_caveat(cv) is None


def test_a_cycle_to_cycle_change_below_the_noise_floor_is_periodic_however_white_the_rest():
    """Noise-free trials made exactly periodic (each cycle the mean cycle), plus a 2.7-Hz
    oscillation whose phase drifts from cycle to cycle: with no noise its ratio to the white level
    above 10 Hz is huge at any size, but at 1e-4 of the sway's RMS (below the 0.1 % floor no data
    go below) it cannot raise any data's noise floor — periodic, no caveat; at 1e-2 it is flagged,
    and the signal it is in is the one named (the other, exactly periodic, is not the worst)."""
    from deccasadi.loop.residuals import PERIODIC_RATIO, cycle_variation, periodicity_caveat

    body = Body.winter()
    truth = ParameterSet.from_preset("subject2", body)
    t, d, m = simulate_trial(truth, body, "low", 8, 0.0, 0, period=4.0)
    tr = Trial("<low>", t, d, m)
    periodic = dict(tr.data)
    for k in ("LS", "TS"):
        periodic[k] = np.tile(tr.cycle_matrix(k).mean(axis=0), tr.cycles)
    rms = float(np.sqrt(np.mean(periodic["TS"] ** 2)))
    out = {}
    for size in (1e-4, 1e-2):
        data = dict(periodic)
        data["TS"] = periodic["TS"] + size * rms * np.sqrt(2) * np.sin(2 * np.pi * 2.7 * tr.t)
        out[size] = cycle_variation([Trial(tr.path, tr.t, data, tr.meta)])
    small, big = out[1e-4], out[1e-2]
    assert small["by_signal"]["low:TS"]["ratio"] > 10 * PERIODIC_RATIO  # no noise: the ratio alone would flag it
    assert small["by_signal"]["low:TS"]["relative"] == pytest.approx(1e-4, rel=0.2)
    assert small["periodic"] and periodicity_caveat(small) is None
    assert not big["periodic"] and big["signal"] == "low:TS" and abs(big["peak_hz"] - 2.7) <= 0.25
    assert "not a periodic steady state" in periodicity_caveat(big)


def test_cycle_deviation_tells_a_dying_transient_from_a_sustained_oscillation_without_noise():
    """Noise-free cycles (no white-noise reference): a periodic response plus a transient from
    rest (τ 1 s) dies out — the last cycle-to-cycle change is e^-80 of the first; plus a
    2.85-Hz oscillation 0.1x the response's amplitude whose phase moves from cycle to cycle,
    the change stays (ratio 1) and the deviation is about that amplitude ratio; identical
    cycles do not deviate at all."""
    from deccasadi.loop.residuals import cycle_deviation

    t = np.arange(1600) * 0.01  # one 16-s cycle
    resp = np.sin(2 * np.pi * t / 16) + 0.3 * np.sin(2 * np.pi * 5 * t / 16)
    trans = np.array([resp + 0.1 * np.exp(-(t + 16 * k)) for k in range(7)])
    osc = np.array([resp + 0.1 * np.sin(2 * np.pi * 2.85 * (t + 16 * k)) for k in range(7)])
    d = cycle_deviation(trans)
    assert d["last_to_first"] < 1e-12 and d["relative"] < 0.02 and not d["sustained"], d
    d = cycle_deviation(osc)
    assert abs(d["last_to_first"] - 1) < 1e-6 and 0.05 < d["relative"] < 0.15 and d["sustained"], d
    d = cycle_deviation(np.tile(resp, (7, 1)))
    assert d["relative"] < 1e-12 and d["last_to_first"] is None and not d["sustained"], d


def test_a_selected_effect_whose_estimate_sits_on_a_bound_is_not_claimed(monkeypatch):
    """The wiring of the bound rule: with force_lag's τ_F declared on a bound, the force-lag
    data that name it otherwise (the CLI test above) claim nothing, say why, record the
    demoted effect with its estimate on all the data, and report the base model's error."""
    import deccasadi.loop.discover as D

    real = D.on_bound
    monkeypatch.setattr(D, "on_bound", lambda e, p: ["tau_f"] if e.name == "force_lag" else real(e, p))
    tau = 2.1 * EFFECTS["force_lag"].moderate["tau_f"]
    trials, base = _trials("force_lag", {"tau_f": tau}, seed=11)
    res = D.discover(trials, fitted=FIT, base=base, n_refit=1, augment=False)
    assert res["selected"] is None and res["best_candidate"] == "force_lag"
    assert res["demoted"]["effect"] == "force_lag" and res["demoted"]["on_bound"] == ["tau_f"]
    assert res["demoted"]["params"] == res["final"]["params"]  # judged on the estimate on all the data
    assert "on the bound of its range" in res["verdict"] and "not claimed" in res["verdict"]
    assert res["after"]["objective"] == res["baseline"]["objective"]


@pytest.mark.parametrize("moved", [False, True])
def test_a_final_fit_that_did_not_converge_reports_the_fitting_cycles_intervals(monkeypatch, moved):
    """When the final fit gives no intervals (NaN: it did not converge), the selected fit's
    on A are reported instead — the same as that candidate's, containing the truth — and
    the result says where they come from. If the final estimate lies outside them (moved: its
    τ_F at 1.5× the truth, above the fit on A's interval — as when the fit on A was bent and the
    final fit moved on), they say nothing about it: none is reported, and the result and report say why."""
    import deccasadi.loop.discover as D
    from pathlib import Path

    from deccasadi.runs import discovery_report_sections

    real = D._final_fit
    tau = 2.1 * EFFECTS["force_lag"].moderate["tau_f"]

    def unconverged(*a, **k):
        out = real(*a, **k)
        out["intervals"] = {pn: [float("nan"), float("nan")] for pn in out["params"]}
        if moved:  # outside the fit on A's interval
            out["params"]["tau_f"] = out["all_params"]["tau_f"] = 1.5 * tau
        return out

    monkeypatch.setattr(D, "_final_fit", unconverged)
    trials, base = _trials("force_lag", {"tau_f": tau}, seed=11)
    res = D.discover(trials, fitted=FIT, base=base, n_refit=1, augment=False)
    assert res["selected"] == "force_lag"
    chosen = next(c for c in res["candidates"] if c["effect"] == "force_lag")
    assert chosen["intervals"]["tau_f"][0] < tau < chosen["intervals"]["tau_f"][1]
    lo, hi = res["final"]["intervals"]["tau_f"]
    if not moved:
        assert [lo, hi] == chosen["intervals"]["tau_f"]
        assert "did not converge" in res["final"]["intervals_from"] and "no_intervals" not in res["final"]
    else:
        assert not D.intervals_given(res["final"]["intervals"], ["tau_f"])
        assert "intervals_from" not in res["final"] and "do not contain its estimate" in res["final"]["no_intervals"]
        text = "".join(body for _, body, _ in discovery_report_sections(res, [Path("a.png"), Path("b.png")]))
        assert "No intervals: the final fit did not converge" in text


def test_a_final_fit_that_ends_unconverged_is_continued_to_an_optimum_with_its_own_intervals(monkeypatch):
    """The final fit's Gauss-Newton first start cut to one evaluation ends where it began, at
    the fitting cycles' estimate, which is not an optimum on all the cycles: not converged.
    IPOPT then continues from that end; its converged end is reported, with the intervals of the
    reported estimate itself (containing the truth), not the fitting cycles' fallback."""
    import deccasadi.loop.discover as D

    monkeypatch.setattr(D, "FINAL_MAX_NFEV", 1)
    tau = 2.1 * EFFECTS["force_lag"].moderate["tau_f"]
    trials, base = _trials("force_lag", {"tau_f": tau}, seed=11)
    res = D.discover(trials, fitted=FIT, base=base, n_refit=1, augment=False)
    assert res["selected"] == "force_lag"
    fin = res["final"]
    first = fin["starts"][0]
    assert first["start"] == "fitting cycles' estimate" and not first["converged"]  # the premise
    assert fin["continued"] and fin["start"] == "continued from the best end" and fin["converged"]
    assert fin["objective"] <= fin["objective_start"] * (1 + 1e-3)  # the rule's "same point" (gaps)
    lo, hi = fin["intervals"]["tau_f"]
    assert lo < fin["params"]["tau_f"] < hi and lo < tau < hi
    assert "intervals_from" not in fin and "no_intervals" not in fin
    assert abs(fin["params"]["tau_f"] / tau - 1) < 0.05


def test_the_zoo_judges_an_interval_only_where_one_was_given():
    """A named effect whose final fit did not converge has no interval ([None, None], or NaN
    before the record is written): not judged (the judge crashed on None and called NaN a miss);
    a given interval is judged either way."""
    zoo = _zoo()
    rec = {"truth_effect": "force_lag", "selected": "force_lag", "indistinguishable": [], "truth_values": {"tau_f": 0.1},
           "param_errors": {"tau_f": 0.01}, "intervals": {"tau_f": [None, None]}}
    j = zoo.judge(rec)
    assert j["right"] and j["truth_in_interval"] is None
    # in the worker, before the record is written as JSON, the same interval is NaN
    assert zoo.judge({**rec, "intervals": {"tau_f": [float("nan"), float("nan")]}})["truth_in_interval"] is None
    assert zoo.judge({**rec, "intervals": {"tau_f": [0.09, 0.11]}})["truth_in_interval"] is True
    assert zoo.judge({**rec, "intervals": {"tau_f": [0.102, 0.11]}})["truth_in_interval"] is False


def test_the_refit_without_the_heldout_condition_runs_for_the_candidates_that_pass_on_a_and_b(tmp_path):
    """Three library candidates refitted on force-lag data: each is fitted on A; only those whose
    BIC and held-out cycles pass are refitted without the held-out condition (a candidate that
    fails on A or B fails whatever C says), and the choice needs all three tests."""
    from deccasadi.fit.runner import read_journal
    from deccasadi.loop.discover import BIC_MARGIN, HELDOUT_GAIN, discover

    trials, base = _trials("force_lag", {"tau_f": 1.7 * EFFECTS["force_lag"].moderate["tau_f"]}, seed=21)
    res = discover(trials, fitted=FIT, base=base, n_refit=3, augment=False, run_dir=tmp_path, workers=1,
                   final_refit=False)
    cands = [c for c in res["candidates"] if "delta_bic" in c]
    assert len(cands) == 3, res["candidates"]
    ab = {c["effect"] for c in cands if c["delta_bic"] < -BIC_MARGIN and c["heldout_gain"] > HELDOUT_GAIN}
    first = res["candidates"][0]["effect"]  # the round's journals are named after its first candidate
    runC = {tuple(r["label"])[0] for r in read_journal(tmp_path / f"refits_{first}_C.jsonl")} if ab else set()
    assert runC == ab and "force_lag" in ab and len(ab) < 3, (ab, [(c["effect"], c["delta_bic"], c["heldout_gain"]) for c in cands])
    for c in cands:
        assert (c.get("ssr_heldout_condition") is not None) is (c["effect"] in ab)
        assert c["heldout_condition_refit"] is (c["effect"] in runC)
        if c["effect"] in ab and c["heldout_condition_gain"] > HELDOUT_GAIN:  # confirmed: no spread needed
            assert c["heldout_condition_spread"] is None and c["heldout_condition_informative"] is None
        elif c["effect"] in ab:  # it refuses unless it cannot tell (a difference within twice its spread)
            informative = abs(c["ssr_heldout_condition"] - res["baseline"]["objective_heldout_condition"]) \
                >= 2 * c["heldout_condition_spread"]
            assert c["heldout_condition_informative"] is informative and c["heldout_condition_spread"] > 0
        assert c["passes"] is (c["effect"] in ab and (c["heldout_condition_gain"] > HELDOUT_GAIN
                                                      or not c["heldout_condition_informative"]))
    assert res["selected"] == "force_lag"
    # the report's table says "not run" for exactly the candidates not refitted without it
    from deccasadi.runs import discovery_report_sections

    text = "\n".join(body for _, body, _ in discovery_report_sections(res, [tmp_path / "a.png"] * 3))
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and any(ln.startswith(f"| {c['effect']} |") for c in cands)
            and "not run" in ln]
    assert len(rows) == len(cands) - len(runC)


def test_the_zoo_runs_a_subset_of_its_cases_by_index():
    """``--cases 0-2,27``: those indices (each keeps its seed); a bad or out-of-range entry is
    refused with one line."""
    zoo = _zoo()
    assert zoo.case_indices("0-2,27", 29) == {0, 1, 2, 27}
    assert zoo.case_indices(" 5 ", 29) == {5}
    for bad, words in (("3-x", "not an index"), ("27-29", "outside the cases 0-28"), ("-1", "not an index")):
        with pytest.raises(SystemExit, match=words):
            zoo.case_indices(bad, 29)


def test_the_dynamic_family_is_scored_at_its_best_time_constant(monkeypatch):
    """The dynamic augmentation's τ is not identified at g = 0, so its score is taken over a grid
    of τ (a sup-score): on data with a lag of τ = 1 s blended into the ankle actuator (ten times
    the registry default) the largest score is at τ = 1 s, above the score at the default, its
    p-value is corrected for the grid's size, and the refit starts at that τ."""
    import dataclasses

    from scipy.stats import chi2

    from deccasadi.fit.identify import fit
    from deccasadi.loop import discover as D

    name = "aug_dynamic_ankle_actuator"
    trials, base = _trials(name, {"g_ankle_actuator": 0.3, "tau_ankle_actuator": 1.0}, seed=3)
    condsA = D._conditions(trials, 0.01, D.CYCLES_A)
    probA = D._problem(condsA, base, FIT, (), 8)
    bp = probA.params(fit(probA, "ipopt", starts=1, seed=0, workers=1)["params"])
    (sup,), _ = D.score_candidates(condsA, bp, FIT, [name], 8)
    assert sup["nuisance"] == {"tau_ankle_actuator": 1.0}
    # the same score from one full pass at τ = 1 s (the grid's passes compute the g column only)
    from deccasadi.fit.identifiability import output_sensitivity

    prob = D._problem(condsA, bp.replace(g_ankle_actuator=0.0, tau_ankle_actuator=1.0), FIT + ("g_ankle_actuator",),
                      (name,), 8)
    r, J = output_sensitivity(prob, {k: prob.base[k] for k in prob.fitted})
    assert sup["score"] == pytest.approx(D.lm_score(r, J, len(FIT), EFFECTS[name])["score"], rel=1e-6)
    n = len(EFFECTS[name].score_grid["tau_ankle_actuator"])  # the default 0.1 s is one of the grid's values
    assert sup["p_value"] == pytest.approx(min(1.0, n * chi2.sf(sup["score"], 1)), rel=1e-9)
    monkeypatch.setitem(EFFECTS, name, dataclasses.replace(EFFECTS[name], score_grid={}))
    (at_default,), _ = D.score_candidates(condsA, bp, FIT, [name], 8)
    assert at_default["nuisance"] == {}
    assert sup["score"] > at_default["score"], (sup["score"], at_default["score"])  # 331 against 251
    start = D.score_step_start({}, EFFECTS[name], sup["step"], sup["nuisance"])
    assert start["tau_ankle_actuator"] == 1.0 and start["g_ankle_actuator"] != 0.0


def test_noise_from_the_cycle_spread_with_and_without_the_models_own_change():
    """Noise-free data of the truth: the model makes the same cycle-to-cycle change (its
    transient from rest), so the noise with that change removed is nil, and without removing it
    it is the data's own spread — the periodogram of the cycles' deviations, computed here
    independently (what the zoo's cycle-spread resolution takes as the noise)."""
    from deccasadi.fit.identifiability import noise_spectra, output_sensitivity
    from deccasadi.loop import discover as D

    body = Body.winter()
    truth = ParameterSet.from_preset("subject2", body)
    trials = []
    for c in ("low", "high"):
        t, d, m = simulate_trial(truth, body, c, 8, 0.0, 0, period=4.0)
        trials.append(Trial(f"<{c}>", t, d, m))
    conds = D._conditions(trials, 0.01, None)
    prob = D._problem(conds, truth, FIT, (), 8)
    vals = {k: truth[k] for k in FIT}
    r, _ = output_sensitivity(prob, vals)
    with_model, _ = noise_spectra(prob, vals, r)
    data_only, src = noise_spectra(prob, vals, r, model_change=False)
    assert src == "cycles" and len(data_only) == 4
    samples = prob.transcription().obj.samples
    b = 0
    for c in conds:
        for key in ("LS", "TS"):
            y = np.asarray(c.cycles[key])[:, samples]
            dev = y - y.mean(0)
            dev = dev - dev.mean(1, keepdims=True)
            K, ns = dev.shape
            w = prob.weights[key] / (np.linalg.norm(c.measured[key][samples]) if prob.relative else 1.0)
            expect = w ** 2 * (np.abs(np.fft.fft(dev, axis=1)) ** 2 / ns).mean(0) / (K - 1)
            np.testing.assert_allclose(data_only[b], expect, rtol=1e-9)
            assert expect.sum() > 0 and with_model[b].sum() < 1e-12 * expect.sum()
            b += 1


@pytest.mark.parametrize("poor_base", [False, True])
def test_a_refit_stuck_above_the_floor_is_run_again_from_the_start_set(tmp_path, monkeypatch, poor_base):
    """A candidate's refit on A that lowers the BIC but stays above RETRY_FLOOR × the noise floor
    (here made so: its force-lag time constant cut to 40 % of what the refit found, base part
    kept — as a refit caught by the base fit's compensation for the missing effect ends, seed-3
    zoo case 0) is run again from the start set with the effect at its values. That restart is
    a real fit: it must reach the truth (τ_F within 10 %), be taken, and the refit without the
    held-out condition must start where it ended (not from afar again). With a base fit left off its optimum (poor_base:
    g_fs × 1.3 after fitting), the restart's base part alone beats the base fit, so its gain is
    not the effect's: it is not taken, and the first refit stands."""
    import json

    import deccasadi.fit.identify as I
    import deccasadi.loop.discover as D
    from deccasadi.fit.runner import read_journal

    monkeypatch.setenv("DECCASADI_INPROCESS", "1")  # the patched task runs in this process
    real_task, real_fit = D._refit_task, I.fit

    def stuck(shared, index, payload):
        rec = real_task(shared, index, payload)
        if tuple(shared["labels"][index]) == ("force_lag", "A") and rec.get("params"):
            rec["params"] = {**rec["params"], "tau_f": 0.4 * rec["params"]["tau_f"]}
        return rec

    def poor(*a, **k):
        res = real_fit(*a, **k)
        if poor_base and k.get("run_dir") and str(k["run_dir"]).endswith("base"):
            res["params"] = {**res["params"], "g_fs": 1.3 * res["params"]["g_fs"]}
        return res

    monkeypatch.setattr(D, "_refit_task", stuck)
    monkeypatch.setattr(I, "fit", poor)
    tau = 2.1 * EFFECTS["force_lag"].moderate["tau_f"]
    trials, base = _trials("force_lag", {"tau_f": tau}, seed=11)
    # without force lag's known equivalent (activation lag), which would be refitted beside it
    res = D.discover(trials, fitted=FIT, base=base, n_refit=1, augment=False, run_dir=tmp_path, workers=1,
                     final_refit=False, effects=NO_TWIN)
    c = next(c for c in res["candidates"] if c["effect"] == "force_lag")
    r = c["restart"]
    assert r["first_objective"] > D.RETRY_FLOOR * res["noise_floor"]  # why it ran
    restart = read_journal(tmp_path / "refits_force_lag_restart.jsonl")
    assert len(restart) == 1 and tuple(restart[0]["label"]) == ("force_lag", "A restart")
    s0 = restart[0]["start"]
    assert all(s0[k] == pytest.approx(base[k]) for k in FIT)  # from the start set, not the base fit
    if not poor_base:
        assert r["won"] and r["objective"] < r["first_objective"]
        assert r["objective_effect_null"] >= res["baseline"]["objective_fit"]
        assert abs(c["params"]["tau_f"] / tau - 1) < 0.1 and c["ssr_fit"] == pytest.approx(r["objective"])
        runC = read_journal(tmp_path / "refits_force_lag_C.jsonl")
        startC = next(x["start"] for x in runC if tuple(x["label"]) == ("force_lag", "A-C"))
        assert startC == restart[0]["params"]  # where the restart ended, not its far start again
        assert res["selected"] == "force_lag"
    else:
        assert r["objective_effect_null"] < res["baseline"]["objective_fit"]
        assert not r["won"] and "not the effect's" in r["reason"]
        assert c["ssr_fit"] == pytest.approx(r["first_objective"])
    from deccasadi.runs import discovery_report_sections

    text = "\n".join(body for _, body, _ in discovery_report_sections(res, [tmp_path / "a.png"] * 3))
    assert "restart" in text and ("not taken" in text) is (not r["won"]) and "taken" in text
    json.dumps(res["candidates"])  # the record stays JSON


def test_a_time_budget_stops_discovery_between_fits_and_resuming_goes_on(tmp_path, monkeypatch):
    """``max_time``: a budget spent by the base fit leaves the verdict undecided and names the
    refits not run (no effect claimed, none ruled out); resumed with a budget that runs out after
    the library refits, the effect is named from its fit on the fitting cycles and the final
    estimate is named as not run; resumed without a budget, the run finishes — and no fit done
    before is redone."""
    from deccasadi.fit.runner import read_journal
    from deccasadi.loop import discover as D

    tau = 1.9 * EFFECTS["force_lag"].moderate["tau_f"]
    trials, base = _trials("force_lag", {"tau_f": tau}, seed=31)
    kw = dict(fitted=FIT, base=base, n_refit=1, run_dir=tmp_path, workers=1, effects=NO_TWIN)
    with pytest.raises(D.InputError, match="max_time"):
        D.discover(trials, max_time=-1, **kw)
    with pytest.raises(D.InputError, match="starts must be a positive integer"):
        D.discover(trials, starts=0, **kw)
    # the base fit always runs, but from its first start only once the budget is spent
    three = D.discover(trials, max_time=1e-3, starts=3, **{**kw, "run_dir": tmp_path / "three"})
    assert len(read_journal(tmp_path / "three" / "base" / "starts.jsonl")) == 1
    assert three["budget"]["not_run"][0].startswith("2 of the base fit's 3 starts"), three["budget"]
    res = D.discover(trials, max_time=1e-3, **kw)
    assert res["selected"] is None and res["verdict"].startswith("undecided"), res["verdict"]
    assert res["budget"]["complete"] is False and "library candidates (force_lag)" in res["budget"]["not_run"][0]
    assert any("augmentations" in x for x in res["budget"]["not_run"]) and "time budget" in res["verdict"]
    assert res["candidates"] == [] and res["final"] is None
    n_base = len(read_journal(tmp_path / "base" / "starts.jsonl"))
    # a budget that runs out once the library round is done (the runner's own deadline is far)
    calls = []
    monkeypatch.setattr(D, "_past", lambda d: calls.append(d) is None and len(calls) > 1)
    res = D.discover(trials, max_time=1e6, resume=True, **kw)
    assert res["selected"] == "force_lag" and res["final"] is None, res["verdict"]
    assert res["budget"]["not_run"] == ["the final estimate of force_lag on every cycle (its values are the fit "
                                        "on the fitting cycles')"]
    a_fit = next(c for c in res["candidates"] if c["effect"] == "force_lag")
    assert res["params"]["tau_f"] == a_fit["params"]["tau_f"] and abs(a_fit["params"]["tau_f"] / tau - 1) < 0.1
    monkeypatch.undo()
    journals = {p.name: len(read_journal(p)) for p in tmp_path.glob("refits_*.jsonl")}
    res = D.discover(trials, resume=True, **kw)
    assert res["selected"] == "force_lag" and res["budget"] is None and res["final"]["params"]
    assert "time budget" not in res["verdict"] and abs(res["final"]["params"]["tau_f"] / tau - 1) < 0.1
    assert len(read_journal(tmp_path / "base" / "starts.jsonl")) == n_base
    assert {p: len(read_journal(tmp_path / p)) for p in journals} == journals


def test_trials_with_more_than_eight_cycles_are_split_whole_and_the_floor_counts_them():
    """Twelve cycles: every even-numbered cycle is fitted (2 … 12) and every odd one after the
    first held out (3 … 11) — before, cycles 9 to 12 were left out of the split — and the
    noise floor is the A average's own noise, N·σ²/6 relative to the signal power (the 4-and-3
    weights of eight cycles would give 1.5× that); force lag is still named."""
    import deccasadi.loop.discover as D

    assert D.cycle_split(8) == ((1, 3, 5, 7), (2, 4, 6)) and D.cycle_split(9) == ((1, 3, 5, 7), (2, 4, 6, 8))
    sigma, tau = 2e-4, 1.6 * EFFECTS["force_lag"].moderate["tau_f"]
    trials, base = _trials("force_lag", {"tau_f": tau}, seed=5, cycles=12, noise=sigma)
    res = D.discover(trials, fitted=FIT, base=base, n_refit=1, augment=False)
    assert res["criterion"]["fit_on_cycles"] == [2, 4, 6, 8, 10, 12] and res["criterion"]["heldout_cycles"] == [3, 5, 7, 9, 11]
    condsA = D._conditions(trials, 0.01, D.cycle_split(12)[0])
    expected = sum(len(c.measured[k]) * sigma**2 / 6 / float(np.sum(c.measured[k] ** 2)) for c in condsA for k in ("LS", "TS"))
    assert res["noise_floor"] == pytest.approx(expected, rel=0.2)
    assert res["selected"] == "force_lag", res["verdict"]
    assert abs(res["params"]["tau_f"] / tau - 1) < 0.1


def test_a_known_equivalent_of_the_best_candidate_is_refitted_even_when_it_scored_low(tmp_path):
    """Integral control at 1.6× its documented magnitude, one refit from the score ranking
    (``n_refit=1``): whichever of the pair ranks first, its known equivalent is refitted too
    (on a sine-sum tilt integral control scored 18th and torque feedback was claimed at G_tf
    0.98 with no word of it), both are judged on the same held-out tests, and the truth is
    named."""
    from deccasadi.loop.discover import discover

    ki = 1.6 * EFFECTS["integral_control"].moderate["ki_a"]
    trials, base = _trials("integral_control", {"ki_a": ki}, seed=5)
    res = discover(trials, fitted=FIT, base=base, n_refit=1, augment=False, run_dir=tmp_path, workers=1,
                   effects=("torque_feedback", "integral_control", "force_lag"))
    refit = {c["effect"]: c for c in res["candidates"] if "delta_bic" in c}
    assert {"torque_feedback", "integral_control"} <= set(refit), res["candidates"]
    first = [d["effect"] for d in res["ranking"] if d["library"]][0]
    other = ({"torque_feedback", "integral_control"} - {first}).pop()
    assert first in refit and refit[other]["refit_because"] == f"a known equivalent of {first}"
    assert "refit_because" not in refit[first]
    assert res["selected"] == "integral_control", res["verdict"]
    assert abs(res["params"]["ki_a"] / ki - 1) < 0.1
    if res["demoted"]:  # torque feedback chosen first at G_tf = 1, the limit where it is integral action
        assert res["demoted"]["effect"] == "torque_feedback" and res["demoted"]["on_bound"] == ["g_tf"]
        assert any(set(q["effects"]) == {"torque_feedback", "integral_control"} for q in res["equivalences"])
        assert "known equivalent integral_control" in res["verdict"]
        # both final estimates ran, each in its own journals; the reported one is integral control's
        assert (tmp_path / "final_0.jsonl").exists() and (tmp_path / "final_integral_control_0.jsonl").exists()
    assert res["final"]["effect"] == "integral_control" and res["final"]["converged"]
    lo, hi = res["final"]["intervals"]["ki_a"]
    assert lo < ki < hi


def test_the_sine_sum_design_has_its_lines_peak_and_rates():
    """``discovery_inputs``' non-BalRoom design: six tilt lines on the period's grid, the
    condition's peak tilt, the push in "med" only, and tilt rates that are the tilt's derivative
    (checked against a finite difference: a stimulus simulated without them was once possible)."""
    from deccasadi.model.stimuli import FS_PEAK

    zoo = _zoo()
    for cond in ("low", "med", "high"):
        st = zoo.sine_sum_stimulus(cond, 20.0, 107)
        fs = st.channels["FS"]
        assert np.max(np.abs(fs)) == pytest.approx(FS_PEAK[cond], rel=1e-3)
        X = np.abs(np.fft.rfft(fs)) / len(fs)
        assert set(np.nonzero(X > 1e-6 * X.max())[0]) == {1, 3, 6, 11, 18, 30}
        d = (np.roll(fs, -1) - np.roll(fs, 1)) / (2 * st.dt)
        assert np.max(np.abs(st.channels["FS_dot"] - d)) < 2e-3 * np.max(np.abs(d))
        assert ("F_h" in st.channels) is (cond == "med")


@pytest.mark.parametrize("per_cycle", [False, True])
def test_the_heldout_condition_spread_agrees_with_a_forward_simulation_linearization(per_cycle):
    """``_estimate_spread`` (exact sensitivities of the transcription, the sandwich covariance of
    a fit on one condition, the gradient of the other condition's error) against the same
    quantity built independently: central differences of the forward simulation's error vectors
    and errors, a diagonal noise (σ²_rel/rows per row, the rows of each signal counted from the
    error vector), Cov = (JᵀJ)⁻¹ JᵀVJ (JᵀJ)⁻¹. Both on every model step (``fit_every=1``); and
    four times the noise gives twice the spread."""
    import deccasadi.loop.discover as D
    from deccasadi.fit.identify import IdentificationProblem

    trials, base = _trials("force_lag", {"tau_f": 0.1}, seed=3)
    cA, cB = D.cycle_split(8)
    condsA, condsB = D._conditions(trials, 0.01, cA), D._conditions(trials, 0.01, cB)
    condsAll = D._conditions(trials, 0.01, tuple(range(1, 8)))
    params = {k: base[k] * f for k, f in zip(FIT, (1.1, 0.9, 1.2, 1.05))}  # off the truth: a misfit too
    mk = lambda conds: IdentificationProblem(conds, base=base, fitted=FIT, cycles=8, fit_every=1,  # noqa: E731
                                             per_cycle=per_cycle)
    fit, pred = mk(condsA[:1]), mk(condsAll[1:])
    s2 = D._white_noise(condsA) if per_cycle else D._relative_noise(condsA, condsB)
    sd = D._estimate_spread(fit, params, pred, s2)

    def fd(f, at):  # central differences of f at the point ``at``, a column per parameter
        cols = []
        for k in at:
            h = 1e-5 * abs(at[k])
            cols.append((f({**at, k: at[k] + h}) - f({**at, k: at[k] - h})) / (2 * h))
        return np.array(cols).T

    J = fd(fit.residuals, params)
    g = fd(lambda p: np.array([np.sum(pred.residuals(p) ** 2)]), params)[0]
    c, n = condsA[0], len(fit.residuals(params)) // 2  # one condition: LS rows, then TS rows
    v = np.concatenate([np.full(n, s2[(c.name, k)] / n) for k in ("LS", "TS")])
    Ainv = np.linalg.inv(J.T @ J)
    cov = Ainv @ (J.T * v) @ J @ Ainv
    assert sd == pytest.approx(float(np.sqrt(g @ cov @ g)), rel=1e-3)
    assert sd > 0
    assert D._estimate_spread(fit, params, pred, {k: 4 * x for k, x in s2.items()}) == pytest.approx(2 * sd, rel=1e-9)
    # two models fitted to the same data see one noise: the spread of their errors' difference is
    # Var((w₁ − w₂)ᵀ ε), w = J (JᵀJ)⁻¹ g each — here the base above and force lag (its τ_F a fifth column)
    from deccasadi.model.dec import ModelSpec

    mk2 = lambda conds: IdentificationProblem(conds, base=base, fitted=FIT + ("tau_f",), cycles=8,  # noqa: E731
                                              fit_every=1, per_cycle=per_cycle, spec=ModelSpec(effects=("force_lag",)))
    fit2, pred2 = mk2(condsA[:1]), mk2(condsAll[1:])
    p2 = {**params, "tau_f": 0.08}
    sd_diff = D._estimate_spread(fit2, p2, pred2, s2, other=D._spread_rows(fit, params, pred, s2))
    J2 = fd(fit2.residuals, p2)
    g2 = fd(lambda p: np.array([np.sum(pred2.residuals(p) ** 2)]), p2)[0]
    w = J @ Ainv @ g - J2 @ np.linalg.inv(J2.T @ J2) @ g2
    assert sd_diff == pytest.approx(float(np.sqrt(np.sum(v * w ** 2))), rel=1e-3)
    sd2 = D._estimate_spread(fit2, p2, pred2, s2)
    assert sd_diff < np.hypot(sd, sd2)  # positively correlated here: less than the two added


def test_a_heldout_condition_that_cannot_tell_leaves_the_choice_to_the_fitted_conditions(tmp_path, monkeypatch):
    """The held-out condition refutes a candidate only where its error differs from the base's by
    more than twice its sampling spread (computed only where it would refuse). Force lag is named
    (activation lag, refitted beside it, explains 17 %). Resumed from the same journals with every
    held-out condition gain made −50 %: refused while the spread is its own (the difference is far
    outside it); named again — "cannot tell" in the verdict and the report's table — when the spread
    is made wider than the difference; and when activation lag's gain is made +50 % instead, the
    candidate the condition confirmed is preferred to the one it could not tell about."""
    import deccasadi.loop.discover as D
    from deccasadi.runs import discovery_report_sections

    trials, base = _trials("force_lag", {"tau_f": 1.5 * EFFECTS["force_lag"].moderate["tau_f"]}, seed=17)
    kw = dict(fitted=FIT, base=base, n_refit=2, augment=False, final_refit=False, run_dir=tmp_path, workers=1)
    res = D.discover(trials, **kw)
    assert res["selected"] == "force_lag", res["verdict"]
    by = {c["effect"]: c for c in res["candidates"]}
    assert set(by) == {"force_lag", "activation_lag"} and by["activation_lag"]["explained_fraction"] < 0.5
    assert by["force_lag"]["heldout_condition_informative"] is None and "cannot tell" not in res["verdict"]  # confirmed
    fl_C = by["force_lag"]["ssr_heldout_condition"]
    monkeypatch.setattr(D, "heldout_gain", lambda before, after: -0.5)
    refused = D.discover(trials, **kw, resume=True)
    c = next(c for c in refused["candidates"] if c["effect"] == "force_lag")
    assert refused["selected"] is None and not c["passes"]
    assert c["heldout_condition_informative"] is True and c["heldout_condition_spread"] > 0
    monkeypatch.setattr(D, "_estimate_spread", lambda *a, **k: 1e3)
    loose = D.discover(trials, **kw, resume=True)
    c = next(c for c in loose["candidates"] if c["effect"] == "force_lag")
    assert c["heldout_condition_informative"] is False and c["passes"] and c["heldout_condition_gain"] == -0.5
    assert loose["selected"] == "force_lag" and "cannot tell" in loose["verdict"], loose["verdict"]
    text = "\n".join(body for _, body, _ in discovery_report_sections(loose, [tmp_path / "a.png"] * 3))
    assert "cannot tell" in text
    monkeypatch.setattr(D, "heldout_gain", lambda before, after: -0.5 if after == fl_C else 0.5)
    firm = D.discover(trials, **kw, resume=True)
    by = {c["effect"]: c for c in firm["candidates"]}
    assert by["force_lag"]["passes"] and by["force_lag"]["heldout_condition_informative"] is False
    assert by["activation_lag"]["passes"] and by["activation_lag"]["heldout_condition_informative"] is None
    assert firm["best_candidate"] == "activation_lag" and firm["selected"] is None, firm["verdict"]


def test_the_library_effect_an_augmentation_resembles_is_refitted_from_its_fit(tmp_path, monkeypatch):
    """Where the score tests at the base fit rank no library effect (made so here: every library
    p at the base fit set to 1, as torque feedback's was on round 6's case 1, whose base fit had
    not found the limit cycle's phase), an augmentation passes; the library effect its correction
    resembles (torque feedback, > 0.8) is then refitted from the augmentation's fit — without the
    held-out condition first, then on every fitting condition — with its known equivalent
    (integral control), and judged by the same tests. One of them must be named, the other
    refitted beside it; torque feedback, the truth, must pass; the augmentation is then not
    reported. Unpatched, the library round names the effect and no seeded refit runs."""
    import deccasadi.loop.discover as D

    real = D.score_candidates

    def ranked_low(condsA, base, fitted, cands, *a, **k):
        ranking, r = real(condsA, base, fitted, cands, *a, **k)
        if len(cands) > 2:  # the score tests at the base fit (the seeded refit scores two effects)
            for d in ranking:
                if d["library"]:
                    d["p_value"] = 1.0
        return ranking, r

    truth = dict(EFFECTS["torque_feedback"].moderate)
    trials, base = _trials("torque_feedback", truth, seed=17)
    kw = dict(fitted=FIT, base=base, n_refit=1, augment=True, workers=1)
    monkeypatch.setattr(D, "score_candidates", ranked_low)
    res = D.discover(trials, run_dir=tmp_path / "low", **kw)
    by = {c["effect"]: c for c in res["candidates"]}
    assert {"torque_feedback", "integral_control"} <= set(by), list(by)
    assert "resembles it" in by["torque_feedback"]["refit_because"]
    assert "known equivalent of torque_feedback" in by["integral_control"]["refit_because"]
    assert any(c["augmentation"] and c["passes"] for c in res["candidates"])
    assert by["torque_feedback"]["passes"], by["torque_feedback"]
    assert res["selected"] in ("torque_feedback", "integral_control") and res["augmentation"] is None, res["verdict"]
    assert "refitted" in res["verdict"] and "resembles" in res["verdict"]
    # the refit found the truth's basin: its error on A no higher than the truth's own (a forward
    # simulation at the truth), and the reported intervals contain the truth (these short cycles
    # resolve G_tf and τ_tf only to about ±50 %: their ratio, integral action, is what they fix)
    cA, _ = D.cycle_split(8)
    condsA = D._conditions(trials, 0.01, cA)
    e = EFFECTS["torque_feedback"]
    probA = D._problem(condsA, base.replace(**e.null()), FIT + e.param_names, (e.name,), 8)
    at_truth = {**{k: ParameterSet.from_preset("subject2", Body.winter())[k] for k in FIT}, **truth}
    assert by["torque_feedback"]["ssr_fit"] <= 1.02 * D._ssr_against(probA, at_truth, condsA)[0]
    if res["selected"] == "torque_feedback":
        for pn, v in truth.items():
            lo, hi = res["final"]["intervals"][pn]
            assert lo <= v <= hi, (pn, lo, v, hi)
    assert (tmp_path / "low" / "refits_seeded_torque_feedback_seed.jsonl").exists()
    from deccasadi.runs import discovery_report_sections
    text = "\n".join(body for _, body, _ in discovery_report_sections(res, [tmp_path / "a.png"] * 3))
    assert "Why torque_feedback was refitted: the augmentation at" in text
    assert "resemblance_refits" in res["timing_s"]
    monkeypatch.setattr(D, "score_candidates", real)
    plain = D.discover(trials, run_dir=tmp_path / "plain", **kw)
    assert plain["selected"] in ("torque_feedback", "integral_control"), plain["verdict"]
    assert not any("refit_because" in c and "resembles" in c["refit_because"] for c in plain["candidates"])
    assert not list((tmp_path / "plain").glob("refits_seeded_*"))
