"""Run independent tasks (fit starts, people, candidate effects) safely and resumably.

Each task runs in its own worker process, so a start that crashes its process
(a segfault in a solver, running out of memory) is recorded as failed with the
reason and the run goes on. Every finished task is appended at once to a journal
(one JSON line each, flushed and synced) in the run directory; ``resume=True``
skips the tasks already in the journal, so an interrupted run (even by SIGKILL)
continues where it stopped and ends with the same result; a task whose process crashed or
raised (marked ``crashed`` in its record, unlike a start that ran and did not converge) is
tried again on resume, since the crash may have been the machine's or a bug since fixed. With
``executor="dask"`` the same tasks go to a Dask distributed cluster through its
futures interface (``Client.submit`` / ``as_completed``); the journal works the same.

Every record carries ``task_id``, the fingerprint of what the task computes (the run's shared
inputs and the task's own, see :func:`fingerprint`); a resumed record whose fingerprint is not
its task's (a journal of a run with other data, people, candidates or settings in the same
RUN_DIR: task 3 would otherwise be read as this run's task 3) is redone, with one warning, never
read as this run's.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from multiprocessing.connection import wait
from pathlib import Path

import numpy as np

__all__ = ["run_tasks", "read_journal", "repair_journal", "fingerprint", "labelled", "past_deadline", "deadline_after",
           "budget_words"]


_MANTISSA_BITS = 33  # about 10 significant digits


def _rounded(a):
    """Floats (real or complex) as doubles rounded to ``_MANTISSA_BITS`` bits of mantissa: a
    value recomputed with rounding noise in its last bits (a fit in another process, an array
    summed at another alignment) fingerprints as the value it is."""
    a = np.asarray(a)
    parts = (a.real, a.imag) if a.dtype.kind == "c" else (a,)
    out = []
    for x in parts:
        m, e = np.frexp(np.asarray(x, float))
        out.append(np.ldexp(np.round(m * 2.0 ** _MANTISSA_BITS) / 2.0 ** _MANTISSA_BITS, e))
    return np.ascontiguousarray(np.stack(out) if len(out) > 1 else out[0])


def _feed(h, o, _open=frozenset()):
    """Feed a canonical encoding of ``o`` to the hash ``h``: equal values give equal bytes in
    any process (dict and set order, string hashing and object addresses play no part).
    ``_open``: the ids of the containers being fed; one met again inside itself (a cycle) is
    fed as a marker."""
    if isinstance(o, (dict, list, tuple, set, frozenset)) or hasattr(o, "__dict__"):
        if id(o) in _open:
            h.update(b"cycle;")
            return
        _open = _open | {id(o)}
    if o is None or isinstance(o, (bool, str, bytes)):
        h.update(f"{type(o).__name__}:{o!r};".encode())
    elif isinstance(o, (int, np.integer)):
        h.update(f"i:{int(o)};".encode())
    elif isinstance(o, (float, np.floating, complex, np.complexfloating)):
        h.update(b"f:" + _rounded(o).tobytes())
    elif isinstance(o, np.ndarray) and o.dtype != object:
        h.update(f"a:{o.dtype.kind}{o.shape};".encode())
        h.update(_rounded(o).tobytes() if o.dtype.kind in "fc" else np.ascontiguousarray(o).tobytes())
    elif isinstance(o, dict):
        h.update(f"d{len(o)}:".encode())
        for kd, v in sorted(((fingerprint(k), v) for k, v in o.items()), key=lambda t: t[0]):
            h.update(kd.encode())
            _feed(h, v, _open)
    elif isinstance(o, (set, frozenset)):
        h.update(f"s{len(o)}:".encode() + "".join(sorted(fingerprint(x) for x in o)).encode())
    elif isinstance(o, (list, tuple, np.ndarray)):
        h.update(f"l{len(o)}:".encode())
        for x in o:
            _feed(h, x, _open)
    elif isinstance(o, os.PathLike):
        h.update(f"p:{os.fspath(o)};".encode())
    elif dataclasses.is_dataclass(o) and not isinstance(o, type):
        h.update(f"o:{type(o).__qualname__}:".encode())
        _feed(h, {f.name: getattr(o, f.name) for f in dataclasses.fields(o)}, _open)
    elif callable(o) and hasattr(o, "__qualname__"):  # a function or a class: its name
        h.update(f"n:{getattr(o, '__module__', '')}.{o.__qualname__};".encode())
    elif hasattr(o, "__dict__"):
        h.update(f"o:{type(o).__qualname__}:".encode())
        _feed(h, vars(o), _open)
    else:
        r = repr(o)
        h.update(f"r:{type(o).__qualname__}:{'' if ' at 0x' in r else r};".encode())


def fingerprint(obj) -> str:
    """A short digest of ``obj``'s value (numbers, strings, arrays, dicts, lists, sets,
    dataclasses and plain objects, recursively), the same in every process and session;
    floats count to about 10 significant digits (:func:`_rounded`)."""
    h = hashlib.sha1()
    _feed(h, obj)
    return h.hexdigest()[:16]


def read_journal(path) -> list:
    """Records of a journal; a last line cut off by a kill is ignored (see :func:`repair_journal`)."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a partial line written when the process was killed
    return out


