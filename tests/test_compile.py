"""The compiled-Function cache: same numbers as CasADi's virtual machine, one library per Function."""
import casadi as ca
import numpy as np
import pytest

from deccasadi.sim.compile import compiled, have_compiler

pytestmark = pytest.mark.skipif(have_compiler() is None, reason="no C compiler")


def _fn(c):
    x = ca.SX.sym("x", 3)
    return ca.Function("cache_probe", [x], [ca.sin(x) * c + ca.sumsqr(x)])


def test_compiled_function_equals_the_interpreted_one(tmp_path, monkeypatch):
    monkeypatch.setenv("DECCASADI_CACHE", str(tmp_path))
    f = _fn(2.0)
    g = compiled(f)
    x = np.array([0.3, -1.2, 2.5])
    np.testing.assert_allclose(np.asarray(g(x)), np.asarray(f(x)), rtol=1e-14)
    assert len(list(tmp_path.rglob("*.so"))) == 1


def test_different_functions_with_one_name_get_different_libraries(tmp_path, monkeypatch):
    monkeypatch.setenv("DECCASADI_CACHE", str(tmp_path))
    a, b = compiled(_fn(2.0)), compiled(_fn(3.0))
    x = np.array([0.1, 0.2, 0.3])
    assert not np.allclose(np.asarray(a(x)), np.asarray(b(x)))
    assert len(list(tmp_path.rglob("*.so"))) == 2
    compiled(_fn(2.0))  # cached: no third library
    assert len(list(tmp_path.rglob("*.so"))) == 2


def test_the_time_blocked_on_builds_is_counted_once_per_build(tmp_path, monkeypatch):
    """A cold compile blocks for the gcc run (counted, and more than gcc's own start-up); the
    same Function again is loaded from the cache and adds nothing."""
    import time

    from deccasadi.sim.compile import compile_wait_s

    monkeypatch.setenv("DECCASADI_CACHE", str(tmp_path))
    w0, t0 = compile_wait_s(), time.perf_counter()
    compiled(_fn(5.0), key="probe-wait")
    waited, wall = compile_wait_s() - w0, time.perf_counter() - t0
    assert 0.01 < waited <= wall
    w1 = compile_wait_s()
    compiled(_fn(5.0), key="probe-wait")
    assert compile_wait_s() == w1


def test_an_explicit_key_names_the_library(tmp_path, monkeypatch):
    """A caller's key (hashed with the package source) replaces serialising the Function."""
    monkeypatch.setenv("DECCASADI_CACHE", str(tmp_path))
    compiled(_fn(2.0), key="probe-v1")
    compiled(_fn(2.0), key="probe-v1")
    compiled(_fn(2.0), key="probe-v2")
    assert len(list(tmp_path.rglob("*.so"))) == 2


def test_a_prefetched_build_is_the_one_compiled_waits_for(tmp_path, monkeypatch):
    """prefetch starts gcc in the background; compiled() of the same Function and key takes
    that build (no second process), and a build that fails leaves the interpreted Function."""
    import deccasadi.sim.compile as comp

    monkeypatch.setenv("DECCASADI_CACHE", str(tmp_path))
    started = []
    real = comp._start_build
    monkeypatch.setattr(comp, "_start_build", lambda *a: started.append(a[1]) or real(*a))
    f = _fn(4.0)
    comp.prefetch(f, key="probe-bg")
    assert len(started) == 1 and len(comp._PENDING) == 1
    comp.prefetch(f, key="probe-bg")  # already pending: nothing new
    g = comp.compiled(f, key="probe-bg")
    assert len(started) == 1 and not comp._PENDING and g.class_name() == "External"
    x = np.array([0.3, -1.2, 2.5])
    np.testing.assert_allclose(np.asarray(g(x)), np.asarray(f(x)), rtol=1e-14)
    comp.prefetch(f, key="probe-bg")  # cached: nothing new
    assert len(started) == 1
    # a compiler that fails: the interpreted Function comes back, nothing is left in the cache
    bad = _fn(5.0)
    comp.prefetch(bad, flags=("-this-flag-does-not-exist",), key="probe-bad")
    h = comp.compiled(bad, flags=("-this-flag-does-not-exist",), key="probe-bad")
    assert h is bad and len(list(tmp_path.rglob("*.so"))) == 1 and not list(tmp_path.rglob("*.c"))


def test_a_cache_that_cannot_be_written_falls_back_to_the_interpreted_function(tmp_path, monkeypatch):
    """A full disk while writing the C source: same numbers, no library, no exception."""
    import errno
    from pathlib import Path

    monkeypatch.setenv("DECCASADI_CACHE", str(tmp_path))
    real = Path.write_bytes

    def full(self, data):
        if self.suffix == ".c":
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", full)
    f = _fn(6.0)
    g = compiled(f, key="probe-full")
    assert g is f and not list(tmp_path.rglob("*.so"))


def test_a_keyed_library_depends_on_every_source_file_of_the_package(tmp_path, monkeypatch):
    """A library built from a key description is rebuilt when the model's code changes, not only
    the simulator's: an edit of the DEC controller (in a copy of the package) changes the digest
    the key is hashed with, and the digest covers every source file of the package."""
    import deccasadi
    from pathlib import Path

    from deccasadi.sim import compile as C

    root = Path(deccasadi.__file__).resolve().parent
    copy = tmp_path / "pkg" / "deccasadi"
    for f in root.rglob("*.py"):
        dst = copy / f.relative_to(root)
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(f.read_bytes())

    def digest():
        monkeypatch.setattr(C, "_SOURCE_DIGEST", None)
        monkeypatch.setattr(C, "__file__", str(copy / "sim" / "compile.py"))
        return C.source_digest()

    before = digest()
    with open(copy / "model" / "dec" / "closedloop.py", "a") as fh:
        fh.write("\n# an edit\n")
    assert digest() != before
    monkeypatch.undo()
    files = {f.relative_to(root).as_posix() for f in C.source_files()}
    assert files == {f.relative_to(root).as_posix() for f in root.rglob("*.py")}
