"""The benchmark's arithmetic: time to target, medians over repeats, speed ratios, lower bounds.

A fake clock and a fake method stand in for the fits, so the numbers are known exactly."""
import itertools

import pytest

from deccasadi import bench
from deccasadi.errors import FallError


class FakeProblem:
    """VAF of a history point = its "quality" entry; quality < 0 means the simulation falls."""

    fitted = ("a", "b")

    def evaluate(self, params):
        if params["a"] < 0:
            raise FallError("fell")
        q = params["a"]
        return {"vaf": {"low": {"LS": q, "TS": q + 1e-4}, "high": {"LS": q + 2e-4, "TS": q}}}


def test_time_to_target_is_the_first_history_point_reaching_the_target_everywhere():
    h = [(0.5, {"a": 0.9, "b": 1}), (1.0, {"a": -1, "b": 1}), (1.7, {"a": 0.9985, "b": 1}),
         (2.4, {"a": 0.9991, "b": 1}), (3.0, {"a": 0.99999, "b": 1})]
    assert bench._time_to_target(FakeProblem(), h) == 2.4  # 0.9985 misses 0.999 on LS/TS; the fall is skipped
    assert bench._time_to_target(FakeProblem(), h[:3]) is None


def test_run_method_reads_the_fake_clock_and_counts_parameters_within_1_and_5_percent(monkeypatch):
    truth = {"a": 1.0, "b": 2.0}

    def fake_run_start(ps, index, start, method, options):
        return {"params": {"a": 1.004, "b": 2.08}, "vaf": {"c": {"LS": 0.99995, "TS": 0.9999}},
                "history": [(0.2, {"a": 0.9, "b": 1}), (0.9, {"a": 0.99995, "b": 1})], "status": "ok",
                "converged": True, "n_simulations": 7, "iterations": 3}

    monkeypatch.setattr("deccasadi.fit.identify.run_start", fake_run_start)
    clock = itertools.count(start=10.0, step=4.5).__next__  # every reading 4.5 s later
    r = bench._run_method(None, FakeProblem(), truth, {}, "ipopt", {}, clock=clock)
    assert r["wall_s"] == 4.5 and r["time_to_target_s"] == 0.9
    assert r["within_1pct"] == 1 and r["within_5pct"] == 2 and r["max_param_error"] == pytest.approx(0.04)
    assert r["vaf"] == 0.9999


def _runs(ttts, walls=None):
    walls = walls or [10.0] * len(ttts)
    return [{"time_to_target_s": t, "wall_s": w, "vaf": 0.9999, "within_1pct": 20, "within_5pct": 22,
             "max_param_error": 0.01} for t, w in zip(ttts, walls)]


def test_speed_ratios_use_medians_and_name_the_best_peer():
    out = bench.summarize_methods({"ipopt": _runs([2.0, 3.0, 10.0]), "lsq_exact": _runs([4.0, 6.0, 5.0]),
                                   "lsq_fd": _runs([9.0, 12.0, 30.0]), "thesis": _runs([90.0])})
    assert out["time_to_target_ipopt_s"] == 3.0  # the median, not the mean
    assert out["speedup_vs_lsq_exact"] == pytest.approx(5.0 / 3.0, rel=1e-2)
    assert out["speedup_vs_thesis"] == 30.0
    assert out["best_peer"] == "lsq_exact" and out["speedup_vs_best_peer"] == out["speedup_vs_lsq_exact"]
    assert not out["speedup_vs_thesis_is_lower_bound"]


def test_a_peer_that_never_reaches_the_target_gives_a_lower_bound_from_its_wall_time():
    out = bench.summarize_methods({"ipopt": _runs([2.0]), "lsq_fd": _runs([None], [50.0]),
                                   "lsq_exact": _runs([None, 8.0], [40.0, 42.0])})
    assert out["reached_target_lsq_fd"] is False and out["speedup_vs_lsq_fd_is_lower_bound"]
    assert out["speedup_vs_lsq_fd"] == 25.0  # 50 s of wall time over 2 s
    # a method reaching the target in only some runs counts its wall times: a lower bound too
    assert out["speedup_vs_lsq_exact_is_lower_bound"] and out["time_to_target_lsq_exact_s"] == 41.0
    assert out["best_peer"] == "lsq_exact"