def repair_journal(path) -> int:
    """Cut a journal back to its last complete line (a record that parses, ending in a newline),
    so that appends continue on a line of their own; warns, naming the file and what was cut.
    Returns the number of bytes removed."""
    import warnings

    path = Path(path)
    if not path.exists():
        return 0
    data = path.read_bytes()
    good = 0
    pos = 0
    while pos < len(data):
        nl = data.find(b"\n", pos)
        if nl < 0:
            break
        line = data[pos:nl].strip()
        if line:
            try:
                json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                break
        good = nl + 1
        pos = nl + 1
    cut = len(data) - good
    if cut:
        with open(path, "r+b") as fh:
            fh.truncate(good)
        warnings.warn(f"{path}: the last line was incomplete ({cut} bytes, cut mid-write); it is dropped and its "
                      "task will be redone", RuntimeWarning, stacklevel=3)
    return cut


def _append(path, rec):
    from ..jsonio import append_line

    append_line(path, rec)


def _call(fn, shared, index, payload, args, catch=BaseException):
    """One task's record; a task that raises (the task functions record their own failures,
    so this is a bug or an unforeseen input) gets a crashed record naming the exception
    instead of ending the run and the other tasks with it."""
    try:
        return fn(shared, index, payload, *args)
    except catch as e:
        return _crashed(index, f"{type(e).__name__}: {e}"[:300])


#: a worker's exit code when it finds itself importing the user's unguarded script (below)
BOOTSTRAP_EXIT = 86
STARTUP_HINT = ("a worker process died while starting (exit code {code}); if this runs from a script, guard the "
                "script's work with `if __name__ == \"__main__\":` — the worker processes import the script "
                "(Python's spawn start method)")


