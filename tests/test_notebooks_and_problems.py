"""The notebooks and the study scripts run end to end at small settings (they cannot rot)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import nbformat
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
DATA = ROOT.parent / "shared" / "data" / "freiburg"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, monkeypatch):
    if "measured" in path.name and not DATA.exists():
        pytest.skip("Freiburg data folder not present")
    nb = nbformat.read(path, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "notebooks are saved without outputs"
    monkeypatch.setenv("DECCASADI_QUICK", "1")
    monkeypatch.setenv("DECCASADI_INPROCESS", "1")
    NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors


def _run(script, *args, tmp):
    env = {**os.environ, "MPLBACKEND": "Agg"}
    r = subprocess.run([sys.executable, str(ROOT / "problems" / script), "--quick", *args, "--out", str(tmp)],
                       capture_output=True, text=True, env=env, timeout=1800)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((tmp / "result.json").read_text())
    assert (tmp / "report.md").exists() and list(tmp.glob("*.png"))
    assert "provenance" in res and res["provenance"]["casadi"]
    return res


def test_six_subjects_script(tmp_path):
    res = _run("six_subjects.py", tmp=tmp_path)
    for s in res["subjects"].values():  # noisy data, the fit from the start set: near the noise floor
        assert min(min(v.values()) for v in s["vaf"].values()) > 0.95


def test_self_fit_script(tmp_path):
    res = _run("self_fit.py", tmp=tmp_path)
    ident = res["identifiability"]["identifiable"]
    assert ident
    for n in ident:  # noise-free: every parameter called identifiable is recovered within 1 %
        assert abs(res["relative_error"][n]) < 0.01, n


def test_sensitivity_script(tmp_path):
    res = _run("sensitivity.py", tmp=tmp_path)
    assert set(res["delta_vaf"]) >= {"m_t", "h_t", "j_ba"}
    # a 10 % change of a mass or a length changes the fit (it is not flat), by a few percent at most
    d = [abs(v) for p in res["delta_vaf"].values() for tag in p.values() for v in tag.values()]
    assert 0 < max(d) < 20


def test_recovery_script(tmp_path):
    res = _run("recovery.py", tmp=tmp_path)
    assert len(res["truths"]) == 2
    for t in res["truths"]:
        assert isinstance(t["periodic"], bool) and t["cycle_deviation"]["relative"] >= 0
        if t["converged"]:  # a converged noise-free fit: identifiable parameters within 1 %
            assert t["vaf_min"] > 0.999 and t["identifiable_within_1pct"], t


def test_coverage_script(tmp_path):
    res = _run("coverage.py", tmp=tmp_path)
    reps = res["replicates"]
    assert len(reps) == 3 and all(r["noise_source"] == "cycles" for r in reps if r.get("success"))
    # three replicates cannot measure coverage (the band is not judged, not vacuously met); each
    # interval is a real interval around its estimate
    assert res["summary"]["pairs_judged"] == 0 and res["summary"]["all_identifiable_in_90_98"] is None
    for r in reps:
        for k, c in r["cover"].items():
            assert c["rel_se"] > 0


def test_discovery_zoo_script(tmp_path):
    """The zoo's quick subset: a library effect at a random magnitude, an effect outside the
    library, and clean data — each must be answered right (named with its parameter within
    10 %; no library claim and the augmentation at the right entry point with the held-out
    error halved; nothing claimed)."""
    res = _run("discovery_zoo.py", tmp=tmp_path)
    cases = res["cases"]
    assert len(cases) == 3 and all(c.get("success") for c in cases)
    for c in cases:
        assert c["judged"]["right"], (c["truth_effect"], c["verdict"])
        # each case's discovery keeps its fits' journals (to trace it, and to resume inside it)
        assert (tmp_path / "cases" / f"{c['index']:02d}" / "base" / "starts.jsonl").stat().st_size > 0
    # a partial run is reported from its journal without running anything more
    lines = (tmp_path / "cases.jsonl").read_text().splitlines()
    (tmp_path / "cases.jsonl").write_text("\n".join(lines[:2]) + "\n")
    part = _run("discovery_zoo.py", "--resume", "--report-only", tmp=tmp_path)
    assert len(part["cases"]) == 2 and part["summary"]["cases"] == 2
    assert {c["index"] for c in part["cases"]} == {json.loads(x)["index"] for x in lines[:2]}


def test_discovery_inputs_script(tmp_path):
    """A zoo case on inputs the zoo does not use (two conditions, correlated measurement
    noise): the library effect is named with its parameter within 10 %."""
    res = _run("discovery_inputs.py", tmp=tmp_path)
    (c,) = res["cases"]
    assert c["success"] and c["judged"]["right"], c["verdict"]
    assert res["summary"]["right"] == 1.0


def test_heldout_spread_mc_script(tmp_path):
    """The Monte Carlo of the held-out condition's spread: per candidate the reported empirical SD
    of its held-out error less the base's is the one computed here from the draws' journal, the
    quoted spread is positive, the truth's model (force lag) predicts the held-out condition
    better than the base in every draw, and ``--resume`` keeps every draw (none drawn again)."""
    res = _run("heldout_spread_mc.py", tmp=tmp_path)
    lines = (tmp_path / "draws.jsonl").read_text().splitlines()
    recs = [json.loads(x) for x in lines]
    assert [r["draw"] for r in recs] == [1, 2, 3]
    for n in ("force_lag", "activation_lag"):
        m = res["models"][n]
        assert m["sd_difference"] == pytest.approx(np.std([r[n]["E_C"] - r["base"]["E_C"] for r in recs], ddof=1))
        assert m["quoted_spread_median"] > 0 and m["ratio_quoted_to_empirical"] > 0
    assert all(r["force_lag"]["E_C"] < r["base"]["E_C"] for r in recs)
    again = _run("heldout_spread_mc.py", "--resume", tmp=tmp_path)
    assert (tmp_path / "draws.jsonl").read_text().splitlines() == lines and again["models"] == res["models"]


def test_hessian_study_script(tmp_path):
    res = _run("hessian_study.py", tmp=tmp_path)
    assert res["runs"]


def test_freiburg_script(tmp_path, freiburg_dir):
    res = _run("freiburg_frf.py", "--data", str(freiburg_dir), tmp=tmp_path)
    people = res["people"]
    assert len(people) == 3 and all(p["success"] for p in people)
    for p in people:  # each fit explains more than the people's mean predicts, and stays below the ceiling + 0.03
        assert p["frf_vaf"] > p["loo_group_mean"] and not p["overfit"], p["subject"]
        assert p["heldout_frf_vaf"] > 0.5
    S = res["summary"]
    assert S["group_frf_vaf_before_closed"] > 0.9
    # each person against the *other* first-pass people (10 of them at --quick, the person among
    # them), every fitted parameter, with the person's own standard error from their fit
    for p in people:
        c = p["population_comparison"]
        assert set(c) == set(S["fitted"]["closed"]), p["subject"]
        assert all(v["n_others"] == 9 and np.isfinite(v["z"]) and v["se_theta"] > 0 for v in c.values())
        assert p["atypical"] == [w for w in p["atypical"] if w.split()[0] in c]
    assert S["closed"]["atypical"]["n"] == 3
    assert set(S["all"]) >= {"ceiling", "loo_group_mean", "other_amplitude", "frf_vaf_before", "frf_vaf_after",
                             "heldout_frf_vaf"}
    # the population test of the cubic ankle stiffness: each person's value is the median of the
    # *other* people's first-pass fits (never their own); a person whose value is the null (k3 = 0:
    # the effect's model is then the base) is counted, not tested; every person is one or the other

    first = [json.loads(line) for line in (tmp_path / "prior.jsonl").read_text().splitlines()]
    k3 = {r["subject"]: r["population_fits"]["ankle_stiffness_cubic"]["params"]["k3_a"] for r in first}
    loo = {p["subject"]: float(np.median([v for s, v in k3.items() if s != p["subject"]])) for p in people}
    pe = res["population_effects"]
    assert all(p["success"] for p in pe)
    assert {p["subject"] for p in pe} == {s for s, v in loo.items() if v != 0.0}
    for p in pe:
        assert p["values"]["k3_a"] == pytest.approx(loo[p["subject"]])
    cub = S["population_effects"]["closed"]["ankle_stiffness_cubic"]
    assert cub["n"] == len(pe) and cub["n"] + cub.get("n_at_null", 0) == 3


def test_freiburg_amplitude_scan_script(tmp_path, freiburg_dir):
    res = _run("freiburg_amplitude_scan.py", "--data", str(freiburg_dir), tmp=tmp_path)
    scan = res["scans"]["closed"]
    cands = scan["candidates"]
    assert {c["parameter"] for c in cands} | set(scan["failed"]) == {"g_fs", "g_ls", "kp_a"}
    red = [c["reduction"] for c in cands]
    assert red == sorted(red, reverse=True)  # ranked by the error removed
    for c in cands:  # a nested split can only remove error from the shared fit it starts from
        assert 0.0 <= c["p_adjusted"] <= 1.0 and c["p_adjusted"] >= c["p"]
        assert c["sse"] <= scan["shared"]["sse"] * (1 + 1e-9)
        assert c["reduction"] == pytest.approx(1 - c["sse"] / scan["shared"]["sse"])
    assert set(scan["significant"]) <= {c["parameter"] for c in cands}
    assert set(scan["indistinguishable"]) <= set(scan["significant"])
    m = scan["measured_gain_ratio"]["hip"]
    assert 1.0 < m < 1.6  # the data: smaller stimuli, larger relative sway below 0.4 Hz


def test_freiburg_amplitude_law_script(tmp_path, freiburg_dir):
    """A quick study, then the law on it: each person's 'before' is the study's own held-out
    prediction (recomputed, to 1e-6), the factors are learnt from the other people only."""
    study = tmp_path / "study"
    _run("freiburg_frf.py", "--data", str(freiburg_dir), "--no-discover", tmp=study)
    out = tmp_path / "law"
    res = _run("freiburg_amplitude_law.py", "--data", str(freiburg_dir), "--study", str(study), tmp=out)
    r = res["law"]["closed"]["g_ls"]
    people = {p["subject"]: p for p in json.loads((study / "result.json").read_text())["people"]}
    assert r["n"] == 3
    for s, v in r["people"].items():
        assert v["before"] == pytest.approx(people[s]["heldout_frf_vaf"], abs=1e-6)
    factors = [json.loads(line) for line in (out / "law_factors.jsonl").read_text().splitlines()]
    preds = [json.loads(line) for line in (out / "law_predictions.jsonl").read_text().splitlines()]

    for p in preds:  # the factor applied to a person is the median of the others' in that direction
        others = [f["factor"] for f in factors if f["subject"] != p["subject"] and (f["a"], f["b"]) == (p["a"], p["b"])]
        assert p["factor"] == pytest.approx(float(np.median(others)))
    assert not r["supported"]  # three people: no test (Wilcoxon needs six)
    # the screen "each person against the other people" on synthetic people made from one typical
    # first-pass person: g_ls halved, unchanged, doubled — its z must rise with the factor, and
    # the reference is the other real people (the template left out)
    pl = _run("freiburg_planted.py", "--data", str(freiburg_dir), "--study", str(study), tmp=tmp_path / "planted")
    recs = {r["factor"]: r for r in pl["people"]}
    assert set(recs) == {0.5, 1.0, 2.0} and all(r["success"] for r in recs.values())
    first = [json.loads(line) for line in (study / "prior.jsonl").read_text().splitlines()]
    assert all(v["n_others"] == len(first) - 1 for r in recs.values() for v in r["comparison"].values())
    z = [recs[f]["comparison"]["g_ls"]["z"] for f in (0.5, 1.0, 2.0)]
    assert z[0] < z[1] < z[2], z
    assert recs[2.0]["truth"]["g_ls"] == pytest.approx(2 * recs[1.0]["truth"]["g_ls"])
    # the null cases: every parameter not planted in each synthetic person (g_ls only in the control)
    null = {x["param"]: x for x in pl["summary"]["null"]}
    assert set(null) == set(recs[1.0]["comparison"]) and null["g_ls"]["n"] == 1
    assert all(x["n"] == 3 for p, x in null.items() if p != "g_ls")
    assert all(np.isfinite(x["error_mad"]) and 0 <= x["error_tail"] <= 1 for x in null.values())


@pytest.mark.parametrize("script,bad", [
    ("recovery.py", ["--truths", "0"]), ("coverage.py", ["--noise", "-1"]), ("discovery_zoo.py", ["--period", "0"]),
    ("freiburg_frf.py", ["--workers", "0"]), ("self_fit.py", ["--starts", "x"]),
])
def test_a_study_script_refuses_a_bad_number_before_any_work(tmp_path, script, bad):
    """Was: --truths 0 wrote an empty report; --noise -1 failed every replicate and still
    reported its coverage band as met."""
    r = subprocess.run([sys.executable, str(ROOT / "problems" / script), *bad, "--out", str(tmp_path / "run")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr[-2000:]
    assert r.stderr.startswith(f"{script}: error: argument {bad[0]}: ")
    assert "Traceback" not in r.stderr and not (tmp_path / "run").exists()


@pytest.mark.parametrize("script", sorted(p.name for p in (ROOT / "problems").glob("[!_]*.py")))
def test_every_study_script_ends_bad_input_in_one_line(tmp_path, script):
    """An output directory that cannot be made (here: under a file) is one line naming it and
    exit status 2 in every study script (it was a traceback in all but the Freiburg ones)."""
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    required = ["--study", str(tmp_path)] if script in ("freiburg_amplitude_law.py", "freiburg_planted.py") else []
    r = subprocess.run([sys.executable, str(ROOT / "problems" / script), "--quick", *required, "--out", str(blocker / "run")],
                       capture_output=True, text=True, timeout=300, env={**os.environ, "MPLBACKEND": "Agg"})
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr[-2000:]
    assert r.stderr.startswith(f"{script}: error: {blocker / 'run'}: output directory cannot be written")


def test_at_least_parses_numbers_at_or_above_a_bound():
    import argparse

    from deccasadi.args import at_least

    assert at_least(1)("3") == 3 and at_least(0.0, float)("0") == 0.0 and at_least(0.0, float, strict=True)("1e-3")
    for parse, text in ((at_least(1), "0"), (at_least(1), "1.5"), (at_least(0.0, float, strict=True), "0"),
                        (at_least(0.0, float), "nan"), (at_least(0.0, float), "-inf")):
        with pytest.raises(argparse.ArgumentTypeError):
            parse(text)


def _parsers_of_every_command(monkeypatch):
    """The CLI's subcommand parsers and every study script's parser (captured at parse_args:
    each script builds its parser inside ``main``)."""
    import argparse
    import importlib.util

    from deccasadi import args as A
    from deccasadi.cli import build_parser

    top = build_parser()
    sub = next(a for a in top._actions if isinstance(a, argparse._SubParsersAction))
    out = {f"deccasadi {name}": p for name, p in sub.choices.items()}

    class Captured(Exception):
        pass

    seen = {}

    def capture(self, argv=None, namespace=None):
        seen["parser"] = self
        raise Captured

    sys.path.insert(0, str(ROOT / "problems"))
    try:
        for path in sorted((ROOT / "problems").glob("[!_]*.py")):
            spec = importlib.util.spec_from_file_location(f"_script_{path.stem}", path)
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            with monkeypatch.context() as m, pytest.raises(Captured):
                m.setattr(A.ArgumentParser, "parse_args", capture)
                mod.main([])
            out[path.name] = seen.pop("parser")
    finally:
        sys.path.remove(str(ROOT / "problems"))
    return out


def test_every_option_of_every_command_says_what_it_is(monkeypatch):
    """`--help` of the CLI's commands and of every study script: each option has a help text
    (the study scripts' shared options come from ``args.study_options``, one wording)."""
    parsers = _parsers_of_every_command(monkeypatch)
    assert len([k for k in parsers if k.endswith(".py")]) == len(list((ROOT / "problems").glob("[!_]*.py")))
    missing = [f"{name} {a.option_strings[0]}" for name, p in parsers.items() for a in p._actions
               if a.option_strings and a.dest != "help" and not a.help]
    assert not missing, missing
    for name, p in parsers.items():
        if name.endswith(".py"):
            quick = next(a for a in p._actions if "--quick" in a.option_strings)
            assert quick.help.endswith("(the tests' setting)"), name


def test_every_study_script_runs_the_repository_package_not_an_installed_one(tmp_path):
    """A study script in problems/ is part of the repository: it must import the package beside
    it even when another ``deccasadi`` comes first on the path (an older install once ran the
    recovery study with stale code). A decoy package that refuses to be imported is put on
    PYTHONPATH; every script's ``--help`` must still work."""
    decoy = tmp_path / "deccasadi"
    decoy.mkdir()
    (decoy / "__init__.py").write_text("raise ImportError('the decoy deccasadi was imported')\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    bad = {}
    for script in sorted((ROOT / "problems").glob("[!_]*.py")):
        p = subprocess.run([sys.executable, str(script), "--help"], cwd=tmp_path, env=env, capture_output=True,
                           text=True, timeout=300)
        if p.returncode != 0 or "usage:" not in p.stdout:
            bad[script.name] = (p.stderr.strip().splitlines() or ["(no stderr)"])[-1]
    assert not bad, bad
