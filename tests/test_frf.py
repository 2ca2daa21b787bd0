"""The lab's FRF pipeline, and the Freiburg experiment in the model."""

import numpy as np
import pytest

from deccasadi.data.frf import BINS, F_BINS, dft_lines, lab_frf, marker_angles



def _periodic_response(x, H):
    """Steady-state response of an LTI system with frequency response H(f) to a periodic input
    (one period of x, 100 Hz): exact, through the DFT."""
    n = len(x)
    X = np.fft.rfft(x)
    f = np.fft.rfftfreq(n, 0.01)
    return np.fft.irfft(X * H(f), n)


def test_pipeline_returns_a_known_transfer_function_at_the_bins():
    """A linear system (2nd-order low-pass with a 0.1 s delay) driven by the lab's PRTS: the
    estimator returns, at each bin, H at the bin's lines weighted by the stimulus power."""
    from deccasadi.experiments.freiburg import N_TRIAL, FreiburgExperiment

    wn, z, td = 2 * np.pi * 0.8, 0.4, 0.1
    H = lambda f: wn**2 / ((2j * np.pi * f) ** 2 + 2 * z * wn * 2j * np.pi * f + wn**2) * np.exp(-2j * np.pi * f * td)  # noqa: E731
    exp = FreiburgExperiment()
    x_rec = exp.stimulus_deg(1.0)  # the recorded channel (movement advanced by 4 samples)
    move = np.r_[np.full(4, x_rec[0]), x_rec[:-4]]  # the platform movement
    # one 20-s period of the movement's steady state, repeated over the trial
    cyc = move[2196:4196]
    y_cyc = _periodic_response(cyc, H)
    y = np.zeros(N_TRIAL)
    y[2196:2196 + 4000] = np.tile(y_cyc, 2)
    got = lab_frf(x_rec, y)["H"]
    Xl = dft_lines(cyc)
    lines_f = np.arange(1, 51) * 0.05
    for b, lines in enumerate(BINS):
        idx = np.array(lines) - 1
        w = np.abs(Xl[idx]) ** 2
        want = np.sum(w * H(lines_f[idx])) / np.sum(w)
        assert got[b] == pytest.approx(want, rel=1e-6, abs=1e-9), b
    # and the bin frequencies are those of f12.mat
    np.testing.assert_allclose(F_BINS, [0.05, 0.15, 0.30, 0.40, 0.55, 0.70, 0.90, 1.10, 1.35, 1.75, 2.20], atol=1e-12)


def test_lab_estimator_reproduces_comtest_reference_output(freiburg_dir):
    """COMTEST's PI reference (pi_prts_frf.yaml) from its sample trial and assumed stimulus."""
    DATA = freiburg_dir
    import csv

    rows = list(csv.DictReader(open(DATA / "freiburg_sample_trial.csv")))
    y = np.array([float(r["com_angle_deg"]) for r in rows])
    x = np.array([float(r["comtest_assumed_tilt_deg"]) for r in rows])
    txt = (DATA / "original" / "pi_prts_frf.yaml").read_text()
    line = [ln for ln in txt.splitlines() if ln.strip().startswith("value:")][0]
    ref = np.array([complex(v.strip().replace(" ", "")) for v in line.split("[", 1)[1].rstrip("]").split(",")])
    got = lab_frf(x, y)["H"]
    np.testing.assert_allclose(got, ref, atol=1e-6)  # the yaml has 6 significant digits


def test_marker_angles_from_segment_geometry():
    l_l = 0.835
    LS, TS = 0.02, -0.03
    hip, trunk = marker_angles(np.array(LS), np.array(TS), l_l)
    x_hip = l_l * np.sin(LS) + (0.90 - l_l) * np.sin(TS)
    assert hip == pytest.approx(np.arcsin(x_hip / 0.90))
    assert trunk == pytest.approx(TS)  # both markers on the trunk: the trunk angle itself
    # with a long leg the hip marker is on the legs and reads LS
    hip2, _ = marker_angles(np.array(LS), np.array(TS), 0.95)
    assert hip2 == pytest.approx(LS)