def _die_with_parent(parent: int):
    """A worker ends when the process that started it does, however that one ends. A daemonic
    worker is otherwise ended only by the parent's exit handlers, which SIGTERM and SIGKILL skip:
    a study stopped with ``kill`` left its workers solving at full CPU for the rest of their task.
    On Linux the kernel sends the worker SIGTERM when its parent dies (``PR_SET_PDEATHSIG``; a
    solver that holds the GIL cannot stop a thread from noticing); elsewhere a thread looks
    once a second. A parent already gone before this ran is caught by the pid check."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    else:
        def watch():
            while os.getppid() == parent:
                time.sleep(1.0)
            os._exit(1)

        threading.Thread(target=watch, daemon=True).start()
    if os.getppid() != parent:
        os._exit(1)


def _child(conn, fn, args, parent=None):
    if parent is not None:
        _die_with_parent(parent)
    # the task comes through the pipe, not in the process' arguments: a spawn payload larger than
    # the pipe's buffer blocks the parent for good if the child dies before reading it
    shared, index, payload = conn.recv()
    conn.send(_call(fn, shared, index, payload, args))
    conn.close()


def _send_task(conn, proc, obj) -> bool:
    """Hand a started worker its task: True if it took it. A worker that left because it was
    importing an unguarded script stops the run with one line (every worker would); one dead
    for another reason (killed) before it read its task: False, and that task is recorded as
    crashed, as for a worker killed during its task."""
    try:
        conn.send(obj)
        return True
    except (BrokenPipeError, EOFError, OSError):
        proc.join(timeout=5)
        if proc.exitcode == BOOTSTRAP_EXIT:
            from ..errors import InputError

            raise InputError(STARTUP_HINT.format(code=proc.exitcode)) from None
        return False


def labelled(records, tasks, names):
    """``records`` with their task's labels (``names`` of the payload's leading items, None
    skipping one) where a record lacks them: a task whose worker died has a record of its index
    alone, and callers group records by those labels."""
    payloads = dict(tasks)
    for r in records:
        p = payloads.get(r.get("index"))
        if p is not None:
            for k, v in zip(names, p):
                if k is not None:
                    r.setdefault(k, v)
    return records


def deadline_after(max_time, where: str):
    """The deadline (``time.time()``) of a time budget of ``max_time`` s from now; None for
    None; anything but a positive number is an InputError naming ``where``."""
    if max_time is None:
        return None
    if isinstance(max_time, bool) or not isinstance(max_time, (int, float)) or not (math.isfinite(max_time) and max_time > 0):
        from ..errors import InputError

        raise InputError(f"{where}: max_time must be a positive number of seconds, got {max_time!r}")
    return time.time() + float(max_time)


def budget_words(max_time, not_run) -> str:
    """"the time budget (… s) ran out before …": what a budget of ``max_time`` s left unrun
    (``not_run``, a list of phrases), as the results of fit-frf and discover say it."""
    return f"the time budget ({max_time:g} s) ran out before " + " and ".join(not_run)


def past_deadline(deadline) -> bool:
    """Is the time ``deadline`` (``time.time()``; None: none) reached?"""
    return deadline is not None and time.time() >= deadline


def _crashed(index, reason, **extra):
    """The record of a task that did not run to its end (an exception, a dead worker)."""
    return {"index": index, "success": False, "crashed": True, "reason": reason, **extra}


def run_tasks(fn, shared, tasks, *args, workers=1, run_dir=None, resume=False, progress=False, executor="local",
              scheduler=None, label="tasks", journal="starts.jsonl", persistent=False, identity=None,
              journalled_only=False, deadline=None) -> list:
    """Run ``fn(shared, index, payload, *args)`` for each ``(index, payload)`` in ``tasks``.

    ``persistent``: the local workers live for the whole run and take task after task (for
    many short tasks that share costly set-up, e.g. the Freiburg people: a worker keeps what
    it built); a worker that dies fails its current task and is replaced. Otherwise every
    task gets a fresh process.
    ``identity``: what the run's tasks depend on besides their payloads, fingerprinted into
    every record's ``task_id`` (default ``shared``; a caller whose ``shared`` or ``args`` hold
    how to run rather than what to compute, e.g. a thread count, passes the rest). On resume a
    journalled record whose ``task_id`` is not its task's is redone (one warning naming the
    journal, how many and an example); a record without one (a journal written before
    fingerprints) is taken as it is.
    ``journalled_only``: return this run's records in the journal (``run_dir``, resumed) and run
    nothing — a partial report that never starts a task (crashed and foreign records are left out).
    ``deadline``: a time (``time.time()``) after which no further task is started; a task begun
    runs to its end (with Dask, where every task is submitted at once, the tasks unfinished when
    one finishes past it are cancelled). A task not run has no record — neither returned nor
    journalled — so a resumed run does it.
    Returns the list of records (dicts with at least ``index`` and ``success``).
    """
    if journalled_only:
        if run_dir is None:
            raise ValueError("run_tasks: journalled_only needs a run_dir")
        resume = True
    jpath = None
    done = {}
    task_ids = {}  # fingerprints, for a journal only
    if run_dir is not None:
        from ..data.io import ensure_writable_dir

        run_id = fingerprint(shared if identity is None else identity)
        task_ids = {i: f"{run_id}:{fingerprint(p)}" for i, p in tasks}

        ensure_writable_dir(run_dir)
        jpath = Path(run_dir) / journal
        if resume:
            repair_journal(jpath)
            for r in read_journal(jpath):  # a later line of the same task wins
                if r.get("crashed"):
                    done.pop(r.get("index"), None)  # crashed: try it again
                else:
                    done[r.get("index")] = r
            _drop_foreign(jpath, done, task_ids)
        elif jpath.exists():
            jpath.unlink()
    todo = [(i, p) for i, p in tasks if i not in done]
    records = [done[i] for i, _ in tasks if i in done]
    if journalled_only:
        return records
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(tasks), initial=len(records), desc=label, unit="task", dynamic_ncols=True)

    def finish(rec):
        if rec.get("index") in task_ids:
            rec["task_id"] = task_ids[rec["index"]]
        records.append(rec)
        if jpath is not None:
            _append(jpath, rec)
        if bar is not None:
            ok = sum(1 for r in records if r.get("success"))
            obj = rec.get("objective")
            bar.set_postfix_str(f"#{rec['index']} {'ok' if rec.get('success') else 'FAILED'}"
                                + (f" E={obj:.3g}" if isinstance(obj, float) else "") + f" | ok {ok}/{len(records)}")
            bar.update(1)

    try:
        if executor == "dask":
            _run_dask(fn, shared, todo, args, scheduler, finish, deadline)
        elif executor == "local":
            import multiprocessing as mp

            if getattr(mp.current_process(), "_inheriting", False):
                # a spawned worker importing a script that runs its work unguarded: leave quietly
                # (the parent names the cause) instead of starting workers of its own
                raise SystemExit(BOOTSTRAP_EXIT)
            # a worker's own tasks run in it: a daemonic process cannot start children
            if mp.current_process().daemon or (workers <= 1 and os.environ.get("DECCASADI_INPROCESS") == "1"):
                for i, p in todo:  # an interrupt (Ctrl-C) still ends the run: the journal keeps what is done
                    if past_deadline(deadline):
                        break
                    finish(_call(fn, shared, i, p, args, catch=Exception))
            elif persistent:
                _run_pool(fn, shared, todo, args, max(1, int(workers)), finish, deadline)
            else:
                _run_local(fn, shared, todo, args, max(1, int(workers)), finish, deadline)
        else:
            from ..errors import InputError

            raise InputError(f"--executor must be 'local' or 'dask', got {executor!r}")
    finally:
        if bar is not None:
            bar.close()
    return records


def _drop_foreign(jpath, done, task_ids):
    """Journalled records whose ``task_id`` is not their task's were written by another run:
    dropped from ``done`` (so their tasks are redone and appended; a later line wins), with one
    warning naming the journal, how many and what differed."""
    import warnings

    foreign = {i: r["task_id"] for i, r in done.items()
               if r.get("task_id") is not None and task_ids.get(i) is not None and r["task_id"] != task_ids[i]}
    if not foreign:
        return
    run_differs = any(t.split(":")[0] != task_ids[i].split(":")[0] for i, t in foreign.items())
    what = "the run's inputs (data, settings)" if run_differs else "the tasks' own inputs"
    for i in foreign:
        del done[i]
    warnings.warn(f"{jpath}: {len(foreign)} record(s) written by another run ({what} differ from this run's, e.g. "
                  f"task {min(foreign)}): redone, not read as this run's", RuntimeWarning, stacklevel=3)


_BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


class _worker_env:
    """BLAS threads per worker: the cores divided among the workers (unless the user set
    them). Without it every worker's OpenBLAS starts a thread per core, and with two workers
    on two cores the small dense solves of the FRF fits ran 5–15× slower (spinning threads)."""

    def __init__(self, workers):
        self.n = str(max(1, (os.cpu_count() or 1) // max(1, workers)))

    def __enter__(self):
        self.old = {k: os.environ.get(k) for k in _BLAS_VARS}
        for k in _BLAS_VARS:
            os.environ.setdefault(k, self.n)

    def __exit__(self, *exc):
        for k, v in self.old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _run_local(fn, shared, todo, args, workers, finish, deadline=None):
    with _worker_env(workers):
        _run_local_(fn, shared, todo, args, workers, finish, deadline)


def _run_local_(fn, shared, todo, args, workers, finish, deadline=None):
    ctx = mp.get_context("spawn")
    queue = list(todo)
    active = {}  # connection -> (process, index, started)
    while queue or active:
        if past_deadline(deadline):
            queue = []  # no further task starts; the active ones run to their end
        while queue and len(active) < workers:
            i, p = queue.pop(0)
            r, w = ctx.Pipe(duplex=True)
            proc = ctx.Process(target=_child, args=(w, fn, args, os.getpid()), daemon=True)
            proc.start()
            w.close()
            if not _send_task(r, proc, (shared, i, p)):
                r.close()
                finish(_crashed(i, f"worker process died while starting (exit code {proc.exitcode})"))
                continue
            active[r] = (proc, i, time.perf_counter())
        ready = wait(list(active) + [a[0].sentinel for a in active.values()], timeout=1.0)
        for conn in list(active):
            proc, i, t0 = active[conn]
            rec = None
            if conn in ready or proc.sentinel in ready:
                if conn.poll():
                    try:
                        rec = conn.recv()
                    except EOFError:
                        rec = None
                elif proc.is_alive():
                    continue
                proc.join(timeout=5)
                if rec is None:
                    rec = _crashed(i, f"worker process died (exit code {proc.exitcode})",
                                   wall_s=time.perf_counter() - t0)
                conn.close()
                del active[conn]
                finish(rec)


def _pool_worker(conn, fn, args, parent=None):
    """A persistent worker: the shared data first, then (index, payload) in, record out, until None."""
    if parent is not None:
        _die_with_parent(parent)
    try:
        shared = conn.recv()
    except EOFError:
        return
    while True:
        try:
            job = conn.recv()
        except EOFError:
            return
        if job is None:
            return
        index, payload = job
        conn.send(_call(fn, shared, index, payload, args))


def _run_pool(fn, shared, todo, args, workers, finish, deadline=None):
    with _worker_env(workers):
        _run_pool_(fn, shared, todo, args, workers, finish, deadline)


def _run_pool_(fn, shared, todo, args, workers, finish, deadline=None):
    ctx = mp.get_context("spawn")
    queue = list(todo)
    idle, busy = [], {}  # busy: connection -> (process, index, started)

    def spawn():
        a, b = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=_pool_worker, args=(b, fn, args, os.getpid()), daemon=True)
        proc.start()
        b.close()
        if _send_task(a, proc, shared):
            return a, proc
        a.close()
        return None, proc

    try:
        while queue or busy:
            if past_deadline(deadline):
                queue = []
            while queue and len(busy) < workers:
                conn, proc = idle.pop() if idle else spawn()
                i, p = queue.pop(0)
                if conn is None:  # the new worker died before it took the shared data
                    finish(_crashed(i, f"worker process died while starting (exit code {proc.exitcode})"))
                    continue
                conn.send((i, p))
                busy[conn] = (proc, i, time.perf_counter())
            ready = wait(list(busy) + [b[0].sentinel for b in busy.values()], timeout=1.0)
            for conn in list(busy):
                proc, i, t0 = busy[conn]
                if conn not in ready and proc.sentinel not in ready:
                    continue
                rec = None
                try:
                    if conn.poll():
                        rec = conn.recv()
                    elif proc.is_alive():
                        continue
                except (EOFError, OSError):  # the worker's end closed: it died
                    rec = None
                del busy[conn]
                if rec is None:  # the worker died with this task: record it, replace the worker
                    proc.join(timeout=5)
                    rec = _crashed(i, f"worker process died (exit code {proc.exitcode})",
                                   wall_s=time.perf_counter() - t0)
                    conn.close()
                else:
                    idle.append((conn, proc))
                finish(rec)
    finally:
        for conn, proc in idle + [(c, b[0]) for c, b in busy.items()]:
            try:
                conn.send(None)
            except (OSError, ValueError):
                pass
            proc.join(timeout=2)
            if proc.is_alive():
                proc.kill()


def _run_dask(fn, shared, todo, args, scheduler, finish, deadline=None):
    from dask.distributed import Client, as_completed

    if past_deadline(deadline):  # as with local workers: nothing starts after it
        return
    # an address (or a cluster object) of a running scheduler; without one, a local cluster
    client = Client(scheduler) if scheduler else Client(processes=True)
    try:
        futs = {client.submit(fn, shared, i, p, *args, pure=False, key=f"deccasadi-{i}-{time.time_ns()}"): i
                for i, p in todo}
        pending = set(futs)
        for fut in as_completed(futs):
            i = futs[fut]
            pending.discard(fut)
            try:
                rec = fut.result()
            except Exception as e:  # a killed worker, a lost connection
                rec = _crashed(i, f"dask: {type(e).__name__}: {e}"[:300])
            finish(rec)
            if past_deadline(deadline) and pending:  # the rest are not waited for: no record, redone on resume
                client.cancel(list(pending))
                break
    finally:
        client.close()  # closes our connection; a cluster given by address keeps running
