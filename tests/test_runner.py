"""Failures inside a run are recorded; an interrupted run resumes to the same result."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from deccasadi.fit.runner import read_journal, run_tasks


def _work(shared, i, p):
    if p == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    if p == "raise":
        raise RuntimeError("boom")
    return {"index": i, "success": True, "objective": float(i) * shared}


def test_dying_and_failing_workers_are_recorded_and_the_run_goes_on(tmp_path):
    tasks = [(0, "ok"), (1, "kill"), (2, "ok"), (3, "raise"), (4, "ok")]
    recs = sorted(run_tasks(_work, 2.0, tasks, workers=2, run_dir=tmp_path), key=lambda r: r["index"])
    assert [r["success"] for r in recs] == [True, False, True, False, True]
    assert "died" in recs[1]["reason"] and "-9" in recs[1]["reason"]
    assert "boom" in recs[3]["reason"]
    assert len(read_journal(tmp_path / "starts.jsonl")) == 5


def test_resume_skips_finished_tasks(tmp_path):
    run_tasks(_work, 1.0, [(0, "ok"), (1, "ok")], workers=1, run_dir=tmp_path)
    t0 = time.time()
    recs = run_tasks(_work, 1.0, [(0, "ok"), (1, "ok"), (2, "ok")], workers=1, run_dir=tmp_path, resume=True)
    assert sorted(r["index"] for r in recs) == [0, 1, 2]
    assert len(read_journal(tmp_path / "starts.jsonl")) == 3  # only task 2 was run and appended
    assert time.time() - t0 < 60


SCRIPT = r"""
import sys
sys.path.insert(0, {tests!r})
from conftest import small_problem
from deccasadi.model.parameters import ParameterSet
from deccasadi.fit.identify import fit

if __name__ == "__main__":
    truth = ParameterSet.from_preset("subject2")
    prob = small_problem(("g_fs", "g_ls"), truth)
    res = fit(prob, "ipopt", starts=4, seed=5, workers=1, run_dir=sys.argv[1], resume=len(sys.argv) > 2)
    print("RESULT", res.params["g_fs"], res.params["g_ls"], res.objective)
"""


def test_sigkill_part_way_then_resume_gives_the_uninterrupted_result(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(SCRIPT.format(tests=str(Path(__file__).parent)))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1])] + sys.path)}
    # the uninterrupted reference
    ref = subprocess.run([sys.executable, str(script), str(tmp_path / "ref")], capture_output=True, text=True, env=env)
    assert ref.returncode == 0, ref.stderr[-2000:]
    want = [ln for ln in ref.stdout.splitlines() if ln.startswith("RESULT")][0]
    # the interrupted run: killed with SIGKILL once two starts are in the journal
    run_dir = tmp_path / "run"
    p = subprocess.Popen([sys.executable, str(script), str(run_dir)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         env=env, start_new_session=True)
    journal = run_dir / "starts.jsonl"
    deadline = time.time() + 600
    while time.time() < deadline and len(read_journal(journal)) < 2 and p.poll() is None:
        time.sleep(0.2)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    n_done = len(read_journal(journal))
    assert 2 <= n_done < 4, f"{n_done} starts finished before the kill"
    # resume: finishes the remaining starts only, same final answer
    res = subprocess.run([sys.executable, str(script), str(run_dir), "resume"], capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    got = [ln for ln in res.stdout.splitlines() if ln.startswith("RESULT")][0]
    assert got == want
    recs = read_journal(journal)
    assert sorted(r["index"] for r in recs) == [0, 1, 2, 3]
    assert json.dumps(sorted(r["index"] for r in recs)) == "[0, 1, 2, 3]"
