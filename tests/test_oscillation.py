"""The Hopf-onset diagnosis of a self-sustained oscillation (loop/oscillation.py), checked
against the nonlinear time simulation it describes."""
import numpy as np
import pytest

from deccasadi.data.io import Trial
from deccasadi.loop import oscillation as osc
from deccasadi.loop.residuals import cycle_variation
from deccasadi.model.body import Body
from deccasadi.model.dec import ModelSpec
from deccasadi.model.effects import LIBRARY
from deccasadi.model.linear import LinearizedLoop, statistical_gains
from deccasadi.model.parameters import ParameterSet
from deccasadi.model.stimuli import condition
from deccasadi.sim.simulator import Simulator
from deccasadi.sim.synthetic import simulate_trial

LAG = {"tau_act_a": 0.017, "tau_act_h": 0.017}


def _trial(effect_values, noise=2e-4, noise_corr_time=0.0):
    truth = ParameterSet.from_preset("subject6")  # its hip loop sits near its stability limit
    eff = ("activation_lag",) if effect_values else ()
    t, d, m = simulate_trial(truth, Body.winter(), "med", 8, noise, 1, eff, effect_values, period=4.0,
                             noise_corr_time=noise_corr_time)
    return truth, Trial("<osc>", t, d, m)


@pytest.fixture(scope="module")
def oscillating():
    return _trial(LAG)


def test_a_limit_cycle_sits_on_the_unit_circle_of_its_describing_function_loop(oscillating):
    """Harmonic balance, two transcriptions: the time simulation of a truth whose activation lag
    tips it into a limit cycle, and the quasi-linear loop at that truth with each dead zone at its
    describing gain over the simulated oscillation — whose least-stable mode must then sit on the
    unit circle (|λ| within 1 %) at the oscillation's frequency (within 10 %; the data's peak from
    a plain periodogram of the trunk's cycle deviations)."""
    truth, tr = oscillating
    ps = truth.replace(**LAG)
    spec = ModelSpec(effects=("activation_lag",))
    st = condition("med", dt=0.01, period=4.0)
    r = Simulator(spec).run(ps, st, 8, signals=True)
    gains = statistical_gains(r, ps, spec, window=slice(st.n, None))
    rho, hz = osc.least_stable_mode(LinearizedLoop(spec), ps, gains, oscillatory=True)
    x = tr.cycle_matrix("TS")[1:]
    P = np.sum(np.abs(np.fft.rfft(x - x.mean(axis=0), axis=1)) ** 2, axis=0)
    f_peak = np.fft.rfftfreq(tr.samples_per_cycle, tr.dt)[np.argmax(P)]
    assert abs(rho - 1) < 0.01 and abs(hz / f_peak - 1) < 0.1, (rho, hz, f_peak)
    # without the lag the same loop is stable
    rho0, _ = osc.least_stable_mode(LinearizedLoop(ModelSpec()), truth, gains, oscillatory=True)
    assert rho0 < 0.995


def test_the_diagnosis_names_the_effect_that_makes_the_oscillation(oscillating):
    """At the truth's base (the lag taken out): activation lag makes the loop oscillate near the
    data's line, from a lag below the truth's (an onset is a lower bound); the onset is a real
    change of stability (just below it stable, at it not); integral control destabilises it at
    another frequency (a slow mode), and effects without dynamics in the loop never do."""
    truth, tr = oscillating
    per = cycle_variation([tr])
    assert per["periodic"] is False
    d = osc.diagnose([tr], [tr.fit_condition(0.01, 1)], truth, list(LIBRARY), per)
    assert d is not None and d["peak"]["share"] > 0.5 and abs(d["peak"]["hz"] - per["peak_hz"]) <= d["peak"]["bin_hz"]
    assert "activation_lag" in d["consistent"] and "integral_control" not in d["consistent"]
    joint = next(o for o in d["onsets"] if o["effect"] == "activation_lag" and len(o["moving"]) == 2)
    assert joint["consistent"] and 0 < joint["values"]["tau_act_h"] < LAG["tau_act_h"]
    lin = LinearizedLoop(ModelSpec(effects=("activation_lag",)))
    below = truth.replace(**{k: 0.97 * v for k, v in joint["values"].items()})
    at = truth.replace(**{k: 1.001 * v for k, v in joint["values"].items()})
    assert osc.least_stable_mode(lin, below, d["gains"])[0] < 1 <= osc.least_stable_mode(lin, at, d["gains"])[0]
    ki = [o for o in d["onsets"] if o["effect"] == "integral_control"]
    assert ki and all(not o["consistent"] for o in ki)
    for name in ("force_lag", "ankle_stiffness_cubic"):
        assert all(o["scale"] is None for o in d["onsets"] if o["effect"] == name)
    text = osc.sentence(d)
    assert "activation_lag" in text and "lower bound" in text


