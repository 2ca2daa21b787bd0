"""The cluster executor: the same multistart run through a Dask LocalCluster."""
import pytest

from deccasadi.model.parameters import ParameterSet

distributed = pytest.importorskip("dask.distributed")


def test_multistart_on_a_local_dask_cluster(make_small_problem, tmp_path):
    truth = ParameterSet.from_preset("subject2")
    prob = make_small_problem(("g_fs", "g_ls"), truth)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        res = prob.fit("ipopt", starts=2, seed=4, executor="dask", scheduler=cl.scheduler_address, run_dir=tmp_path)
    assert res.success and len(res.starts) == 2
    assert all(s["success"] for s in res.starts)
    # the same starts as the local executor would draw, and every start journaled
    assert [s["start"] for s in res.starts] == prob.starts(2, seed=4)
    assert len((tmp_path / "starts.jsonl").read_text().splitlines()) == 2
    for k in ("g_fs", "g_ls"):
        assert abs(res.params[k] / truth[k] - 1) < 1e-3


def _nap(shared, i, p):
    import time

    time.sleep(p)
    return {"index": i, "success": True, "objective": float(i)}


def test_on_dask_no_task_is_waited_for_after_the_deadline_and_a_resumed_run_does_the_rest(tmp_path):
    """Dask gets every task at once: past the deadline nothing is submitted; once a task finishes
    past it, the unfinished ones are cancelled — no record, no journal line — and resuming
    without it runs exactly those."""
    import time

    from deccasadi.fit.runner import read_journal, run_tasks

    tasks = [(i, 0.5) for i in range(8)]
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cl:
        kw = dict(executor="dask", scheduler=cl.scheduler_address, run_dir=tmp_path)
        assert run_tasks(_nap, None, tasks, deadline=time.time() - 1, **kw) == []
        recs = run_tasks(_nap, None, tasks, deadline=time.time() + 0.2, **kw)
        assert 1 <= len(recs) <= 2  # the first to finish (with its twin on the other thread)
        assert sorted(r["index"] for r in read_journal(tmp_path / "starts.jsonl")) == sorted(r["index"] for r in recs)
        rest = run_tasks(_nap, None, tasks, resume=True, **kw)
    assert sorted(r["index"] for r in rest) == list(range(8))
    assert len(read_journal(tmp_path / "starts.jsonl")) == 8
