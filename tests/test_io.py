"""Trial files: every kind of bad input is refused with one line naming file, field and problem."""
import json
import pickle

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from deccasadi.errors import InputError
from deccasadi.data.io import read_trial, read_trials, write_trial
from deccasadi.model.parameters import ParameterSet, read_params_json


def _trial(tmp_path, name="t.csv", n_cycles=3, n=40, dt=0.1, cond="high", **over):
    t = np.arange(n_cycles * n) * dt
    d = {k: 0.01 * np.sin(2 * np.pi * t / (n * dt) + i) for i, k in enumerate(("FS", "VS", "Fh", "Fs", "LS", "TS"))}
    d.update(over)
    return write_trial(tmp_path / name, t, d, {"condition": cond, "period": n * dt})


def _expect(path, *words):
    with pytest.raises(InputError) as e:
        read_trial(path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg
    for w in words:
        assert w in msg, msg
    return msg


def test_round_trip(tmp_path):
    p = _trial(tmp_path)
    tr = read_trial(p)
    assert tr.condition == "high" and tr.period == pytest.approx(4.0) and tr.cycles == 3


@settings(max_examples=20, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(2, 5), st.integers(8, 60), st.sampled_from([0.001, 0.01, 0.025]),
       st.floats(-0.3, 0.3, allow_nan=False))
def test_round_trip_property(tmp_path, cycles, n, dt, amp):
    t = np.arange(cycles * n) * dt
    d = {k: amp * np.cos(2 * np.pi * t / (n * dt) + i) for i, k in enumerate(("FS", "VS", "Fh", "Fs", "LS", "TS"))}
    p = write_trial(tmp_path / f"rt_{cycles}_{n}.csv", t, d, {"condition": "low", "period": n * dt})
    tr = read_trial(p)
    assert tr.cycles == cycles and tr.samples_per_cycle == n
    for k in d:
        np.testing.assert_allclose(tr.data[k], d[k], rtol=1e-9, atol=1e-12)


def test_empty_file(tmp_path):
    p = tmp_path / "e.csv"
    p.write_text("")
    _expect(p, "empty")


def test_missing_and_misspelt_columns(tmp_path):
    p = _trial(tmp_path)
    txt = p.read_text().replace("t,FS,VS,Fh,Fs,LS,TS", "t,FS,VS,Fh,Fs,LS,Ts")
    p.write_text(txt)
    _expect(p, "'TS'", "misspelt")
    p.write_text(txt.replace("LS,Ts", "LS"))
    _expect(p, "missing column")
    # no hint when nothing spare is there: 'VS' is a column of its own, not a misspelt 'TS'
    with pytest.raises(InputError) as e:
        read_trial(p)
    assert "(found" not in str(e.value)
    # a spreadsheet's semicolons: the header is one column, and the message says why
    body = [ln if ln.startswith("#") else ln.replace(",", ";") for ln in txt.splitlines()]
    p.write_text("\n".join(body) + "\n")
    _expect(p, "separated by ';'", "trial files are comma-separated")


def test_nan_and_infinite_values(tmp_path):
    p = _trial(tmp_path, LS=np.r_[np.zeros(10), np.nan, np.zeros(109)])
    # the message names the line an editor shows: the one holding the nan
    line = 1 + next(i for i, ln in enumerate(p.read_text().splitlines()) if "nan" in ln.lower())
    _expect(p, "'LS'", f"line {line}:", "value is nan (not finite)")
    p = _trial(tmp_path, name="inf.csv", Fh=np.r_[np.zeros(5), np.inf, np.zeros(114)])
    _expect(p, "'Fh'", "value is inf (not finite)")


def test_non_monotonic_and_non_uniform_time(tmp_path):
    p = _trial(tmp_path)
    lines = p.read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.startswith("t,")) + 6
    a, b = lines[k].split(","), lines[k + 1].split(",")
    a[0], b[0] = b[0], a[0]
    lines[k], lines[k + 1] = ",".join(a), ",".join(b)
    p.write_text("\n".join(lines))
    # the first sample whose time is not after the previous one: file line k + 2 (1-based)
    _expect(p, "'t'", f"not increasing at line {k + 2} ", " s -> ")
    p2 = _trial(tmp_path, name="nu.csv")
    lines = p2.read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.startswith("t,")) + 6
    v = lines[k].split(",")
    v[0] = str(float(v[0]) + 0.03)
    lines[k] = ",".join(v)
    p2.write_text("\n".join(lines))
    _expect(p2, "not uniformly sampled", f"at line {k + 1},")


