"""The TMT plant against an independent Lagrangian derivation, energy and linearization."""
import numpy as np
import pytest
import sympy as sp

from deccasadi.model import plant
from deccasadi.model.body import Body


def _lagrange_accelerations(body):
    """Equations of motion from the Lagrangian, derived with sympy (independent of the TMT code).

    Generalised forces from virtual work of the joint torques and the horizontal forces
    at their points of application, and of the inertial force of a translating base.
    """
    LS, TS, w1, w2, a1, a2 = sp.symbols("LS TS w1 w2 a1 a2")
    Ta, Th, Fh, Fs, ab = sp.symbols("Ta Th Fh Fs ab")
    t = sp.symbols("t")
    q1, q2 = sp.Function("q1")(t), sp.Function("q2")(t)
    b = {k: sp.Float(getattr(body, k)) for k in plant.PLANT_BODY}
    xl, yl = b["h_l"] * sp.sin(q1), b["h_l"] * sp.cos(q1)
    xt = b["l_l"] * sp.sin(q1) + b["h_t"] * sp.sin(q2)
    yt = b["l_l"] * sp.cos(q1) + b["h_t"] * sp.cos(q2)
    v2 = lambda x, y: sp.diff(x, t) ** 2 + sp.diff(y, t) ** 2  # noqa: E731
    T = (sp.Rational(1, 2) * b["m_l"] * v2(xl, yl) + sp.Rational(1, 2) * b["j_l"] * sp.diff(q1, t) ** 2
         + sp.Rational(1, 2) * b["m_t"] * v2(xt, yt) + sp.Rational(1, 2) * b["j_t"] * sp.diff(q2, t) ** 2)
    V = b["g"] * (b["m_l"] * yl + b["m_t"] * yt)
    Lg = T - V
    # virtual work: δW = Ta δq1 + Th (δq2 - δq1) + Fh δx_hip + Fs δx_shoulder - ab (m_l δx_l + m_t δx_t)
    x_hip = b["l_l"] * sp.sin(q1)
    x_sh = b["l_l"] * sp.sin(q1) + b["h_s"] * sp.sin(q2)
    Q = []
    for qi in (q1, q2):
        Qi = (Ta * sp.diff(q1, qi) + Th * (sp.diff(q2, qi) - sp.diff(q1, qi)) + Fh * sp.diff(x_hip, qi)
              + Fs * sp.diff(x_sh, qi) - ab * (b["m_l"] * sp.diff(xl, qi) + b["m_t"] * sp.diff(xt, qi)))
        Q.append(Qi)
    eqs = [sp.diff(sp.diff(Lg, sp.diff(qi, t)), t) - sp.diff(Lg, qi) - Qi for qi, Qi in zip((q1, q2), Q)]
    subs = {sp.diff(q1, t, 2): a1, sp.diff(q2, t, 2): a2}
    eqs = [e.subs(subs) for e in eqs]
    subs = {sp.diff(q1, t): w1, sp.diff(q2, t): w2}
    eqs = [e.subs(subs).subs({q1: LS, q2: TS}) for e in eqs]
    sol = sp.solve(eqs, [a1, a2], dict=True)[0]
    return sp.lambdify((LS, TS, w1, w2, Ta, Th, Fh, Fs, ab), [sol[a1], sol[a2]], "numpy")


@pytest.fixture(scope="module")
def lagrange(body=None):
    body = Body.winter(1.75, 80.0)
    return body, _lagrange_accelerations(body)


