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
