"""Dead zones, fractional delays and filters (property-based where it fits)."""
import casadi as ca
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from deccasadi.model.blocks import (butterworth2_step, dead_zone_sharp, dead_zone_smooth, delay_length, delay_weights,
                              keys_kernel, lowpass1_step, smoothing_width)

finite = st.floats(-10, 10, allow_nan=False)
thresholds = st.floats(0, 2, allow_nan=False)
widths = st.floats(1e-6, 0.5, allow_nan=False)


@given(finite, thresholds, widths)
def test_smooth_dead_zone_is_within_half_width_of_sharp(x, T, w):
    assert abs(dead_zone_smooth(x, T, w) - dead_zone_sharp(x, T)) <= w / 2 + 1e-12


@given(finite, thresholds, widths)
def test_smooth_dead_zone_is_odd(x, T, w):
    assert abs(dead_zone_smooth(-x, T, w) + dead_zone_smooth(x, T, w)) < 1e-12


@given(finite, widths)
def test_smooth_dead_zone_is_identity_at_zero_threshold(x, w):
    assert abs(dead_zone_smooth(x, 0.0, w) - x) < 1e-12


@given(thresholds, widths)
def test_smooth_dead_zone_is_monotone(T, w):
    x = np.linspace(-3, 3, 2001)
    assert np.all(np.diff(dead_zone_smooth(x, T, w)) >= -1e-12)


def test_smooth_converges_to_sharp_as_width_shrinks():
    x = np.linspace(-1, 1, 20001)
    T = 0.3
    errs = [np.max(np.abs(dead_zone_smooth(x, T, smoothing_width(T, 0.0, k)) - dead_zone_sharp(x, T)))
            for k in (0.1, 0.01, 0.001)]
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 2e-4
    # linear convergence: the error at x = ±T is w/2 - O(w²)
    assert abs(errs[0] - 0.5 * 0.1 * T) < 0.01 * T


def test_sharp_dead_zone_values():
    np.testing.assert_allclose(dead_zone_sharp(np.array([-2.0, -0.5, 0.0, 0.4, 1.5]), 0.5),
                               [-1.5, 0.0, 0.0, 0.0, 1.0])


def test_smooth_dead_zone_derivatives_finite_at_zero_threshold():
    x, T = ca.SX.sym("x"), ca.SX.sym("T")
    f = dead_zone_smooth(x, T, smoothing_width(T, 1e-5))
    J = ca.Function("J", [x, T], [ca.jacobian(f, ca.vertcat(x, T))])
    for xv in (0.0, 1e-9, -1e-3):
        assert np.all(np.isfinite(np.asarray(J(xv, 0.0))))


@given(st.integers(-5, 5))
def test_keys_kernel_is_interpolating(n):
    assert keys_kernel(float(n)) == (1.0 if n == 0 else 0.0)


@given(st.floats(-3, 3))
def test_keys_kernel_is_continuous_and_c1(s):
    h = 1e-7
    k0, kp, km = keys_kernel(s), keys_kernel(s + h), keys_kernel(s - h)
    assert abs(kp - k0) < 1e-5 and abs(km - k0) < 1e-5
    # C¹: left and right difference quotients agree
    assert abs((kp - k0) / h - (k0 - km) / h) < 1e-4


@settings(max_examples=60)
@given(st.floats(0.02, 0.25))
def test_delay_line_delays_smooth_signals(td):
    """A signal pushed through the delay line comes out shifted by td (quadratics exactly)."""
    dt = 0.01
    D = delay_length(0.25, dt)
    w = delay_weights(td, dt, D)
    assert abs(w.sum() - 1) < 1e-12
    t = np.arange(400) * dt
    k = 300
    past = lambda u: u[k - np.arange(1, D + 1)]  # noqa: E731  (slot j holds the value j steps ago)
    quad = lambda t: 0.3 + 2 * t - 1.5 * t**2  # noqa: E731
    assert abs(w @ past(quad(t)) - quad(t[k] - td)) < 1e-10  # Keys' kernel reproduces quadratics
    sine = lambda t: np.sin(2 * np.pi * 0.7 * t)  # noqa: E731
    assert abs(w @ past(sine(t)) - sine(t[k] - td)) < 2e-4


def test_delay_exact_at_grid_points_and_continuous_between():
    dt = 0.01
    D = delay_length(0.25, dt)
    for j in range(2, D - 1):
        w = delay_weights(j * dt, dt, D)
        e = np.zeros(D)
        e[j - 1] = 1
        np.testing.assert_allclose(w, e, atol=1e-12)
    # Lipschitz continuous in td: no jumps anywhere between grid points (Keys' slope <= 1.5)
    for n in (2301, 23001):
        tds = np.linspace(0.02, 0.25, n)
        W = np.array([delay_weights(td, dt, D) for td in tds])
        assert np.max(np.abs(np.diff(W, axis=0))) <= 1.5 * (tds[1] - tds[0]) / dt


def test_butterworth_step_response_and_dc_gain():
    dt, fc = 1e-3, 2.0
    y = v = 0.0
    ys = []
    for _ in range(5000):
        y, v = butterworth2_step(y, v, 1.0, fc, dt)
        ys.append(y)
    ys = np.array(ys)
    assert abs(ys[-1] - 1) < 1e-6
    # 2nd-order Butterworth overshoot is 4.3 %
    assert abs(ys.max() - 1.0432) < 3e-3


def test_lowpass_time_constant():
    fc, dt = 0.01, 0.01
    tau = 1 / (2 * np.pi * fc)
    y = 0.0
    n = int(round(tau / dt))
    for _ in range(n):
        y = lowpass1_step(y, 1.0, fc, dt)
    assert abs(y - (1 - np.exp(-n * dt / tau))) < 1e-12