def test_an_effect_the_fitted_model_has_is_part_of_its_base_loop_not_grown(oscillating):
    """A fit with ``--effect activation_lag`` diagnosed at the truth: the lag is in the base's
    loop (its least-stable mode on the unit circle at the line: the base makes the oscillation)
    and not among the candidates grown; without ``base_effects`` the same values are ignored by
    a loop without the lag (stable)."""
    truth, tr = oscillating
    per = cycle_variation([tr])
    conds = [tr.fit_condition(0.01, 1)]
    with_lag = osc.diagnose([tr], conds, truth.replace(**LAG), list(LIBRARY), per, base_effects=("activation_lag",))
    assert with_lag["base_mode"]["resonant"] and abs(with_lag["base_mode"]["rho"] - 1) < 0.01, with_lag["base_mode"]
    assert all(o["effect"] != "activation_lag" for o in with_lag["onsets"])
    without = osc.diagnose([tr], conds, truth.replace(**LAG), list(LIBRARY), per)
    assert without["base_mode"]["rho"] < 0.995 and "activation_lag" in without["consistent"]


def test_no_diagnosis_for_periodic_cycles_or_broadband_change():
    """Periodic cycles: no diagnosis. Cycles that change without a line (a measurement noise
    correlated over 50 ms, flagged as not periodic by the cycle variation): none either."""
    truth, tr = _trial(None)
    per = cycle_variation([tr])
    assert per["periodic"] and osc.diagnose([tr], [tr.fit_condition(0.01, 1)], truth, list(LIBRARY), per) is None
    truth, tr = _trial(None, noise=3e-4, noise_corr_time=0.05)
    per = cycle_variation([tr])
    assert per["periodic"] is False, per
    assert osc.oscillation_peak([tr])["share"] < osc.PEAK_SHARE
    assert osc.diagnose([tr], [tr.fit_condition(0.01, 1)], truth, list(LIBRARY), per) is None


def test_a_line_that_dies_out_is_a_transient_not_an_oscillation():
    """A 2.7-Hz sinusoid added to periodic sway (10x the noise SD): kept up, the line lasts
    (later cycles' deviation power ≈ the earlier ones'); decaying with a 3-s time constant it is a
    transient — the cycles are flagged as not periodic, but there is no oscillation to diagnose."""
    truth, tr = _trial(None)
    out = {}
    for tau in (None, 3.0):
        data = dict(tr.data)
        env = 1.0 if tau is None else np.exp(-(tr.t - tr.period) / tau)
        data["TS"] = data["TS"] + 10 * 2e-4 * env * np.sin(2 * np.pi * 2.7 * tr.t)
        t2 = Trial(tr.path, tr.t, data, tr.meta)
        per = cycle_variation([t2])
        pk = osc.oscillation_peak([t2])
        assert per["periodic"] is False and pk["share"] > osc.PEAK_SHARE and abs(pk["hz"] - 2.7) < 0.1, (per, pk)
        out[tau] = (pk["sustained"], osc.diagnose([t2], [t2.fit_condition(0.01, 1)], truth, ["activation_lag"], per))
    assert 0.7 < out[None][0] < 1.4 and out[None][1] is not None
    assert out[3.0][0] < 0.05 and out[3.0][1] is None


