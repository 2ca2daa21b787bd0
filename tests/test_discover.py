"""Closing the loop: residual attribution, and discovery on data with an undeclared effect."""
import numpy as np
import pytest

from deccasadi.model.body import Body
from deccasadi.sim.synthetic import simulate_trial
from deccasadi.loop.discover import discover
from deccasadi.model.effects import EFFECTS
from deccasadi.data.io import Trial
from deccasadi.model.parameters import ParameterSet
from deccasadi.loop.residuals import attribute, cross_correlation, stimulus_lines, whiteness
from deccasadi.model.stimuli import condition

FIT = ("g_fs", "g_ls", "g_ga", "td_a")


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


def _trials(effect=None, values=None, seed=0):
    body = Body.winter()
    truth = ParameterSet.from_preset("subject2", body)
    out = []
    for i, c in enumerate(("low", "high")):
        eff = (effect,) if effect else ()
        t, d, m = simulate_trial(truth, body, c, 8, 2e-4, seed + i, eff, values or {}, period=4.0)
        out.append(Trial(f"<{c}>", t, d, m))
    # the fitted base parameters start from the thesis' start values, the rest are known
    base = truth.replace(**{k: ParameterSet.from_preset("start")[k] for k in FIT})
    return out, base


@pytest.mark.parametrize("effect", ["force_lag"])
def test_discovery_names_an_undeclared_effect(effect, tmp_path):
    trials, base = _trials(effect, EFFECTS[effect].moderate, seed=3)
    res = discover(trials, fitted=FIT, base=base, n_refit=2, run_dir=tmp_path, workers=2)
    assert res["selected"] == effect, res["verdict"]
    assert res["after"]["objective"] < 0.2 * res["baseline"]["objective"]
    assert res["ranking"][0]["effect"] in (effect, res["candidates"][0]["effect"])
    chosen = [c for c in res["candidates"] if c["effect"] == effect][0]
    (lo, hi), = chosen["intervals"].values()
    true_value = list(EFFECTS[effect].moderate.values())[0]
    assert abs(list(chosen["params"].values())[0] / true_value - 1) < 0.1
    assert lo < hi


def test_clean_data_selects_nothing(tmp_path):
    trials, base = _trials(seed=5)
    res = discover(trials, fitted=FIT, base=base, n_refit=2, run_dir=tmp_path, workers=2)
    assert res["selected"] is None
    assert res["residual"]["pooled"]["by_input"]["none"] > 0.5  # what is left is noise between the lines


def test_an_effect_outside_the_library_is_not_claimed(tmp_path):
    trials, base = _trials("torque_saturation", EFFECTS["torque_saturation"].moderate, seed=7)
    res = discover(trials, fitted=FIT, base=base, n_refit=2, run_dir=tmp_path, workers=2)
    assert res["selected"] is None, res["verdict"]
    assert res["best_candidate"] is None or res["confidence"] < 0.75


def test_run_discover_writes_the_run_directory(tmp_path):
    """The CLI path: trial files in, result.json with the documented keys and figures out."""
    import json

    from deccasadi.runs import run_discover
    from deccasadi.data.io import write_trial

    trials, base = _trials("force_lag", EFFECTS["force_lag"].moderate, seed=11)
    paths = [write_trial(tmp_path / f"{tr.condition}.csv", tr.t, tr.data, tr.meta) for tr in trials]
    run_discover(paths, tmp_path / "run", fitted=FIT, base=base, n_refit=1, effects=("force_lag", "tilt_scale"),
                 progress=False)
    res = json.loads((tmp_path / "run" / "result.json").read_text())
    for k in ("baseline", "residual", "ranking", "selected", "after", "params"):
        assert k in res
    assert {"objective", "vaf"} <= set(res["baseline"]) and {"objective", "vaf"} <= set(res["after"])
    assert {"by_input", "by_band"} <= set(res["residual"]["pooled"])
    assert all({"effect", "score"} <= set(r) for r in res["ranking"])
    assert (tmp_path / "run" / "residual_spectrum.png").exists() and (tmp_path / "run" / "fit_before_after.png").exists()
    assert res["selected"] == "force_lag"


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
