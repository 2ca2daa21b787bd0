"""FRF files (the schema of freiburg_np_frf.csv) and the fit-frf command."""
import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from deccasadi.data.frf_files import read_frf_file, write_frf_file
from deccasadi.errors import InputError

HEADER = "subject,eyes,segment,tilt_pp_deg,freq_hz,frf_re,frf_im\n"
BOTH = "subject,eyes,segment,tilt_pp_deg,freq_hz,frf_re,frf_im,gain,phase_deg\n"


def run(*args):
    return subprocess.run([sys.executable, "-m", "deccasadi", *args], capture_output=True, text=True)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-10, 10), st.floats(-10, 10)).filter(lambda z: abs(complex(*z)) > 1e-6),
                min_size=11, max_size=11),
       st.sampled_from([0.5, 1.0, 2.5]), st.sampled_from(["open", "closed"]), st.sampled_from(["hip", "shoulder"]))
def test_write_then_read_gives_the_same_frf(tmp_path_factory, vals, amp, eyes, seg):
    H = np.array([complex(*v) for v in vals])
    H[3] = np.nan  # a bin not measured
    p = write_frf_file(tmp_path_factory.mktemp("f") / "x.csv", {("AB", eyes): {(seg, amp): H}})
    d = read_frf_file(p)[("AB", eyes)][(seg, amp)]
    assert set(d) == set(range(11)) - {3}
    for b, h in d.items():
        assert h == pytest.approx(H[b], rel=1e-9, abs=1e-12)


def test_polar_columns_are_read_as_gain_and_phase(tmp_path):
    p = tmp_path / "polar.csv"
    p.write_text("subject,eyes,segment,tilt_pp_deg,freq_hz,gain,phase_deg\nAB,open,hip,1,0.40,2.0,-90\n")
    h = read_frf_file(p)[("AB", "open")][("hip", 1.0)][3]
    assert h == pytest.approx(-2j, abs=1e-12)


def test_both_forms_that_agree_to_their_rounding_are_read(tmp_path):
    """gain/phase_deg beside the complex values, rounded (0.03 %, 0.02 deg) or left empty: read,
    the complex values used."""
    p = tmp_path / "both.csv"
    p.write_text(BOTH + "AB,open,hip,1,0.40,1,1,1.414,45.02\nAB,open,hip,1,0.55,0,-2,,\n")
    d = read_frf_file(p)[("AB", "open")][("hip", 1.0)]
    assert d[3] == 1 + 1j and d[4] == -2j