def test_tmt_matches_lagrange_at_random_states(lagrange):
    body, f = lagrange
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(-0.6, 0.6, 2)
        qd = rng.uniform(-2, 2, 2)
        Ta, Th = rng.uniform(-150, 150, 2)
        Fh, Fs = rng.uniform(-60, 60, 2)
        ab = rng.uniform(-2, 2)
        got = plant.accelerations(q, qd, Ta, Th, Fh, Fs, body, base_accel=ab)
        want = np.array(f(*q, *qd, Ta, Th, Fh, Fs, ab), dtype=float)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def test_vectorised_call_agrees_with_scalar(lagrange):
    body, _ = lagrange
    rng = np.random.default_rng(1)
    q, qd = rng.normal(0, 0.1, (2, 5)), rng.normal(0, 0.5, (2, 5))
    T = rng.normal(0, 50, (4, 5))
    many = plant.accelerations(q, qd, *T, body)
    for k in range(5):
        np.testing.assert_allclose(many[:, k], plant.accelerations(q[:, k], qd[:, k], *T[:, k], body), rtol=1e-12)


def _rk4(f, q, qd, dt, steps, record=None):
    """Classical RK4 on q̈ = f(q, q̇); ``record(q, qd)`` after every step."""
    for _ in range(steps):
        k1q, k1v = qd, f(q, qd)
        k2q, k2v = qd + dt / 2 * k1v, f(q + dt / 2 * k1q, qd + dt / 2 * k1v)
        k3q, k3v = qd + dt / 2 * k2v, f(q + dt / 2 * k2q, qd + dt / 2 * k2v)
        k4q, k4v = qd + dt * k3v, f(q + dt * k3q, qd + dt * k3v)
        q = q + dt / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
        qd = qd + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        if record:
            record(q, qd)
    return q, qd


def test_energy_is_conserved_without_torques(body):
    """Unforced, undamped plant: RK4 at 0.5 ms over 20 s keeps the energy to 1e-7 (relative)."""
    f = plant.plant_function(body.to_json())
    q, qd = np.array([0.15, -0.2]), np.array([0.0, 0.3])
    E0 = plant.energy(q, qd, body)
    dt = 5e-4

    def acc(q, qd):
        return np.asarray(f(q, qd, 0, 0, 0, 0, 0)).ravel()

    Es = []
    _rk4(acc, q, qd, dt, 40000, lambda q, qd: Es.append(plant.energy(q, qd, body)))
    # the pendulum swings far from upright and back: a real test of the nonlinear terms
    assert np.max(np.abs(np.array(Es) - E0)) / abs(E0) < 1e-7


def test_energy_changes_by_the_work_of_a_hip_torque(body):
    """With constant ankle and hip torques the energy changes by exactly their work."""
    f = plant.plant_function(body.to_json())
    q, qd = np.array([0.02, 0.05]), np.zeros(2)
    E0 = plant.energy(q, qd, body)
    Th, dt = 5.0, 2.5e-4

    def acc(q, qd):
        return np.asarray(f(q, qd, Th, Th, 0, 0, 0)).ravel()  # T_a = T_h = Th

    q, qd = _rk4(acc, q, qd, dt, 4000)
    # work: T_a·ΔLS + T_h·(ΔTS − ΔLS) with T_a = T_h = Th  → Th·ΔTS
    work = Th * (q[1] - 0.05)
    assert abs(plant.energy(q, qd, body) - E0 - work) < 1e-8 * max(1.0, abs(work))


def test_small_angle_linearization_agrees_near_upright(body):
    M0, K, Bu = plant.linearized(body)
    rng = np.random.default_rng(2)
    for scale in (1e-3, 1e-4):
        q = rng.uniform(-1, 1, 2) * scale
        qd = rng.uniform(-1, 1, 2) * scale
        u = rng.uniform(-1, 1, 4) * scale * 100
        lin = np.linalg.solve(M0, K @ q + Bu @ u)
        nl = plant.accelerations(q, qd, *u, body)
        # error is second order in the amplitude
        assert np.max(np.abs(nl - lin)) < 50 * scale**2 + 1e-12
    # and the linearization is not trivially satisfied: it differs at large angles
    q = np.array([0.5, -0.5])
    assert np.max(np.abs(plant.accelerations(q, [1.0, -1.0], 0, 0, 0, 0, body) - np.linalg.solve(M0, K @ q))) > 0.1