def test_a_dead_sway_channel_or_a_trial_without_perturbation_is_refused_for_a_fit(tmp_path):
    ok = _trial(tmp_path, name="ok.csv", cond="low")
    for name, over, words in (("d.csv", {"TS": np.zeros(120)}, ["'TS'", "constant", "no sway"]),
                              ("p.csv", {k: np.full(120, 0.01) for k in ("FS", "VS", "Fh", "Fs")}, ["no perturbation"])):
        p = _trial(tmp_path, name=name, **over)
        read_trial(p)  # the file itself is well formed
        with pytest.raises(InputError) as e:
            read_trials([ok, p])
        assert str(p) in str(e.value) and all(w in str(e.value) for w in words), str(e.value)
    # one stimulus channel moving is a perturbation (the others zero, as in a tilt-only trial)
    tr = read_trials([ok, _trial(tmp_path, name="t.csv", **{k: np.zeros(120) for k in ("VS", "Fh", "Fs")})])
    assert len(tr) == 2


def test_sampling_rate_must_divide_the_cycle(tmp_path):
    t = np.arange(100) * 0.03
    d = {k: np.zeros(100) for k in ("FS", "VS", "Fh", "Fs", "LS", "TS")}
    p = write_trial(tmp_path / "r.csv", t, d, {"condition": "low", "period": 1.0})
    _expect(p, "does not divide the period")


def test_degrees_in_a_radian_column(tmp_path):
    p = _trial(tmp_path, LS=2.0 * np.sin(np.arange(120)))
    _expect(p, "'LS'", "degrees")


def test_missing_header_fields(tmp_path):
    t = np.arange(80) * 0.1
    d = {k: np.zeros(80) for k in ("FS", "VS", "Fh", "Fs", "LS", "TS")}
    p = write_trial(tmp_path / "h.csv", t, d, {"period": 4.0})
    _expect(p, "'condition'")


def test_trials_of_different_lengths_or_repeated_conditions(tmp_path):
    a = _trial(tmp_path, "a.csv", n_cycles=3, cond="low")
    b = _trial(tmp_path, "b.csv", n_cycles=4, cond="med")
    with pytest.raises(InputError, match="a.csv: 12 s long, but .*b.csv is 16 s; .* same number of cycles"):
        read_trials([a, b])
    c = _trial(tmp_path, "c.csv", n_cycles=3, cond="low")
    with pytest.raises(InputError, match="given twice"):
        read_trials([a, c])


def test_unknown_parameter_and_out_of_bounds(tmp_path):
    p = tmp_path / "p.json"
    p.write_text(json.dumps({"g_fss": 1.0}))
    with pytest.raises(InputError, match="unknown parameter 'g_fss'.*did you mean 'g_fs'"):
        read_params_json(p)
    p.write_text(json.dumps({"w_f1": 1.5}))
    with pytest.raises(InputError, match="'w_f1' = 1.5 .* outside its bounds"):
        read_params_json(p)
    with pytest.raises(InputError, match="outside"):
        ParameterSet.from_preset("start", td_a=2.0)
    p.write_text(json.dumps({"kp_a": -5}))  # an m g h-scaled bound, checked with the body: the file still named
    with pytest.raises(InputError, match=f"^{p}: parameter 'kp_a' = -5 .* outside its bounds"):
        ParameterSet.from_file(p)