@pytest.mark.parametrize("floor_high, from_start_set", [(False, False), (True, False), (False, True)])
def test_discovery_on_oscillating_sway_says_which_effect_could_make_it_and_names_the_lag(tmp_path, monkeypatch,
                                                                                         floor_high, from_start_set):
    """Through the CLI entry: data whose activation lag makes them oscillate; four base parameters
    fitted (from the thesis' start values). The result carries the diagnosis, the verdict says it
    and the report has its section. And the lag is named: a cycle average cannot follow a limit
    cycle's phase, so no refit on it could prefer the truth (the zoo's two misses; on the previous
    code nothing was named here); fitted cycle by cycle, with the effects that make the fitted
    base oscillate near the line refitted from just past their onset, both time constants are
    recovered (docs/model.md, "Fitting the cycles themselves"). ``floor_high``: the white-noise
    floor of one cycle made 1000× too high — above the base fit's error, as a limit cycle's sharp
    turns can raise it (zoo seed 4, case 0: the lag passed every held-out test and "explained
    0 %"): the floor is then bounded by the lowest fitted error, and the lag is still named.
    ``from_start_set``: the diagnosis at the fitted base finds nothing consistent (as where the
    base fit makes the line by itself, zoo case 20), so the lag is refitted from the start set;
    its refit without the held-out condition then starts where its refit on A ended, not from
    the start set again (zoo case 20: that second far start ended 30 000× above the first)."""
    import json

    from deccasadi.data.io import write_trial
    from deccasadi.loop import discover as disc
    from deccasadi.runs import run_discover

    if floor_high:
        white = disc._white_noise
        monkeypatch.setattr(disc, "_white_noise", lambda conds: {k: 1e3 * v for k, v in white(conds).items()})

    if from_start_set:
        real, calls = osc.diagnose, []

        def at_fit_nothing(*a, **k):  # the first diagnosis is the fitted base's
            d = real(*a, **k)
            calls.append(d)
            return {**d, "consistent": []} if d is not None and len(calls) == 1 else d
        monkeypatch.setattr(osc, "diagnose", at_fit_nothing)

    fit = ("g_fs", "g_ls", "g_ga", "td_a")
    body = Body.winter()
    truth = ParameterSet.from_preset("subject6", body)
    paths = []
    for i, c in enumerate(("low", "high")):
        t, d, m = simulate_trial(truth, body, c, 8, 2e-4, 5 + i, ("activation_lag",), LAG, period=4.0)
        paths.append(write_trial(tmp_path / f"{c}.csv", t, d, m))
    base = truth.replace(**{k: ParameterSet.from_preset("start")[k] for k in fit})
    run_discover(paths, tmp_path / "run", fitted=fit, base=base, n_refit=1, augment=False, progress=False)
    res = json.loads((tmp_path / "run" / "result.json").read_text())
    assert res["periodicity"]["periodic"] is False
    d = res["oscillation"]
    assert d is not None and ("activation_lag" in d["consistent"]) != from_start_set, res["verdict"]
    assert "lower bound" in res["verdict"]
    assert "Self-sustained oscillation" in (tmp_path / "run" / "report.md").read_text()
    assert res["criterion"]["compared"] == "each cycle" and "compared each cycle" in res["verdict"]
    # cycle by cycle the base fit starts from the start set and from each end of the averages' fit (which
    # starts from the start set's own values and the random start); the lower error on A is the base
    # (its error there the baseline's)
    bs = res["baseline"]["starts"]
    assert [b["start"] for b in bs] == ["the start set", "the averages' fit from the start set's own values",
                                        "the averages' fit from a start of the start set"]
    avg = {r["index"]: r for r in map(json.loads, (tmp_path / "run" / "base_averages" / "starts.jsonl").read_text().splitlines())}
    assert avg[0]["start"] == {k: pytest.approx(base[k]) for k in fit}
    [won] = [b for b in bs if b["chosen"]]
    assert won["objective"] == min(b["objective"] for b in bs)
    assert res["baseline"]["objective_fit"] == pytest.approx(won["objective"], rel=1e-6)
    if floor_high:  # the case meant: a floor above the base fit's error
        assert res["noise_floor"] > res["baseline"]["objective_fit"]
    assert res["selected"] == "activation_lag", res["verdict"]
    # refitted because it makes the fitted base oscillate at the line (its score at the null sees no limit
    # cycle), from just past its onset there
    rf = d["refits"]["activation_lag"]
    assert rf["base"] == ("the start set" if from_start_set else "the fitted base") and rf["start"]["tau_act_h"] > 0
    if from_start_set:  # the refit without the held-out condition began at the end of the refit on A
        journal = {f.name: [json.loads(x) for x in f.read_text().splitlines()] for f in (tmp_path / "run").glob("refits_*.jsonl")}
        on_a = next(r for r in journal["refits_activation_lag.jsonl"] if r["label"] == ["activation_lag", "A"])
        [without_c] = journal["refits_activation_lag_C.jsonl"]
        assert without_c["start"] == on_a["params"]
    est = res["final"]["params"]
    for k, v in LAG.items():
        assert abs(est[k] / v - 1) < 0.02, (k, est[k])
        lo, hi = res["final"]["intervals"][k]
        assert lo < v < hi, (k, lo, hi)
    assert 0.0 <= res["confidence"] <= 1.0
    chosen = next(c for c in res["candidates"] if c["effect"] == "activation_lag")
    assert chosen["heldout_gain"] > 0.5 and chosen["heldout_condition_gain"] > 0.5


def test_damping_ratio_of_a_sampled_mode_and_the_resonant_base_flag(oscillating, monkeypatch):
    """ζ from a discrete eigenvalue against the continuous mode it samples (exp(s·dt) with
    s = ω_n(−ζ ± i√(1−ζ²))); and the wiring of the flag: a base whose least-stable mode sits at
    the line with little damping is said to be biased by it, and an onset at the null (the base
    unstable already) is consistent with nothing."""
    dt = 0.01
    for zeta, fn in ((0.05, 3.0), (0.3, 0.7), (-0.02, 2.0)):
        s = 2 * np.pi * fn * (-zeta + 1j * np.sqrt(1 - zeta ** 2))
        lam = np.exp(s * dt)
        assert abs(osc.damping_ratio(abs(lam), np.angle(lam) / (2 * np.pi * dt), dt) - zeta) < 1e-9
    truth, tr = oscillating
    per = cycle_variation([tr])
    line = osc.oscillation_peak([tr])["hz"]
    # every loop, with or without the effect, unstable at the line: the base is biased, and the
    # onsets sit at the effect's null
    monkeypatch.setattr(osc, "least_stable_mode", lambda lin, p, g, oscillatory=False: (1.0005, line))
    d = osc.diagnose([tr], [tr.fit_condition(0.01, 1)], truth, ["activation_lag", "integral_control"], per)
    assert d["base_mode"]["resonant"] and d["base_mode"]["damping_ratio"] < 0
    assert d["onsets"] and all(o["scale"] == 0 for o in d["onsets"]) and d["consistent"] == []
    assert "biased" in osc.sentence(d) and "loop is unstable at the line" in osc.sentence(d)
