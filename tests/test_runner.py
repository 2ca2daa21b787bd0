"""Failures inside a run are recorded; an interrupted run resumes to the same result; faults
(a worker killed from outside, a full disk, a journal cut mid-write) are survived."""
import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deccasadi.fit.runner import read_journal, repair_journal, run_tasks


def _work(shared, i, p):
    if p == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    if p == "raise":
        raise RuntimeError("boom")
    if p == "slow":  # announce the worker's pid, then work long enough to be killed from outside
        Path(shared).parent.joinpath(f"pid{i}").write_text(str(os.getpid()))
        time.sleep(60)
    return {"index": i, "success": True, "objective": float(i)}


def _plus(shared, i, p):
    return {"index": i, "success": True, "objective": float(i) + shared["data"][1], "payload": p}


def test_dying_and_failing_workers_are_recorded_and_the_run_goes_on(tmp_path):
    tasks = [(0, "ok"), (1, "kill"), (2, "ok"), (3, "raise"), (4, "ok")]
    for persistent in (False, True):
        d = tmp_path / str(persistent)
        recs = sorted(run_tasks(_work, "x", tasks, workers=2, run_dir=d, persistent=persistent),
                      key=lambda r: r["index"])
        assert [r["success"] for r in recs] == [True, False, True, False, True]
        assert "died" in recs[1]["reason"] and "-9" in recs[1]["reason"]
        assert "boom" in recs[3]["reason"]
        assert sorted(r["index"] for r in read_journal(d / "starts.jsonl")) == [0, 1, 2, 3, 4]


def test_in_process_a_raising_task_is_recorded_and_the_run_goes_on(tmp_path, monkeypatch):
    """In-process (one worker, DECCASADI_INPROCESS=1, as inside a daemonic worker) a task that
    raises is a crashed record like in a worker process, journalled; the tasks after it run."""
    monkeypatch.setenv("DECCASADI_INPROCESS", "1")
    recs = run_tasks(_work, "x", [(0, "ok"), (1, "raise"), (2, "ok")], workers=1, run_dir=tmp_path)
    assert [r["success"] for r in recs] == [True, False, True]
    assert recs[1]["crashed"] and recs[1]["reason"] == "RuntimeError: boom"
    assert [r["index"] for r in read_journal(tmp_path / "starts.jsonl")] == [0, 1, 2]

    def interrupted(shared, i, p):
        if i == 1:
            raise KeyboardInterrupt
        return _work(shared, i, p)

    with pytest.raises(KeyboardInterrupt):  # an interrupt ends the run; what was done is kept
        run_tasks(interrupted, "x", [(0, "ok"), (1, "ok"), (2, "ok")], workers=1, run_dir=tmp_path / "b")
    assert [r["index"] for r in read_journal(tmp_path / "b" / "starts.jsonl")] == [0]


@pytest.mark.parametrize("persistent", [False, True])
def test_a_worker_killed_from_outside_fails_its_task_and_the_run_finishes(tmp_path, persistent):
    """SIGKILL sent by another process to the child (not the parent) while it works on a task."""
    import threading

    marker = tmp_path / "x"

    def killer():
        pidfile = tmp_path / "pid1"
        for _ in range(600):
            if pidfile.exists() and pidfile.read_text():
                os.kill(int(pidfile.read_text()), signal.SIGKILL)
                return
            time.sleep(0.05)

    th = threading.Thread(target=killer)
    th.start()
    recs = sorted(run_tasks(_work, str(marker), [(0, "ok"), (1, "slow"), (2, "ok")], workers=2,
                            persistent=persistent), key=lambda r: r["index"])
    th.join()
    assert [r["success"] for r in recs] == [True, False, True]
    assert "died" in recs[1]["reason"] and "-9" in recs[1]["reason"]


def test_resume_skips_finished_tasks(tmp_path):
    run_tasks(_work, "x", [(0, "ok"), (1, "ok")], workers=1, run_dir=tmp_path)
    before = (tmp_path / "starts.jsonl").read_text()
    recs = run_tasks(_work, "x", [(0, "ok"), (1, "ok"), (2, "ok")], workers=1, run_dir=tmp_path, resume=True)
    assert sorted(r["index"] for r in recs) == [0, 1, 2]
    after = (tmp_path / "starts.jsonl").read_text()
    assert after.startswith(before) and len(after.splitlines()) == 3  # only task 2 was run and appended


