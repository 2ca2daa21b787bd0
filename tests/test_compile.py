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


def test_an_explicit_key_names_the_library(tmp_path, monkeypatch):
    """A caller's key (hashed with the package source) replaces serialising the Function."""
    monkeypatch.setenv("DECCASADI_CACHE", str(tmp_path))
    compiled(_fn(2.0), key="probe-v1")
    compiled(_fn(2.0), key="probe-v1")
    compiled(_fn(2.0), key="probe-v2")
    assert len(list(tmp_path.rglob("*.so"))) == 2