@pytest.mark.parametrize("body,words", [
    ("", "empty"),
    ("subject,eyes,segment,freq_hz,frf_re,frf_im\nAB,open,hip,0.05,1,0\n", "missing column 'tilt_pp_deg'"),
    (HEADER + "AB,half,hip,0.5,0.05,1,0\n", "line 2, column 'eyes'"),
    (HEADER + "AB,open,knee,0.5,0.05,1,0\n", "line 2, column 'segment'"),
    (HEADER + "AB,open,hip,0.5,0.07,1,0\n", "line 2, column 'freq_hz'"),
    (HEADER + "AB,open,hip,0.5,0.05,x,0\n", "line 2, column 'frf_re'"),
    (HEADER + "AB,open,hip,0.5,0.05,1,0\nAB,open,hip,0.5,0.05,2,0\n", "line 3"),
    (HEADER + "AB,open,hip,0.5,0.05,1,0\n\nAB,open,knee,0.5,0.15,1,0\n", "line 4, column 'segment'"),  # blank line 3
    (HEADER + "AB,open,hip,-1,0.05,1,0\n", "column 'tilt_pp_deg'"),
    (HEADER + "AB,open,hip,0.5,0.05,1\n", "number of fields"),
    (HEADER.replace(",", ";") + "AB;open;hip;0.5;0.05;1;0\n", "separated by ';'"),
    # both forms, not the same FRF: an edited gain, a phase written in radians
    (BOTH + "AB,open,hip,0.5,0.05,1,1,2.828,45\n", "line 2: frf_re, frf_im"),
    (BOTH + "AB,open,hip,0.5,0.05,1,1,1.414,0.785\n", "disagree"),
])
def test_malformed_frf_files_are_refused_with_one_line(tmp_path, body, words):
    p = tmp_path / "bad.csv"
    p.write_text(body)
    with pytest.raises(InputError) as e:
        read_frf_file(p)
    assert words in str(e.value) and str(p) in str(e.value)
    r = run("fit-frf", str(p), "--out", str(tmp_path / "run"))
    assert r.returncode == 2 and words in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_fit_frf_on_a_users_small_file_writes_the_study_outputs(tmp_path, freiburg_dir):
    """Three people, eyes closed, both amplitudes, a few bins missing: the same result.json,
    report.md and figures as the study; too few people for a population prior, said so."""
    from deccasadi.experiments.freiburg import load_freiburg

    everyone = load_freiburg(path=freiburg_dir / "freiburg_np_frf.csv")
    data = {k: v for k, v in everyone.items() if k[1] == "closed" and k[0] in sorted({s for s, _ in everyone})[:3]}
    some = next(iter(data))
    data[some] = {k: (np.where(np.arange(11) == 10, np.nan, v) if k[0] == "hip" else v) for k, v in data[some].items()}
    p = write_frf_file(tmp_path / "mine.csv", data)
    out = tmp_path / "run"
    r = run("fit-frf", str(p), "--eyes", "closed", "--quiet", "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "result.json").read_text())
    S = res["summary"]
    assert S["n_ok"] == 3 and S["prior"]["used"] is False
    for rec in res["people"]:
        assert rec["frf_vaf"] > rec["loo_group_mean"] - 0.2 and np.isfinite(rec["ceiling"])
    rep = (out / "report.md").read_text()
    assert "Maximum-likelihood person fits" in rep and "leave-one-out group mean" in rep
    assert (out / "frf_vaf_vs_ceiling.png").stat().st_size > 1000 and (out / "bode_group_closed.png").exists()


def test_one_person_has_no_leave_one_out_baseline_and_the_report_says_so(tmp_path, freiburg_dir):
    """A file with one person (eyes closed only): there is nobody else to predict them, so the
    leave-one-out baseline is missing — not beaten 0 % of the time (it was reported so) — and
    the report speaks of the eye condition the data hold only (it gave 'eyes open nan')."""
    from deccasadi.experiments.freiburg import load_freiburg
    from deccasadi.runs import run_fit_frf

    everyone = load_freiburg(path=freiburg_dir / "freiburg_np_frf.csv")
    key = sorted(k for k in everyone if k[1] == "closed")[0]
    p = write_frf_file(tmp_path / "one.csv", {key: everyone[key]})
    res = run_fit_frf(p, tmp_path / "run", discover=False, max_iter=3, progress=False)
    (rec,) = res["people"]
    assert rec["success"] and rec["beats_loo"] is None and np.isfinite(rec["ceiling"])
    S = res["summary"]
    assert list(res["group"]) == ["closed"] and S["all"]["beats_loo"] is None and S["all"]["loo_group_mean"]["n"] == 0
    rep = (tmp_path / "run" / "report.md").read_text()
    assert "eyes open" not in rep and "nan" not in rep
    assert "| all | 1 |" in rep and rep.split("| all | 1 |")[1].split("\n")[0].count("| - |") >= 2


def test_a_file_with_a_subset_of_the_bins_runs_without_floating_point_warnings(tmp_path, freiburg_dir):
    """Two people, bins up to 1.2 Hz only: every bin above is NaN for everybody. The group
    mean's "Mean of empty slice" and the complex NaN divisions' "invalid value" reached the
    user as warnings with a source path; a subset of the bins is valid input, so none now."""
    import warnings

    from deccasadi.experiments.freiburg import load_freiburg
    from deccasadi.runs import run_fit_frf

    everyone = load_freiburg(path=freiburg_dir / "freiburg_np_frf.csv")
    keys = sorted(k for k in everyone if k[1] == "closed")[:2]
    from deccasadi.data.frf import F_BINS

    low = np.asarray(F_BINS) <= 1.2
    sub = {k: {sa: np.where(low, H, np.nan) for sa, H in everyone[k].items()} for k in keys}
    p = write_frf_file(tmp_path / "low.csv", sub)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        res = run_fit_frf(p, tmp_path / "run", discover=False, max_iter=3, progress=False, workers=1)
    assert all(r["success"] and np.isfinite(r["ceiling"]) for r in res["people"])
    assert "nan" not in (tmp_path / "run" / "report.md").read_text()


def test_a_resumed_study_reads_its_own_journals_back(tmp_path, freiburg_dir):
    """The person fits' shared inputs hold the population prior computed from the first pass
    and the group fit: resumed, both are read back from JSON, and they must fingerprint as the
    live run's did — nothing redone, no warning, the same result (the group fit too)."""
    import warnings

    from deccasadi.experiments.freiburg import load_freiburg
    from deccasadi.experiments.frf_fit import frf_study

    data = {k: v for k, v in load_freiburg(path=freiburg_dir / "freiburg_np_frf.csv").items() if k[1] == "closed"}
    subs = sorted({s for s, _ in data})[:7]
    data = {k: v for k, v in data.items() if k[0] in subs}
    # the prior needs 6 other people's first-pass fits
    kw = dict(eyes=("closed",), discover=False, workers=2, run_dir=tmp_path, group_starts=2, subjects=subs[:1],
              prior_people=7, population_effects=(), max_iter=3)
    first = frf_study(data, **kw)
    assert first["summary"]["prior"]["used"] is True
    lines = {p.name: p.read_text() for p in tmp_path.glob("*.jsonl")}
    assert set(lines) == {"group.jsonl", "prior.jsonl", "people.jsonl"}
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*written by another run")
        again = frf_study(data, resume=True, **kw)
    assert {p.name: p.read_text() for p in tmp_path.glob("*.jsonl")} == lines  # nothing redone
    assert again["people"][0]["frf_vaf"] == first["people"][0]["frf_vaf"]
    g0, g1 = first["group"]["closed"], again["group"]["closed"]
    assert g1["params"] == g0["params"] and g1["frf_vaf"] == g0["frf_vaf"] and g1["H"].keys() == g0["H"].keys()
    assert all(np.array_equal(g1["H"][k], g0["H"][k]) for k in g0["H"])


def test_a_file_without_the_amplitude_replicate_is_refused_before_any_fit(tmp_path):
    """One tilt amplitude per person: no noise estimate, ceiling or held-out amplitude can be
    made; one line naming the file and the eye condition (was a LinAlgError in the fitted-set
    choice, after the group fit)."""
    H = np.exp(-1j * np.arange(11)) * (1 + np.arange(11))
    p = write_frf_file(tmp_path / "one_amp.csv", {(s, "open"): {("hip", 1.0): H * k, ("shoulder", 1.0): H / k}
                                                  for s, k in (("AB", 1.0), ("CD", 1.3))})
    r = run("fit-frf", str(p), "--quiet", "--out", str(tmp_path / "run"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr[-2000:]
    assert r.stderr.startswith(f"deccasadi: error: {p}: FRF study, eyes open: ") and "two tilt amplitudes" in r.stderr


def test_the_data_folder_is_read_as_its_frf_file(tmp_path, freiburg_dir):
    from deccasadi.experiments.freiburg import load_freiburg

    by_folder = load_freiburg(path=freiburg_dir)
    by_file = load_freiburg(path=freiburg_dir / "freiburg_np_frf.csv")
    assert by_folder.keys() == by_file.keys() and len(by_file) > 0
    assert all(np.array_equal(by_folder[k][s], by_file[k][s], equal_nan=True) for k in by_file for s in by_file[k])
    with pytest.raises(InputError, match=f"^{tmp_path / 'freiburg_np_frf.csv'}: no such file"):
        load_freiburg(path=tmp_path)


def test_study_inputs_are_checked_before_any_fit_and_crashed_records_keep_their_labels():
    """Unknown subjects or fitted parameters, or eyes that are neither, are one line before the
    group fit (an unknown fitted name failed every person's fit; unknown subjects ran nobody);
    a person whose worker died is recorded with their subject and eyes (the summaries group by
    them: was a KeyError ending the study)."""
    from deccasadi.experiments.frf_fit import frf_study
    from deccasadi.fit.runner import _crashed, labelled

    H = np.exp(-1j * np.arange(11))
    data = {("AB", "open"): {("hip", 0.5): H, ("hip", 1.0): H}}
    for kw, words in (({"subjects": ["ZZ"]}, "no subject 'ZZ' (known: AB)"),
                      ({"fitted": ["g_xx"]}, "FRF study: unknown parameter 'g_xx'"),
                      ({"eyes": "shut"}, "eyes 'shut' is not 'open' or 'closed'"),
                      ({"population_effects": ["cubic_stiffness"]},
                       "FRF study: unknown effect 'cubic_stiffness'; known: activation_lag,")):
        with pytest.raises(InputError, match=words.replace("(", r"\(").replace(")", r"\)")):
            frf_study(data, **kw)
    tasks = [(0, ("AB", "open", {})), (1, ("CD", "closed", {}))]
    recs = labelled([{"index": 0, "success": True, "subject": "AB", "eyes": "open"}, _crashed(1, "died")], tasks,
                     ("subject", "eyes"))
    assert [(r["subject"], r["eyes"]) for r in recs] == [("AB", "open"), ("CD", "closed")] and recs[1]["crashed"]


def test_a_study_cut_by_its_time_budget_names_what_it_left_and_a_resumed_run_finishes_it(tmp_path, freiburg_dir,
                                                                                        monkeypatch):
    """The budget is checked between fits. Cut in the first pass, no person is fitted (a prior
    from part of the first pass would be another prior); cut in the person pass, the people
    fitted are reported and the others named, the population tests not made; a resumed run
    without a budget does the rest and ends as a run that had none."""
    from deccasadi.experiments.freiburg import load_freiburg
    from deccasadi.experiments.frf_fit import frf_study
    from deccasadi.fit import runner

    data = {k: v for k, v in load_freiburg(path=freiburg_dir / "freiburg_np_frf.csv").items() if k[1] == "closed"}
    subs = sorted({s for s, _ in data})[:7]
    data = {k: v for k, v in data.items() if k[0] in subs}
    kw = dict(eyes=("closed",), discover=True, effects=(), workers=1, run_dir=tmp_path, group_starts=2,
              subjects=subs[:2], prior_people=7, population_effects=("ankle_stiffness_cubic",), max_iter=3)
    monkeypatch.setenv("DECCASADI_INPROCESS", "1")  # in this process, so the deadline can be moved
    started = []
    real = runner.past_deadline

    def deadline_after_tasks(n):  # the budget runs out once n fits of the run have started
        def past(deadline):
            if deadline is None:
                return False
            started.append(1)
            return len(started) > n
        return past

    monkeypatch.setattr(runner, "past_deadline", deadline_after_tasks(3))  # 3 of the 7 first-pass fits
    cut = frf_study(data, max_time=1e6, **kw)
    B = cut["summary"]["budget"]
    assert B["complete"] is False and "4 of 7 first-pass" in B["not_run"][0] and cut["people"] == []
    assert cut["summary"]["prior"]["used"] is False and B["not_run"][-1] == "the population tests"
    started.clear()
    monkeypatch.setattr(runner, "past_deadline", deadline_after_tasks(5))  # the other 4, then one person
    part = frf_study(data, max_time=1e6, resume=True, **kw)
    B = part["summary"]["budget"]
    assert [r["subject"] for r in part["people"]] == subs[:1] and part["summary"]["prior"]["used"] is True
    assert f"the fits of 1 of 2 person-eye conditions ({subs[1]} eyes closed)" in B["not_run"][0]
    assert {"population_effects", "population_tests"}.isdisjoint(part["summary"])
    assert B["not_run"][-1] == "the population tests"
    monkeypatch.setattr(runner, "past_deadline", real)
    import warnings

    with warnings.catch_warnings():  # every journalled fit is this run's (the workers' cache is not an input)
        warnings.filterwarnings("error", message=".*written by another run")
        rest = frf_study(data, resume=True, **kw)
    assert rest["summary"]["budget"] is None and [r["subject"] for r in rest["people"]] == subs[:2]
    assert rest["people"][0]["frf_vaf"] == part["people"][0]["frf_vaf"]  # read back, not redone
    assert set(rest["summary"]["population_effects"]["closed"]) == {"ankle_stiffness_cubic"}
    assert "population_tests" in rest["summary"]
    with pytest.raises(InputError, match="max_time must be a positive number"):
        frf_study(data, max_time=0, **kw)