def test_resume_retries_crashed_tasks_but_keeps_ones_that_ran_and_failed(tmp_path):
    """A raise or a dead worker is a crash (tried again on resume); a task that returned
    success False (a start that did not converge) is a result and is kept."""
    def failed(shared, i, p):
        return {"index": i, "success": False, "reason": "not converged"}

    recs = run_tasks(_work, "x", [(0, "ok"), (1, "kill"), (2, "raise")], workers=1, run_dir=tmp_path)
    assert all(r.get("crashed") for r in recs if r["index"] in (1, 2)) and not recs[0].get("crashed")
    run_tasks(_work, "x", [(3, "ok")], workers=1, run_dir=tmp_path / "b")
    (tmp_path / "b" / "starts.jsonl").write_text(json.dumps(failed(None, 3, None)) + "\n")
    # the second run's tasks now succeed: 1 and 2 are rerun, 0 is not
    recs = run_tasks(_work, "x", [(0, "ok"), (1, "ok"), (2, "ok")], workers=1, run_dir=tmp_path, resume=True)
    assert sorted((r["index"], r["success"]) for r in recs) == [(0, True), (1, True), (2, True)]
    lines = [json.loads(x) for x in (tmp_path / "starts.jsonl").read_text().splitlines()]
    assert [r["index"] for r in lines] == [0, 1, 2, 1, 2]
    assert [r["index"] for r in read_journal(tmp_path / "starts.jsonl")] == [0, 1, 2, 1, 2]
    # a task that ran and failed stays failed on resume
    recs = run_tasks(_work, "x", [(3, "ok")], workers=1, run_dir=tmp_path / "b", resume=True)
    assert recs == [failed(None, 3, None)]


def test_a_journal_cut_mid_write_is_repaired_and_its_task_redone(tmp_path):
    run_tasks(_work, "x", [(0, "ok"), (1, "ok")], workers=1, run_dir=tmp_path)
    j = tmp_path / "starts.jsonl"
    full = j.read_text()
    j.write_text(full[:-7])  # the second record lost its end (no newline, unparsable)
    with pytest.warns(RuntimeWarning, match="incomplete"):
        recs = run_tasks(_work, "x", [(0, "ok"), (1, "ok"), (2, "ok")], workers=1, run_dir=tmp_path, resume=True)
    assert sorted(r["index"] for r in recs) == [0, 1, 2]
    lines = j.read_text().splitlines()
    assert [json.loads(ln)["index"] for ln in lines] == [0, 1, 2]  # every line whole, task 1 redone once
    assert repair_journal(j) == 0


def test_a_full_disk_while_journaling_is_one_line_and_the_journal_stays_readable(tmp_path, monkeypatch):
    """ENOSPC on the third journal write: one-line error naming the file; the journal holds the
    first two records, whole; --resume continues from there."""
    from deccasadi import jsonio
    from deccasadi.errors import InputError

    real = os.fsync
    calls = {"n": 0}

    def full_disk(fd):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd)

    monkeypatch.setattr(jsonio.os, "fsync", full_disk)
    with pytest.raises(InputError, match="starts.jsonl: cannot write \\(no space left on the device\\)"):
        run_tasks(_work, "x", [(0, "ok"), (1, "ok"), (2, "ok"), (3, "ok")], workers=1, run_dir=tmp_path)
    monkeypatch.setattr(jsonio.os, "fsync", real)
    assert [r["index"] for r in read_journal(tmp_path / "starts.jsonl")] == [0, 1]
    assert (tmp_path / "starts.jsonl").read_text().endswith("\n")
    recs = run_tasks(_work, "x", [(0, "ok"), (1, "ok"), (2, "ok"), (3, "ok")], workers=1, run_dir=tmp_path, resume=True)
    assert sorted(r["index"] for r in recs) == [0, 1, 2, 3]