def test_nlp_frf_equals_the_forward_lab_estimator(freiburg_dir):
    """The lifted FRF objective (DFT inside the NLP) equals the lab estimator on the simulation."""
    from deccasadi.experiments.freiburg import FreiburgProblem, load_freiburg
    from deccasadi.model.parameters import ParameterSet

    data = load_freiburg()
    meas = data[("BS", "closed")]
    prob = FreiburgProblem(meas, "closed", fitted=("g_fs", "td_a"))
    P = ParameterSet.from_preset("subject1")
    ms = prob.transcription()
    th = ms.theta_from_params({**dict(zip(ms.model.param_names, ms.p_base)), **{k: P[k] for k in ("g_fs", "td_a")}})
    outs, _ = ms._simulate_outputs(th)
    a = ms.lifted_values(outs)
    H_nlp = prob.objective().H_from_lifted(a)
    H_fwd = prob.model_frf(prob.params({k: P[k] for k in ("g_fs", "td_a")}))
    for k in H_fwd:
        np.testing.assert_allclose(H_nlp[k], H_fwd[k], rtol=1e-6, atol=1e-8)


def test_condensed_frf_derivatives_match_finite_differences(freiburg_dir):
    """The condensed formulation with the marker-angle transform (the FRF objective stays
    lifted by default): ∂g and ∇f against central differences."""
    import casadi as ca

    from deccasadi.experiments.freiburg import FreiburgProblem, load_freiburg
    from deccasadi.model.parameters import ParameterSet
    from deccasadi.fit.transcription import MultipleShooting

    prob = FreiburgProblem(load_freiburg()[("BS", "closed")], "closed", fitted=("g_fs", "td_a"))
    assert prob.transcription().lifted  # the default for few FRF bins against many node states
    ms = MultipleShooting(prob.simulator, prob.objective(), prob.base, prob.fitted, formulation="condensed")
    P = ParameterSet.from_preset("subject1")
    th = ms.theta_from_params({**dict(zip(ms.model.param_names, ms.p_base)), **{k: P[k] for k in prob.fitted}})
    V0 = ms.initial_guess(th)
    rng = np.random.default_rng(0)
    V0[ms.off["X"]:] *= 1 + 0.01 * rng.normal(size=ms.nv - ms.off["X"])
    f0, g0, grad, jv, _, _ = ms._cond.derivatives(V0)
    J = np.asarray(ca.densify(ca.DM(ms._cond.jac_sparsity, jv)))
    live = np.flatnonzero(np.abs(grad) > 1e-6 * np.abs(grad).max())  # node states the FRFs see
    cols = np.r_[0, 1, rng.choice(live[live >= 2], 8, replace=False)]
    for c in cols:
        e = np.zeros(ms.nv)
        e[c] = 1e-7  # the delay's sensitivity bends fast: 1e-6 leaves a 7e-4 truncation error
        (fp, gp), (fm, gm) = ms._cond.fg(V0 + e), ms._cond.fg(V0 - e)
        fd = (gp - gm) / 2e-7
        np.testing.assert_allclose(J[:, c], fd, rtol=1e-4, atol=1e-6 * max(1.0, np.abs(fd).max()))
        assert grad[c] == pytest.approx((fp - fm) / 2e-7, rel=1e-4, abs=1e-6 * np.abs(grad).max())


def test_translation_and_tilt_inputs_of_the_six_trials():
    from deccasadi.model.dec import INPUTS
    from deccasadi.experiments.freiburg import FreiburgExperiment

    exp = FreiburgExperiment()
    assert len(exp.trials) == 6
    for name, amp, tr, U in exp.trials:
        fs = U[INPUTS.index("FS")]
        assert np.degrees(fs.max() - fs.min()) == pytest.approx(amp, rel=0.01)
        acc = U[INPUTS.index("a_b")]
        assert (np.abs(acc).max() > 0) == (tr > 0)
        if tr:
            # the displacement integrated back from the band-limited acceleration has the nominal pp
            n = 1000
            a1 = acc[197:197 + n]
            A = np.fft.rfft(a1)
            f = np.fft.rfftfreq(n, 0.01)
            D = np.zeros_like(A)
            D[1:] = A[1:] / (2j * np.pi * f[1:]) ** 2
            d = np.fft.irfft(D, n)
            assert 100 * (d.max() - d.min()) == pytest.approx(tr, rel=0.05)
