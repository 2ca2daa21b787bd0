"""The command line: outputs, exit status 2 with one line for bad input, params round trip."""
import json
import subprocess
import sys

import numpy as np
import pytest

from deccasadi.cli import main
from deccasadi.data.io import read_trial
from deccasadi.model.parameters import PRESETS, ParameterSet


def run(*args):
    return subprocess.run([sys.executable, "-m", "deccasadi", *args], capture_output=True, text=True)


def test_params_prints_the_preset_as_json(capsys):
    assert main(["params", "subject4"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out == pytest.approx(PRESETS["subject4"])


def test_params_output_is_accepted_by_params(tmp_path, capsys):
    main(["params", "subject2"])
    p = tmp_path / "s2.json"
    p.write_text(capsys.readouterr().out)
    assert main(["params", str(p)]) == 0
    assert json.loads(capsys.readouterr().out) == pytest.approx(PRESETS["subject2"])


def test_simulate_writes_a_readable_trial_with_noise_and_effect(tmp_path):
    out = tmp_path / "tr.csv"
    assert main(["simulate", "--params", "subject1", "--condition", "low", "--cycles", "2", "--noise", "1e-4",
                 "--seed", "3", "--effect", "force_lag:tau_f=0.08", "--out", str(out)]) == 0
    tr = read_trial(out)
    assert tr.condition == "low" and tr.cycles == 2 and tr.meta["effects"] == {"force_lag": {"tau_f": 0.08}}
    # same seed, same noise
    out2 = tmp_path / "tr2.csv"
    main(["simulate", "--params", "subject1", "--condition", "low", "--cycles", "2", "--noise", "1e-4", "--seed", "3",
          "--effect", "force_lag:tau_f=0.08", "--out", str(out2)])
    np.testing.assert_array_equal(read_trial(out2).data["LS"], tr.data["LS"])


@pytest.mark.parametrize("args,words", [
    (["simulate", "--params", "nosuch", "--condition", "high", "--out", "x.csv"], ["nosuch", "preset"]),
    (["simulate", "--condition", "high", "--effect", "activation_lagg", "--out", "x.csv"], ["activation_lagg", "did you mean"]),
    (["simulate", "--condition", "high", "--effect", "force_lag:tau=1", "--out", "x.csv"], ["no parameter 'tau'"]),
    (["simulate", "--condition", "high", "--effect", "force_lag:tau_f=-1", "--out", "x.csv"],
     ["--effect force_lag:tau_f=-1: parameter 'tau_f' = -1", "outside its bounds"]),
    (["fit", "missing.csv", "--workers", "0", "--out", "r"], ["argument --workers: must be ≥ 1"]),
    (["simulate", "--condition", "high", "--noise", "-1", "--out", "x.csv"], ["--noise"]),
    (["fit", "missing.csv", "--out", "r"], ["missing.csv", "no such file"]),
    (["simulate", "--condition", "low", "--cycles", "2", "--noise", "10", "--out", "x.csv"],
     ["x.csv", "noise SD 10 rad", "looking like degrees", "nothing written"]),
])
def test_bad_input_exits_2_with_one_line(tmp_path, args, words):
    r = subprocess.run([sys.executable, "-m", "deccasadi", *args], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr
    for w in words:
        assert w in lines[0]


def test_discover_of_one_condition_and_resuming_a_run_that_does_not_exist_exit_2_before_any_fit(tmp_path):
    """discover holds one condition out to test each candidate, so one condition is refused; a
    --resume of a directory that does not exist (a typo) would otherwise start a new run silently."""
    assert main(["simulate", "--params", "subject1", "--condition", "low", "--cycles", "2",
                 "--out", str(tmp_path / "low.csv")]) == 0
    for args, words in ((["discover", "low.csv", "--out", "r"], ["low.csv", "at least two conditions", "(low)"]),
                        (["fit", "low.csv", "--resume", "nothere"], ["nothere", "no run directory to resume"]),
                        (["discover", "low.csv", "low.csv", "--max-time", "0", "--out", "r"], ["--max-time", "> 0.0"]),
                        (["fit-frf", "f.csv", "--max-time", "-5", "--out", "r"], ["--max-time", "> 0.0"])):
        r = subprocess.run([sys.executable, "-m", "deccasadi", *args], capture_output=True, text=True, cwd=tmp_path,
                           timeout=120)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 2 and len(lines) == 1, r.stderr
        for w in words:
            assert w in lines[0], lines[0]
    assert not (tmp_path / "r").exists() and not (tmp_path / "nothere").exists()


def test_debug_shows_the_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "deccasadi", "--debug", "params", "nosuch"], capture_output=True,
                       text=True, cwd=tmp_path)
    assert r.returncode != 0 and "Traceback" in r.stderr


def test_unwritable_output_directory(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    r = subprocess.run([sys.executable, "-m", "deccasadi", "simulate", "--condition", "low", "--cycles", "2",
                        "--out", str(blocker / "sub" / "t.csv")], capture_output=True, text=True)
    assert r.returncode == 2 and "cannot be written" in r.stderr


def test_fit_profile_of_a_parameter_that_is_not_fitted_exits_2_before_fitting(tmp_path):
    tr = tmp_path / "low.csv"
    main(["simulate", "--params", "subject1", "--condition", "low", "--cycles", "2", "--out", str(tr)])
    r = subprocess.run([sys.executable, "-m", "deccasadi", "fit", str(tr), "--profile", "g_ls,K_hp", "--out",
                        str(tmp_path / "run")], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--profile" in lines[0] and "'K_hp'" in lines[0] and "not a fitted parameter" in lines[0]
    assert not (tmp_path / "run" / "starts.jsonl").exists()  # refused before any fitting


def _oscillating_trial(tmp_path):
    """(a simulated low-tilt trial, the same with a 2.7-Hz trunk oscillation not locked to the
    cycle, 5x the noise SD, added): the second's cycles hold a lasting line."""
    from deccasadi.data.io import write_trial

    src = tmp_path / "low.csv"
    assert main(["simulate", "--condition", "low", "--cycles", "3", "--noise", "2e-4", "--out", str(src)]) == 0
    tr = read_trial(src)
    data = dict(tr.data)
    data["TS"] = data["TS"] + 5 * 2e-4 * np.sin(2 * np.pi * 2.7 * tr.t)
    return src, write_trial(tmp_path / "osc" / "low.csv", tr.t, data, tr.meta)


def test_fit_says_when_the_cycles_are_not_a_periodic_steady_state(tmp_path, capsys, monkeypatch):
    """Cycle averages assume periodic sway. ``deccasadi fit`` on a trial whose trunk sway carries
    a 2.7-Hz oscillation not locked to the cycle (5x the noise SD) records the cycle variation
    in result.json and says so on the console and in report.md, with the oscillation diagnosis
    (the change is a line), and fits each cycle against the same simulated cycle (discovery's
    rule for a lasting line); on the same trial without it it says nothing and fits the averages."""
    monkeypatch.setenv("DECCASADI_INPROCESS", "1")
    src, osc = _oscillating_trial(tmp_path)
    for trial, periodic in ((src, True), (osc, False)):
        out = tmp_path / f"run_{periodic}"
        capsys.readouterr()
        assert main(["fit", str(trial), "--workers", "1", "--quiet", "--out", str(out)]) == 0
        res = json.loads((out / "result.json").read_text())
        assert res["periodicity"]["periodic"] is periodic, res["periodicity"]
        printed = capsys.readouterr().out
        assert ("not a periodic steady state" in printed) is (not periodic)
        assert ("not a periodic steady state" in (out / "report.md").read_text()) is (not periodic)
        # the change is a line: the oscillation diagnosis is recorded and said (discover's check)
        assert (res["oscillation"] is None) is periodic
        assert periodic or abs(res["oscillation"]["peak"]["hz"] - 2.7) < 0.05, res["oscillation"]["peak"]
        assert ("\noscillation: " in printed) is (not periodic)
        assert ("**Oscillation**" in (out / "report.md").read_text()) is (not periodic)
        # a lasting line: fitted cycle by cycle (discovery's rule), said on the console and in the result
        assert res["compared"] == ("cycle averages" if periodic else "each cycle")
        assert ("compared each cycle with the same simulated cycle" in printed) is (not periodic)
        # cycle by cycle more starts: the ends of the averages' fit (blind to the phase), which starts from
        # the start's own values and from the random start
        assert len(res["starts"]) == (1 if periodic else 3) and (res["averages_starts"] is None) is periodic
        if not periodic:
            avg = {r["index"]: r for r in map(json.loads, (out / "averages" / "starts.jsonl").read_text().splitlines())}
            start = ParameterSet.from_preset("start")  # the default --start: the centre of the random start
            assert avg[0]["start"] == {k: pytest.approx(start[k]) for k in avg[0]["start"]}
            assert avg[1]["start"] == {k: pytest.approx(v) for k, v in res["starts"][0]["start"].items()}
            for j in (0, 1):
                assert res["starts"][1 + j]["start"] == {k: pytest.approx(v) for k, v in avg[j]["params"].items()}
            assert [a["from"] for a in res["averages_starts"]] == ["the start's own values", "random start 1"]
            assert "the last 2 starts were the ends of the averages' fit" in (out / "report.md").read_text()


def test_fit_cycle_by_cycle_spends_one_time_budget_on_the_averages_fit_and_the_fit(tmp_path, monkeypatch):
    """``--max-time`` is the whole fit's budget: cycle by cycle the averages' fit comes first, and
    when it used the budget up (here made to take 1.5 s of a 1-s budget) the fit begins no start
    (before, each had its own budget: up to twice the time asked for)."""
    import time

    from deccasadi.fit.identify import IdentificationProblem

    monkeypatch.setenv("DECCASADI_INPROCESS", "1")
    src, osc = _oscillating_trial(tmp_path)
    monkeypatch.setattr(IdentificationProblem, "averages_ends", lambda *a, **k: time.sleep(1.5) or [])
    assert main(["fit", str(osc), "--workers", "1", "--quiet", "--max-time", "1", "--out", str(tmp_path / "r")]) == 1
    res = json.loads((tmp_path / "r" / "result.json").read_text())
    assert res["compared"] == "each cycle" and res["starts"] == [] and res["not_run"] == [0]
    assert "the time budget (1 s) ran out" in res["message"]


def test_resuming_another_runs_directory_warns_in_one_line_and_redoes(tmp_path):
    """``--resume`` on a run directory written with other settings: its start is redone (one
    line on stderr naming the journal), not read as this run's; the same settings resumed: no
    warning, nothing redone."""
    trial = tmp_path / "low.csv"
    assert run("simulate", "--condition", "low", "--cycles", "3", "--out", str(trial)).returncode == 0
    thesis = ["--method", "thesis", "--thesis-j", "1", "--thesis-k", "1", "--thesis-l", "0", "--quiet"]
    out = tmp_path / "r"
    assert run("fit", str(trial), *thesis, "--thesis-i", "2", "--out", str(out)).returncode == 0
    journal = out / "starts.jsonl"
    first = journal.read_text()
    r = run("fit", str(trial), *thesis, "--thesis-i", "2", "--resume", str(out))
    assert r.returncode == 0 and "warning" not in r.stderr and journal.read_text() == first
    r = run("fit", str(trial), *thesis, "--thesis-i", "3", "--resume", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    warned = [ln for ln in r.stderr.splitlines() if "warning" in ln]
    assert len(warned) == 1 and warned[0].startswith("deccasadi: warning: ") and "starts.jsonl" in warned[0]
    assert "written by another run" in warned[0] and "Traceback" not in r.stderr
    assert len(journal.read_text().splitlines()) == 2  # redone and appended; on a later resume the new line wins


def test_trials_of_two_bodies_are_refused_unless_one_body_is_given(tmp_path):
    """One person per fit: trial headers that disagree on the body are refused in one line
    (fit and discover; was: the first file's body used for all); ``--body`` sets one for all."""
    from deccasadi.cli import build_parser

    (tmp_path / "small.json").write_text(json.dumps({"height": 1.6, "mass": 55}))
    a, b, c = tmp_path / "low.csv", tmp_path / "med.csv", tmp_path / "high.csv"
    assert main(["simulate", "--condition", "low", "--cycles", "8", "--out", str(a)]) == 0
    assert main(["simulate", "--condition", "med", "--cycles", "8", "--body", str(tmp_path / "small.json"),
                 "--out", str(b)]) == 0
    assert main(["simulate", "--condition", "high", "--cycles", "8", "--out", str(c)]) == 0
    for cmd in (["fit", str(a), str(b)], ["discover", str(a), str(b), str(c)]):
        r = run(*cmd, "--quiet", "--out", str(tmp_path / "run"))
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr[-2000:]
        assert r.stderr.startswith(f"deccasadi: error: {b}: body ") and f"differs from {a}'s" in r.stderr
    from deccasadi.fit.identify import IdentificationProblem
    from deccasadi.model.body import Body

    prob = IdentificationProblem.from_trials([a, b], body=Body.from_file(tmp_path / "small.json"))
    assert prob.base.body.height == 1.6
    args = build_parser().parse_args(["discover", str(a), "--body", str(tmp_path / "small.json"), "--out", "x"])
    assert args.body == str(tmp_path / "small.json")


def test_guarded_ends_every_command_in_one_line(capsys):
    """How the CLI and every study script end: bad input 2, a bug 1, an interrupt 130, each one
    line on stderr; warnings one line; with debug Python's own traceback."""
    import warnings

    from deccasadi.args import guarded
    from deccasadi.errors import InputError

    def raises(e):
        def fn():
            raise e
        return fn

    def warns():
        warnings.warn("j.jsonl: 2 record(s) written by another run\nsecond line", RuntimeWarning)
        return 0

    cases = [(raises(InputError("f.csv: column 'LS' missing")), 2, "prog: error: f.csv: column 'LS' missing"),
             (raises(RuntimeError("boom\nmore")), 1,
              "prog: internal error: RuntimeError: boom (DECCASADI_DEBUG=1 for the traceback)"),
             (raises(KeyboardInterrupt()), 130, "prog: interrupted (what finished is in the run directory; use --resume)"),
             (raises(PermissionError(13, "Permission denied", "/x/y")), 2,
              "prog: error: /x/y: Permission denied (everything written before is kept; --resume continues)"),
             (warns, 0, "prog: warning: j.jsonl: 2 record(s) written by another run")]
    for fn, status, line in cases:
        assert guarded(fn, "prog", debug=False) == status
        assert capsys.readouterr().err.splitlines() == [line]
    with pytest.raises(RuntimeError):
        guarded(raises(RuntimeError("boom")), "prog", debug=True)


def test_start_sets_the_fits_start_from_a_preset_or_a_parameter_file(tmp_path, monkeypatch):
    """``--start``: the random starts are drawn around the given preset or file (a fit's own
    result.json too), read with the trials' body; recorded in the run's provenance; a start that
    is neither a preset nor a readable file is one line, exit 2, before any fit."""
    from deccasadi.fit.identify import IdentificationProblem
    from deccasadi.model.parameters import FITTED

    monkeypatch.setenv("DECCASADI_INPROCESS", "1")
    (tmp_path / "small.json").write_text(json.dumps({"height": 1.6, "mass": 55}))
    trial = tmp_path / "low.csv"
    assert main(["simulate", "--condition", "low", "--cycles", "3", "--body", str(tmp_path / "small.json"),
                 "--out", str(trial)]) == 0
    thesis = ["--method", "thesis", "--thesis-i", "2", "--thesis-j", "1", "--thesis-k", "1", "--thesis-l", "0",
              "--quiet", "--workers", "1"]
    (tmp_path / "s4.json").write_text(json.dumps({n: PRESETS["subject4"][n] for n in FITTED}))
    for start, centre in (("subject3", PRESETS["subject3"]), (str(tmp_path / "s4.json"), PRESETS["subject4"])):
        out = tmp_path / f"run_{len(start)}"
        assert main(["fit", str(trial), *thesis, "--start", start, "--out", str(out)]) == 0
        res = json.loads((out / "result.json").read_text())
        assert res["provenance"]["options"]["start"] == start
        drawn = json.loads((out / "starts.jsonl").read_text().splitlines()[0])["start"]
        ratio = {n: drawn[n] / centre[n] for n in FITTED}
        assert all(0.7 - 1e-9 <= r <= 1.3 + 1e-9 for r in ratio.values()), ratio
    # a fit's result.json is a start; with the trials' body (mgh-scaled bounds resolved against it)
    prob = IdentificationProblem.from_trials([trial], base=str(out / "result.json"))
    assert prob.base.body.height == 1.6
    assert all(prob.base[n] == pytest.approx(res["params"][n]) for n in FITTED)
    # discover hands the start to discovery read with the trials' body
    import deccasadi.runs as runs

    seen = {}

    def stop(trials, **kw):
        seen.update(kw)
        raise KeyboardInterrupt

    monkeypatch.setattr(runs, "discover", stop)
    paths = []
    for c in ("low", "med"):
        paths.append(tmp_path / f"{c}8.csv")
        assert main(["simulate", "--condition", c, "--cycles", "8", "--body", str(tmp_path / "small.json"),
                     "--out", str(paths[-1])]) == 0
    with pytest.raises(KeyboardInterrupt):
        runs.run_discover(paths, tmp_path / "disc", start="subject5", progress=False)
    assert seen["base"].body.height == 1.6 and all(seen["base"][n] == PRESETS["subject5"][n] for n in FITTED)
    for cmd in (["fit", str(trial)], ["discover", *map(str, paths)]):
        r = run(*cmd, "--start", "subject9", "--quiet", "--out", str(tmp_path / "bad"))
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr[-2000:]
        assert "subject9: neither a preset" in r.stderr and "Traceback" not in r.stderr
        assert not (tmp_path / "bad").exists()


def test_fit_with_an_effect_switched_on_recovers_its_parameter(tmp_path, monkeypatch):
    """``deccasadi fit --effect force_lag --fitted ...``: the model fitted has the effect (its
    parameter fitted from the moderate 60 ms), so data made with a 120-ms force lag give it back;
    the effect and fitted names are in the provenance. A fitted effect parameter whose effect
    is off, or an unknown effect: one line, exit 2, no run directory."""
    monkeypatch.setenv("DECCASADI_INPROCESS", "1")
    trial = tmp_path / "fl.csv"
    assert main(["simulate", "--params", "subject2", "--condition", "low", "--cycles", "3", "--noise", "1e-4",
                 "--effect", "force_lag:tau_f=0.12", "--out", str(trial)]) == 0
    out = tmp_path / "run"
    assert main(["fit", str(trial), "--start", "subject2", "--effect", "force_lag", "--fitted", "g_ls,g_fs,tau_f,td_a",
                 "--quiet", "--workers", "1", "--out", str(out)]) == 0
    res = json.loads((out / "result.json").read_text())
    assert res["success"] and abs(res["params"]["tau_f"] / 0.12 - 1) < 0.01, res["params"]
    opts = res["provenance"]["options"]
    assert opts["effects"] == {"force_lag": {"tau_f": 0.06}} and opts["fitted"] == ["g_ls", "g_fs", "tau_f", "td_a"]
    for extra, words in ((["--fitted", "g_ls,tau_f"], "--fitted: 'tau_f' is a parameter of the effect force_lag"),
                         (["--effect", "force_lagg"], "force_lagg")):
        r = run("fit", str(trial), *extra, "--quiet", "--out", str(tmp_path / "bad"))
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr[-2000:]
        assert words in r.stderr and "Traceback" not in r.stderr
        assert not (tmp_path / "bad").exists()


def test_discover_fitted_and_candidates_reach_discovery_and_bad_ones_are_one_line(tmp_path, monkeypatch, capsys):
    """``discover --fitted … --candidates …`` hands both to discovery, and the console shows the
    selected effect's estimate with its interval; an effect parameter among the base's fitted
    ones, an unknown or augmentation candidate: one line, exit 2, no run directory (checked
    before the trials are read)."""
    import deccasadi.runs as runs

    paths = []
    for c in ("low", "med"):
        paths.append(tmp_path / f"{c}.csv")
        assert main(["simulate", "--condition", c, "--cycles", "8", "--out", str(paths[-1])]) == 0
    seen = {}

    def stop(trials, **kw):
        seen.update(kw)
        return 0

    found = {"selected": "torque_feedback", "verdict": "v",
             "final": {"params": {"g_tf": 0.2843, "tau_tf": 3.483}, "intervals": {"g_tf": [0.1373, 0.5885]}}}
    monkeypatch.setattr(runs, "run_discover", lambda *a, **kw: stop(a, **kw) or found)
    capsys.readouterr()
    assert main(["discover", *map(str, paths), "--fitted", "g_ls, g_fs", "--candidates", "force_lag,tilt_scale",
                 "--quiet", "--out", str(tmp_path / "d")]) == 0
    assert seen["fitted"] == ["g_ls", "g_fs"] and seen["effects"] == ["force_lag", "tilt_scale"]
    assert "  g_tf = 0.2843 (95 % 0.1373 … 0.5885); tau_tf = 3.483 (no interval)\n" in capsys.readouterr().out
    monkeypatch.undo()
    for extra, words in ((["--fitted", "g_ls,tau_f"], "'tau_f' is a parameter of the effect force_lag"),
                         (["--candidates", "force_lagg"], "did you mean 'force_lag'?"),
                         (["--candidates", "aug_static_ankle_actuator"], "is an augmentation")):
        r = run("discover", *map(str, paths), *extra, "--quiet", "--out", str(tmp_path / "bad"))
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr[-2000:]
        assert words in r.stderr and "Traceback" not in r.stderr
        assert not (tmp_path / "bad").exists()