def test_a_full_disk_in_the_cli_is_one_line_with_exit_status_2(tmp_path, monkeypatch, capsys):
    """A figure that cannot be written (ENOSPC) during ``deccasadi simulate`` + ``fit``: the CLI
    prints one line naming the file and exits with status 2; what was written before stays."""
    from deccasadi.cli import main

    trial = tmp_path / "t.csv"
    assert main(["simulate", "--condition", "low", "--cycles", "3", "--out", str(trial)]) == 0
    import matplotlib.figure

    def no_space(self, path, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", no_space)
    monkeypatch.setenv("DECCASADI_INPROCESS", "1")
    rc = main(["fit", str(trial), "--workers", "1", "--quiet", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "fit.png: cannot write (no space left on the device)" in err[0]
    assert read_journal(tmp_path / "run" / "starts.jsonl")  # the fit's journal survived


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
    assert sorted(r["index"] for r in read_journal(journal)) == [0, 1, 2, 3]


def test_a_resumed_journal_of_another_run_is_redone_not_read(tmp_path):
    """Task 1 of a run with other shared inputs, or with another payload at index 1, is not
    this run's task 1: redone with one warning (a later line wins); a record written before
    fingerprints existed is taken as it is; what ``identity`` leaves out (how to run, e.g.
    threads) does not count."""
    work = _plus
    run_tasks(work, {"data": [1.0, 2.0]}, [(0, "ok"), (1, "ok")], workers=1, run_dir=tmp_path)
    j = tmp_path / "starts.jsonl"
    assert all(":" in r["task_id"] for r in read_journal(j))
    with pytest.warns(RuntimeWarning, match=r"starts.jsonl: 2 record\(s\) written by another run \(the run's inputs"):
        recs = run_tasks(work, {"data": [1.0, 2.5]}, [(0, "ok"), (1, "ok")], workers=1, run_dir=tmp_path,
                         resume=True)
    assert sorted(r["objective"] for r in recs) == [2.5, 3.5]  # this run's, not the journal's 2.0, 3.0
    with pytest.warns(RuntimeWarning, match=r"1 record\(s\) written by another run \(the tasks' own inputs.*task 1"):
        recs = run_tasks(work, {"data": [1.0, 2.5]}, [(0, "ok"), (1, "other"), (2, "ok")], workers=1,
                         run_dir=tmp_path, resume=True)
    assert sorted((r["index"], r["payload"]) for r in recs) == [(0, "ok"), (1, "other"), (2, "ok")]
    n = len(j.read_text().splitlines())
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the same run resumed: no warning, nothing redone
        recs = run_tasks(work, {"data": [1.0, 2.5 + 1e-15]}, [(0, "ok"), (1, "other"), (2, "ok")], workers=1,
                         run_dir=tmp_path, resume=True)
    assert len(j.read_text().splitlines()) == n and len(recs) == 3
    old = tmp_path / "old"
    old.mkdir()
    (old / "starts.jsonl").write_text(json.dumps({"index": 0, "success": True, "objective": 7.0}) + "\n")
    recs = run_tasks(_work, "y", [(0, "ok"), (1, "ok")], workers=1, run_dir=old, resume=True)
    assert sorted(r["objective"] for r in recs) == [1.0, 7.0]  # 0 kept from the old journal, 1 run
    d = tmp_path / "threads"
    run_tasks(_work, {"labels": ["a"], "threads": 1}, [(0, "ok")], workers=1, run_dir=d, identity=["a"])
    (d / "starts.jsonl").write_text((d / "starts.jsonl").read_text().replace('"objective": 0.0', '"objective": 9.0'))
    recs = run_tasks(_work, {"labels": ["a"], "threads": 2}, [(0, "ok")], workers=1, run_dir=d, resume=True,
                     identity=["a"])
    assert recs[0]["objective"] == 9.0  # resumed, not rerun


def test_journalled_only_reports_this_runs_records_and_runs_nothing(tmp_path):
    """A partial report (``journalled_only``): this run's finished records; a crashed one, one
    written by another run and a task not in the journal are left out, and no task is run."""
    def never(shared, i, p):
        raise AssertionError("a task was run")

    shared = {"data": [1.0, 2.0]}
    run_tasks(_plus, shared, [(0, "ok"), (1, "ok")], workers=1, run_dir=tmp_path)
    j = tmp_path / "starts.jsonl"
    with j.open("a") as f:
        f.write(json.dumps({"index": 2, "success": False, "crashed": True, "reason": "x"}) + "\n")
    recs = run_tasks(never, shared, [(0, "ok"), (1, "ok"), (2, "ok"), (3, "ok")], run_dir=tmp_path,
                     journalled_only=True)
    assert sorted(r["index"] for r in recs) == [0, 1]
    with pytest.warns(RuntimeWarning, match="written by another run"):
        recs = run_tasks(never, {"data": [1.0, 3.0]}, [(0, "ok"), (1, "ok")], run_dir=tmp_path,
                         journalled_only=True)
    assert recs == []
    with pytest.raises(ValueError, match="needs a run_dir"):
        run_tasks(never, shared, [(0, "ok")], journalled_only=True)


def test_fingerprints_are_the_same_in_another_process_and_tell_values_apart(tmp_path):
    """Against an independent process with another string-hash seed (set and dict order,
    object addresses): equal values, equal fingerprints; a changed element, another one."""
    import numpy as np

    from deccasadi.fit.runner import fingerprint
    from deccasadi.model.parameters import ParameterSet

    code = ("import numpy as np; from deccasadi.fit.runner import fingerprint; "
            "from deccasadi.model.parameters import ParameterSet; "
            "v = {'b': {'x', 'y', 'z'}, ('a', 1.5): np.arange(4.0) + 1j, 'p': ParameterSet.from_preset('start'), "
            "'f': [1, 2.0, None, True]}; print(fingerprint(v))")
    path = os.pathsep.join([str(Path(__file__).parents[1])] + sys.path)
    outs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                           env={**os.environ, "PYTHONHASHSEED": str(seed), "PYTHONPATH": path}).stdout.strip()
            for seed in (1, 2)}
    v = {"f": [1, 2.0, None, True], "p": ParameterSet.from_preset("start"), ("a", 1.5): np.arange(4.0) + 1j,
         "b": {"z", "y", "x"}}
    assert outs == {fingerprint(v)}
    assert fingerprint(dict(v, f=[1, 2.0000000000000004, None, True])) == fingerprint(v)  # one ulp: the same
    loop = {"x": 1.0}
    loop["self"] = loop  # a cycle: fingerprinted, not a RecursionError
    assert fingerprint(loop) == fingerprint(loop) != fingerprint({"x": 1.0})
    changed = [dict(v, f=[1, 2.000001, None, True]), dict(v, b={"x", "y"}),
               dict(v, p=ParameterSet.from_preset("start").replace(kp_a=0.5)), dict(v, f=[1.0, 2.0, None, True])]
    assert len({fingerprint(c) for c in changed} | {fingerprint(v)}) == 5


def _nap(shared, i, p):
    time.sleep(p)
    return {"index": i, "success": True, "objective": float(i)}


@pytest.mark.parametrize("mode", ["fresh", "persistent", "inprocess"])
def test_no_task_starts_after_the_deadline_and_a_resumed_run_does_the_rest(tmp_path, monkeypatch, mode):
    """A deadline stops the run between tasks: the tasks begun finish and are journalled, the
    rest have no record (neither returned nor journalled), and resuming without the deadline
    runs exactly those."""
    if mode == "inprocess":
        monkeypatch.setenv("DECCASADI_INPROCESS", "1")
    workers = 1 if mode == "inprocess" else 2
    kw = dict(workers=workers, run_dir=tmp_path, persistent=mode == "persistent")
    tasks = [(i, 0.6) for i in range(6)]
    assert run_tasks(_nap, "x", tasks, deadline=time.time() - 1, **kw) == []
    assert read_journal(tmp_path / "starts.jsonl") == []
    t0 = time.time()
    recs = run_tasks(_nap, "x", tasks, deadline=time.time() + 0.3, **kw)
    # the first task(s) started before it (one per worker) and ran to their end, past it
    assert 1 <= len(recs) <= workers and time.time() - t0 >= 0.6
    assert sorted(r["index"] for r in read_journal(tmp_path / "starts.jsonl")) == sorted(r["index"] for r in recs)
    rest = run_tasks(_nap, "x", tasks, resume=True, **kw)
    assert sorted(r["index"] for r in rest) == list(range(6))
    assert len(read_journal(tmp_path / "starts.jsonl")) == 6  # the finished ones were not redone


@pytest.mark.parametrize("persistent", [False, True])
def test_an_unguarded_script_gets_one_line_on_the_main_guard_instead_of_hanging(tmp_path, persistent):
    """Worker processes are spawned, so they import the user's script: one that runs its fit at
    import (no ``if __name__ == "__main__":``) had each worker run the script again, and with a
    task larger than a pipe's buffer the parent blocked for good writing it to a worker that had
    died. Now the worker leaves at once and the parent says why; guarded, the same script runs."""
    (tmp_path / "mytasks.py").write_text("def work(shared, i, p):\n    return {'index': i, 'success': True, 'n': len(shared)}\n")
    body = ("from deccasadi.fit.runner import run_tasks\nfrom mytasks import work\n"
            f"recs = run_tasks(work, 'x' * 1_000_000, [(0, 1), (1, 2)], workers=2, persistent={persistent})\n"
            "print('ran', sorted(r['n'] for r in recs))\n")
    (tmp_path / "unguarded.py").write_text(body)
    guarded = "def main():\n" + "".join("    " + ln + "\n" for ln in body.splitlines()) + "if __name__ == '__main__':\n    main()\n"
    (tmp_path / "guarded.py").write_text(guarded)
    env = {**os.environ, "PYTHONPATH": str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    bad = subprocess.run([sys.executable, "unguarded.py"], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode != 0 and 'if __name__ == "__main__":' in bad.stderr.splitlines()[-1], bad.stderr[-2000:]
    good = subprocess.run([sys.executable, "guarded.py"], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=120)
    assert good.returncode == 0 and "ran [1000000, 1000000]" in good.stdout, good.stderr[-2000:]


@pytest.mark.parametrize("persistent", [False, True])
def test_a_worker_killed_while_starting_fails_its_task_and_the_run_goes_on(tmp_path, persistent):
    """A worker that dies before it has read its task (here: the first one to import the task's
    module exits with code 3) — not the unguarded-script case — is a crashed task like a worker
    killed during its task: recorded with the reason, the other tasks run."""
    (tmp_path / "dying.py").write_text(
        "import os, pathlib\n"
        f"_m = pathlib.Path({str(tmp_path / 'died')!r})\n"
        "if os.environ.get('RUN_PARENT', str(os.getpid())) != str(os.getpid()) and not _m.exists():\n"
        "    _m.write_text('x')\n    os._exit(3)\n"
        "def work(shared, i, p):\n    return {'index': i, 'success': True}\n")
    script = ("import sys\nfrom deccasadi.fit.runner import run_tasks\nfrom dying import work\n"
              "def main():\n"
              "    import os\n    os.environ['RUN_PARENT'] = str(os.getpid())\n"
              f"    recs = run_tasks(work, 'x' * 1_000_000, [(0, 1), (1, 2)], workers=1, persistent={persistent})\n"
              "    for r in sorted(recs, key=lambda r: r['index']):\n        print(r['index'], r['success'], r.get('reason'))\n"
              "if __name__ == '__main__':\n    main()\n")
    (tmp_path / "run.py").write_text(script)
    env = {**os.environ, "PYTHONPATH": str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    r = subprocess.run([sys.executable, "run.py"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.strip().splitlines()
    assert lines[0] == "0 False worker process died while starting (exit code 3)" and lines[1] == "1 True None", r.stdout


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (dead, not yet reaped by its new parent) counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


@pytest.mark.parametrize("persistent", [False, True])
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_workers_end_when_the_run_is_killed_from_outside(tmp_path, persistent, sig):
    """A study stopped with ``kill`` (SIGTERM skips Python's exit handlers, SIGKILL everything)
    left its daemonic workers solving at full CPU for the rest of their tasks. Now they end with
    the process that started them; the journal keeps what had finished."""
    (tmp_path / "slowtasks.py").write_text(
        "import os, pathlib, time\n"
        "def work(shared, i, p):\n"
        "    pathlib.Path(shared, f'pid{i}').write_text(str(os.getpid()))\n"
        "    time.sleep(60)\n    return {'index': i, 'success': True}\n")
    (tmp_path / "run.py").write_text(
        "from deccasadi.fit.runner import run_tasks\nfrom slowtasks import work\n"
        "if __name__ == '__main__':\n"
        f"    run_tasks(work, {str(tmp_path)!r}, [(0, 1), (1, 2), (2, 3)], workers=2, persistent={persistent},\n"
        f"              run_dir={str(tmp_path / 'run')!r})\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.Popen([sys.executable, "run.py"], cwd=tmp_path, env=env, stderr=subprocess.PIPE)
    pidfiles = [tmp_path / "pid0", tmp_path / "pid1"]
    t_end = time.time() + 120
    while time.time() < t_end and not all(f.exists() and f.read_text() for f in pidfiles) and p.poll() is None:
        time.sleep(0.1)
    assert p.poll() is None, p.stderr.read().decode()[-2000:]
    workers = [int(f.read_text()) for f in pidfiles]
    assert all(_alive(w) for w in workers)
    p.send_signal(sig)
    p.wait(timeout=30)
    t_end = time.time() + 15
    while time.time() < t_end and any(_alive(w) for w in workers):
        time.sleep(0.1)
    left = [w for w in workers if _alive(w)]
    for w in left:  # don't leave them to the rest of the suite
        os.kill(w, signal.SIGKILL)
    assert not left, f"workers {left} still running after the run's process got signal {sig.name}"
    assert not (tmp_path / "pid2").exists()  # no task started after the run ended
