"""Perturbation generators: multisines (period, lines, amplitude) and the Freiburg PRTS."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deccasadi.model.stimuli import (BALROOM_HARMONICS, Multisine, Stimulus, condition, freiburg_tilt, freiburg_translation,
                               prts_signal, prts_states)



def _lines(x, tol=1e-9):
    X = np.fft.rfft(x) / len(x)
    return set(np.where(np.abs(X) > tol * np.abs(X).max())[0])


def test_balroom_signals_have_disjoint_odd_lines():
    c = condition("high", dt=0.01)
    seen = set()
    for key, harm in (("FS", "FS"), ("VS", "VS"), ("F_h", "F_h"), ("F_s", "F_s")):
        lines = _lines(c.channels[key])
        assert lines == set(BALROOM_HARMONICS[harm])
        assert all(k % 2 == 1 for k in lines)
        assert not (lines & seen)
        seen |= lines


@pytest.mark.parametrize("name,peak", [("low", 0.02), ("med", 0.03), ("high", 0.04)])
def test_condition_amplitudes_and_zero_start(name, peak):
    c = condition(name, dt=0.001)
    assert np.max(np.abs(c.channels["FS"])) == pytest.approx(peak, rel=1e-3)
    for k in ("FS", "VS", "F_h", "F_s"):
        assert abs(c.channels[k][0]) < 1e-12  # every signal starts at zero (thesis, Fig. 3)
    # half-wave antisymmetry: u(t + P/2) = -u(t)
    n = c.n
    np.testing.assert_allclose(c.channels["FS"][n // 2:], -c.channels["FS"][:n // 2], atol=1e-12)


@settings(max_examples=25)
@given(st.lists(st.integers(1, 40), min_size=1, max_size=6, unique=True), st.floats(0.01, 50.0),
       st.sampled_from(["flat", "1/k"]))
def test_multisine_design_properties(harm, peak, shape):
    ms = Multisine.design(harm, shape, peak, period=8.0)
    t = np.arange(8000) * 8.0 / 8000
    u = ms(t)
    assert abs(ms(0.0)) < 1e-9 * peak  # starts at a zero crossing
    assert np.max(np.abs(u)) == pytest.approx(peak, rel=2e-3)  # zero-to-peak amplitude
    np.testing.assert_allclose(ms(t + 8.0), u, atol=1e-9 * peak)  # periodic
    assert _lines(u, 1e-8) == set(harm)  # only the chosen harmonics
    # derivatives are those of the sum of sines
    h = 1e-6
    np.testing.assert_allclose(ms.derivative(t[:50], 1), (ms(t[:50] + h) - ms(t[:50] - h)) / (2 * h),
                               rtol=1e-5, atol=1e-6 * peak * 40)


def test_prts_has_80_antisymmetric_states():
    s = prts_states()
    assert len(s) == 80 and set(s) == {-1.0, 0.0, 1.0}
    np.testing.assert_array_equal(s[40:], -s[:40])
    pos = prts_signal(s, 25, 1.0)
    assert pos.max() - pos.min() == pytest.approx(1.0)
    # energy only at odd harmonics of the 20-s cycle
    X = np.abs(np.fft.rfft(pos - pos.mean()))
    assert X[2::2].max() < 1e-9 * X[1::2].max()


@settings(max_examples=20)
@given(st.integers(2, 40), st.floats(0.1, 10))
def test_prts_signal_period_and_amplitude(sps, pp):
    pos = prts_signal(prts_states(), sps, pp)
    assert len(pos) == 80 * sps
    assert pos.max() - pos.min() == pytest.approx(pp)


def test_freiburg_prts_reproduces_the_lab_stimulus(freiburg_dir):
    DATA = freiburg_dir
    import csv

    rows = list(csv.DictReader(open(DATA / "freiburg_stimulus_tilt_prts.csv")))
    tilt = np.array([float(r["tilt_deg_pp1"]) for r in rows])
    state = np.array([float(r["tilt_velocity_state"]) for r in rows])
    trans = np.array([float(r["trans_pp1"]) for r in rows])
    pos, st_ = freiburg_tilt(1.0)
    np.testing.assert_allclose(pos, tilt, atol=1e-9)
    np.testing.assert_array_equal(st_, state)
    np.testing.assert_allclose(np.tile(freiburg_translation(1.0), 2), trans, atol=1e-9)


def test_a_position_without_its_rates_is_refused_and_from_samples_derives_them():
    """A tilt given without FS_dot would be simulated with zero tilt velocity (a silently wrong
    answer): refused. ``from_samples`` derives the rates spectrally; on the BalRoom multisine
    they match the analytic derivatives ``condition`` uses."""
    from deccasadi.errors import InputError
    from deccasadi.model.stimuli import Stimulus

    ref = condition("med", dt=0.01)
    with pytest.raises(InputError, match="FS given without FS_dot"):
        Stimulus("x", ref.period, ref.dt, {"FS": ref.channels["FS"]})
    with pytest.raises(InputError, match="VS given without VS_dot, VS_ddot"):
        Stimulus("x", ref.period, ref.dt, {"VS": ref.channels["VS"]})
    t = ref.time()
    st = Stimulus.from_samples("x", t, {"FS": ref.channels["FS"], "VS": ref.channels["VS"]}, ref.dt, ref.period,
                               f_max=20.0)
    for k in ("FS_dot", "VS_dot", "VS_ddot"):
        scale = np.max(np.abs(ref.channels[k]))
        assert np.max(np.abs(st.channels[k] - ref.channels[k])) < 1e-6 * scale, k


def test_from_samples_refuses_a_rate_an_unknown_signal_or_a_length_mismatch_in_one_line():
    """Its rates are derived, so a rate given as a signal was a KeyError traceback before, and
    a signal of another length than its times a numpy broadcasting error."""
    from deccasadi.errors import InputError

    t = np.arange(1600) * 0.01
    for sig, words in [({"FS_dot": np.zeros(1600)}, "unknown signal 'FS_dot'"),
                       ({"tilt": np.zeros(1600)}, "unknown signal 'tilt'"),
                       ({"FS": np.zeros(800)}, r"signal FS has \(800,\) samples")]:
        with pytest.raises(InputError, match=words):
            Stimulus.from_samples("x", t, sig, 0.01, 16.0)