def test_a_fit_frf_result_is_not_read_as_one_parameter_set(tmp_path):
    p = tmp_path / "result.json"
    p.write_text(json.dumps({"people": [{"params": {"kp_a": 900.0}}], "group": {"closed": {"params": {}}},
                             "summary": {}}))
    with pytest.raises(InputError, match=r"^.*result.json: a fit-frf result holds one parameter set per person"):
        read_params_json(p)


def test_malformed_json(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text('{"w_f1": 0.9,, }')
    with pytest.raises(InputError, match="malformed JSON at line 1"):
        read_params_json(p)


def test_output_directory_that_cannot_be_written(tmp_path):
    from deccasadi.data.io import ensure_writable_dir

    f = tmp_path / "a_file"
    f.write_text("x")
    with pytest.raises(InputError, match="cannot be written"):
        ensure_writable_dir(f / "sub")


def test_loading_never_executes_content(tmp_path):
    """A pickle bomb renamed to .json/.csv is refused as text, never unpickled."""

    class Bomb:
        def __reduce__(self):
            return (open, (str(tmp_path / "PWNED"), "w"))

    payload = pickle.dumps(Bomb())
    for name in ("bomb.json", "bomb.csv"):
        p = tmp_path / name
        p.write_bytes(payload)
        with pytest.raises(InputError):
            read_params_json(p) if name.endswith(".json") else read_trial(p)
    # an expression that eval() would run is just an unknown value
    p = tmp_path / "evil.json"
    p.write_text(json.dumps({"w_f1": "__import__('os').system('touch PWNED')"}))
    with pytest.raises(InputError, match="must be a number"):
        read_params_json(p)
    assert not (tmp_path / "PWNED").exists()


@pytest.mark.parametrize("body,words", [
    ({"height": -1}, "height = -1.0 outside the plausible range"),
    ({"height": 1.8, "mass": 900}, "mass = 900.0 outside the plausible range"),
    ({"height": 1.8, "mass": 70, "l_l": -1}, "l_l must be a positive finite number"),
    ({"hieght": 1.8}, "unknown body field 'hieght'"),
    ({"height": "tall"}, "body fields must be numbers"),
])
def test_a_bad_body_file_is_one_line_naming_the_file(tmp_path, body, words):
    from deccasadi.model.body import Body

    p = tmp_path / "body.json"
    p.write_text(json.dumps(body))
    with pytest.raises(InputError, match=f"^{p}: ") as e:
        Body.from_file(p)
    assert words in str(e.value)


def test_bad_problem_and_discovery_arguments_are_one_line(tmp_path):
    """The Python API refuses as the CLI does: weights on a signal that is not measured or
    negative; discovery without trials; discovery given files reads them (a short trial is
    then named, not an AttributeError on a string)."""
    from deccasadi.fit.identify import IdentificationProblem
    from deccasadi.loop.discover import discover

    p = _trial(tmp_path)
    with pytest.raises(InputError, match="weights: 'XX' is not a measured signal"):
        IdentificationProblem.from_trials([p], weights={"XX": 1.0})
    with pytest.raises(InputError, match="weights: LS = -1 must be a finite number >= 0"):
        IdentificationProblem.from_trials([p], weights={"LS": -1})
    with pytest.raises(InputError, match="discover: no trials given"):
        discover([])
    with pytest.raises(InputError, match=f"^{p}: discovery needs at least 8 cycles"):
        discover([str(p)])


def test_fitted_names_are_checked_not_guessed(tmp_path):
    """An empty list is refused (it used to mean the default 22), a repeated name too (it made
    two decision variables of one parameter), one name given as a string is that name (it was
    split into letters), a wrong case gets the right name suggested, and an effect parameter
    whose effect is off is named before any fit starts."""
    from deccasadi.fit.identify import IdentificationProblem

    p = _trial(tmp_path)
    with pytest.raises(InputError, match="^problem: fitted is empty"):
        IdentificationProblem.from_trials([p], fitted=[])
    with pytest.raises(InputError, match="^problem: fitted names 'g_ih' twice"):
        IdentificationProblem.from_trials([p], fitted=["g_ih", "t_ih", "g_ih"])
    assert IdentificationProblem.from_trials([p], fitted="g_ih").fitted == ("g_ih",)
    with pytest.raises(InputError, match="unknown parameter 'G_IH' \\(did you mean 'g_ih'\\?\\)"):
        IdentificationProblem.from_trials([p], fitted=["G_IH"])
    with pytest.raises(InputError, match="'tau_f' belongs to the effect 'force_lag'"):
        IdentificationProblem.from_trials([p], fitted=["tau_f"])
    with pytest.raises(InputError, match="fitted holds 3"):
        IdentificationProblem.from_trials([p], fitted=[3])


def test_header_fields_that_contradict_the_data_are_refused(tmp_path):
    """``dt`` and ``cycles`` are said twice, by the header and by the data; a file whose two
    disagree is refused naming the field (was: the header silently ignored)."""
    from deccasadi.data.io import read_trial

    t = np.arange(400) * 0.01
    d = {c: np.zeros(400) for c in ("FS", "VS", "Fh", "Fs", "LS", "TS")}
    ok = write_trial(tmp_path / "ok.csv", t, d, {"condition": "low", "period": 1.0, "dt": 0.01, "cycles": 4})
    assert read_trial(ok).cycles == 4
    for meta, words in (({"dt": 0.02}, "header field 'dt' is 0.02 but the data have 0.01 s"),
                        ({"cycles": 8}, "header field 'cycles' is 8 but the data have 4"),
                        ({"cycles": "many"}, "header field 'cycles' must be a number")):
        p = write_trial(tmp_path / "bad.csv", t, d, {"condition": "low", "period": 1.0, **meta})
        with pytest.raises(InputError, match=f"^{p}: {words}"):
            read_trial(p)


def test_a_segment_not_measured_is_fitted_with_its_weight_zero(tmp_path):
    """A user who measured only the legs fills TS with zeros: refused for a fit (the hint says how),
    read with weights={"TS": 0}, and then the objective is the legs' alone — 0 at the truth, finite
    elsewhere, relative or not (the relative form divided 0 by 0 before) — and a fit of a gain from
    20 % off comes back to the truth."""
    from deccasadi.cli import main
    from deccasadi.data.io import read_trial, write_trial
    from deccasadi.fit.identify import IdentificationProblem

    paths = []
    for cond in ("low", "high"):
        p = tmp_path / f"{cond}.csv"
        assert main(["simulate", "--condition", cond, "--cycles", "3", "--out", str(p)]) == 0
        tr = read_trial(p)
        paths.append(write_trial(p, tr.t, {**tr.data, "TS": np.zeros(len(tr.t))}, tr.meta))
    with pytest.raises(InputError, match=r"column 'TS' is constant .*weights=\{'TS': 0\}"):
        IdentificationProblem.from_trials(paths)
    truth = ParameterSet.from_preset("start")
    for relative in (True, False):
        prob = IdentificationProblem.from_trials(paths, weights={"TS": 0}, relative=relative, fitted=["kp_a"],
                                                 cycles=3, spec=None)
        at = prob.evaluate({"kp_a": truth["kp_a"]})["objective"]  # the file's rounding only
        off = prob.evaluate({"kp_a": 1.2 * truth["kp_a"]})["objective"]
        assert np.isfinite(off) and off > 1e4 * at, (at, off)
    prob = IdentificationProblem.from_trials(paths, weights={"TS": 0}, fitted=["kp_a"], cycles=3)
    res = prob.fit(starts=1, start_points=[{"kp_a": 1.2 * truth["kp_a"]}])
    assert res["params"]["kp_a"] == pytest.approx(truth["kp_a"], rel=1e-4)
