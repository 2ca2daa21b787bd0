"""Identification: the NLP against independent references, recovery, multistart, baseline."""
import numpy as np
import pytest

from deccasadi.fit.identifiability import analyze, output_sensitivity
from deccasadi.model.parameters import ParameterSet
from deccasadi.fit.transcription import MultipleShooting

FIT6 = ("g_fs", "t_fs", "g_ls", "g_ga", "td_h", "td_a")


@pytest.fixture(scope="module")
def truth():
    return ParameterSet.from_preset("subject3")


@pytest.mark.parametrize("block", [2, 3])  # nx + 6 columns: a remainder block with 3, none with 2
def test_structured_sensitivities_equal_plain_ad(make_small_problem, truth, block, monkeypatch):
    """Both the multiple-shooting sensitivities (state and θ̃ columns) and the single-shooting
    ones (θ̃ only, chained from S0) against AD of the whole interval."""
    import deccasadi.fit.intervals as intervals

    monkeypatch.setattr(intervals, "SENS_BLOCK", block)
    prob = make_small_problem(FIT6, truth)
    out = {}
    rng = np.random.default_rng(0)
    for mode in ("ad", "structured"):
        ms = MultipleShooting(prob.simulator, prob.objective(), prob.base, FIT6, sensitivities=mode)
        th = ms.theta_from_params({**prob.base.values, **{k: truth[k] for k in FIT6}})
        x = np.random.default_rng(0).normal(0, 0.01, ms.model.nx)
        o, J = ms.phi_jac(x, ms.U_all[:, :ms.L], th)
        out[mode] = (np.asarray(o), np.asarray(J))
    nx = ms.model.nx
    assert (nx + len(FIT6)) % 3 and not (nx + len(FIT6)) % 2
    np.testing.assert_allclose(out["structured"][0], out["ad"][0], rtol=1e-12, atol=1e-14)
    tol = 1e-9 * np.abs(out["ad"][1]).max()
    np.testing.assert_allclose(out["structured"][1], out["ad"][1], rtol=1e-8, atol=tol)
    Jx, Jth = out["ad"][1][:, :nx], out["ad"][1][:, nx:]
    for S0 in (np.zeros((nx, len(FIT6))), rng.normal(0, 1, (nx, len(FIT6)))):
        o, J = ms.intervals.phi_sens(x, S0, ms.U_all[:, :ms.L], th)
        np.testing.assert_allclose(np.asarray(o), out["ad"][0], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(np.asarray(J), Jx @ S0 + Jth, rtol=1e-8, atol=tol * (1 + np.abs(S0).max()))


def _transcription(prob, formulation):
    return MultipleShooting(prob.simulator, prob.objective(), prob.base, prob.fitted, formulation=formulation)


def test_nlp_jacobian_matches_finite_differences(make_small_problem, truth):
    """The assembled NLP constraint Jacobian (lifted formulation) against central differences."""
    import casadi as ca

    prob = make_small_problem(FIT6, truth)
    ms = _transcription(prob, "lifted")
    th = ms.theta_from_params({**prob.base.values, **{k: truth[k] * 1.05 for k in FIT6}})
    V0 = ms.initial_guess(th)
    ms.build_solver()
    Vs = ca.MX.sym("V", ms.nv)
    _, Xf, _, _ = ms.layout.split(Vs)
    starts = ms.layout.starts(Xf, ms.xscale)
    outs, JJ = ms.phi_jac.map(ms.Q)(starts, ca.DM(ms.U_all), Vs[:len(FIT6)])
    J = ca.Function("J", [Vs], [ca.MX(ms.jac_sparsity, ms.jacobian_nonzeros(outs, JJ))])(V0)
    J = np.asarray(ca.densify(J))
    rng = np.random.default_rng(1)
    cols = np.r_[np.arange(len(FIT6)), rng.choice(np.arange(len(FIT6), ms.nv), 12, replace=False)]
    h = 1e-6
    for c in cols:
        e = np.zeros(ms.nv)
        e[c] = h
        fd = (np.asarray(ms._g_fun(V0 + e)).ravel() - np.asarray(ms._g_fun(V0 - e)).ravel()) / (2 * h)
        np.testing.assert_allclose(J[:, c], fd, rtol=1e-4, atol=1e-6 * max(1.0, np.abs(fd).max()))


def test_condensed_derivatives_match_finite_differences(make_small_problem, truth):
    """Condensed formulation: ∂g and ∇f against central differences of g and f; the
    Gauss–Newton Hessian against differences of ∇f where the residual vanishes (there
    2 JᵀJ is the exact Hessian of f)."""
    import casadi as ca

    prob = make_small_problem(FIT6, truth)
    ms = _transcription(prob, "condensed")
    assert not ms.lifted and ms.nv < ms.ng + len(FIT6) + ms.layout.nmu + 1  # no lifted variables
    rng = np.random.default_rng(2)
    th = ms.theta_from_params({**prob.base.values, **{k: truth[k] * 1.05 for k in FIT6}})
    V0 = ms.initial_guess(th)
    ev = ms._cond
    V0[ms.off["X"]:ms.off["mu"]] *= 1 + 0.01 * rng.normal(size=ms.off["mu"] - ms.off["X"])  # open the gaps
    f0, g0, grad, jv, _, _ = ev.derivatives(V0)
    J = np.asarray(ca.densify(ca.DM(ev.jac_sparsity, jv)))
    cols = np.r_[np.arange(len(FIT6)), rng.choice(np.arange(len(FIT6), ms.nv), 12, replace=False), ms.nv - 1]
    h = 1e-6
    for c in cols:
        e = np.zeros(ms.nv)
        e[c] = h
        (fp, gp), (fm, gm) = ev.fg(V0 + e), ev.fg(V0 - e)
        fd = (gp - gm) / (2 * h)
        np.testing.assert_allclose(J[:, c], fd, rtol=1e-4, atol=1e-6 * max(1.0, np.abs(fd).max()))
        assert grad[c] == pytest.approx((fp - fm) / (2 * h), rel=1e-4, abs=1e-7 * max(1.0, np.abs(grad).max()))
    # at the truth (noise-free data, gaps closed, μ at its optimum) r = 0
    V1 = ms.initial_guess(ms.theta_from_params({**prob.base.values, **{k: truth[k] for k in FIT6}}))
    assert ev.derivatives(V1)[0] < 1e-12
    H = np.asarray(ca.densify(ca.DM(ev.hess_sparsity, ev.hessian_values(V1, 1.0, 0.0))))
    H = np.triu(H) + np.triu(H, 1).T
    for c in cols:
        e = np.zeros(ms.nv)
        e[c] = 1e-6
        fd = (ev.derivatives(V1 + e)[2] - ev.derivatives(V1 - e)[2]) / 2e-6
        np.testing.assert_allclose(H[:, c], fd, rtol=1e-3, atol=1e-5 * np.abs(H).max())


def test_lifted_and_condensed_formulations_reach_the_same_fit(make_small_problem, truth):
    """Two transcriptions of one NLP: from the same start they must end at the same optimum."""
    prob = make_small_problem(FIT6, truth, noise=3e-4)
    start = {**prob.base.values, **{k: truth[k] * (1.2 if i % 2 else 0.85) for i, k in enumerate(FIT6)}}
    sols = {f: _transcription(prob, f).solve(params_start=start) for f in ("lifted", "condensed")}
    for f, s in sols.items():
        assert s.success, (f, s.status)
    a, b = sols["lifted"], sols["condensed"]
    assert b.objective == pytest.approx(a.objective, rel=1e-5)
    for k in FIT6:
        assert b.params[k] == pytest.approx(a.params[k], rel=1e-3), k


def test_noise_free_self_fit_recovers_identifiable_parameters(make_small_problem, truth, monkeypatch):
    """Three starts within ±30 % of the truth; the best must fit to VAF > 99.9 % and recover
    every parameter the identifiability analysis calls identifiable within 1 %."""
    monkeypatch.setenv("DECCASADI_INPROCESS", "1")
    prob = make_small_problem(FIT6, truth)
    starts = prob.starts(3, seed=3, center={k: truth[k] for k in FIT6})
    assert max(abs(s[k] / truth[k] - 1) for s in starts for k in FIT6) > 0.2  # a real distance to go
    res = prob.fit("ipopt", start_points=starts, workers=1)
    assert res.success
    best = res.starts[res.best_index]
    assert best["max_gap_rel"] < 1e-5  # a converged NLP solution is a simulation (gaps relative to state size)
    assert min(min(v.values()) for v in res.vaf.values()) > 0.999  # forward simulation, every model step
    ident = analyze(prob, res.params)
    # independent of the package's own verdict: noise-free data determine all six parameters here
    # (each has its own pathway in the three conditions), so every one must come home, and the
    # analysis must agree that each is identifiable
    for k in FIT6:
        assert abs(res.params[k] / truth[k] - 1) < 0.01, k
    assert set(ident.identifiable) == set(FIT6)


def test_an_unconverged_ipopt_solve_is_finished_by_the_single_shooting_end_game(make_small_problem, truth):
    """IPOPT cut off after 3 iterations is not converged; the polish (single-shooting
    Gauss-Newton from its point) must finish it: converged by the same stationarity test, its
    reported objective a forward simulation's, every parameter home. Without the polish the
    same solve stays unconverged. A looser stage tolerance (``polish_ftol`` 1e-6, discovery's
    refits from a converged base fit) must pass the same test with no more simulations."""
    prob = make_small_problem(FIT6, truth)
    start = {k: truth[k] * f for k, f in zip(FIT6, (1.2, 0.8, 1.25, 0.85, 1.15, 0.9))}
    out = {}
    for polish, ftol in ((False, 1e-10), (True, 1e-10), (True, 1e-6)):
        ms = MultipleShooting(prob.simulator, prob.objective(), prob.base, FIT6, polish=polish, polish_ftol=ftol)
        out[polish, ftol] = ms.solve(params_start={**prob.base.values, **start}, ipopt_options={"max_iter": 3})
    assert not out[False, 1e-10].converged and not out[False, 1e-10].polished
    for ftol in (1e-10, 1e-6):
        s = out[True, ftol]
        assert s.polished and s.converged and s.status.endswith("+ polished"), (ftol, s.status, s.reason)
        assert s.objective == pytest.approx(float(np.sum(ms.residual(s.theta) ** 2)), rel=1e-9)
        assert s.objective < out[False, 1e-10].objective
        for k in FIT6:
            assert abs(s.params[k] / truth[k] - 1) < 0.01, (ftol, k)
    assert out[True, 1e-6].iterations <= out[True, 1e-10].iterations


def test_a_near_exact_fit_is_converged_to_resolution_and_the_promise_is_the_distance_to_the_optimum(
        make_small_problem, truth):
    """Noise-free data, the truth moved by small random steps δ in θ̃ and IPOPT given no
    iteration: the relative stationarity test fails at every such point (a Gauss-Newton step
    promises ~100 % of a tiny objective). What it promises in χ² units at the 0.1 % noise floor
    (``chi2_left``) must be, independently, the squared Mahalanobis distance to the truth at that
    noise (δᵀJᵀJδ/σ², J at the truth), and the solve is converged *to resolution* exactly when it
    is below ``RESOLVED_CHI2`` (the optimum within 0.1 standard errors); a point 1e-7 away is an
    exact fit by the older test."""
    from deccasadi.fit.solver import REL_NOISE_FLOOR, RESOLVED_CHI2

    prob = make_small_problem(FIT6, truth)
    ms = MultipleShooting(prob.simulator, prob.objective(), prob.base, FIT6, polish=False)
    th0 = ms.theta_from_params(prob.base.values)
    d = np.asarray(ms.obj.d)
    _, J0 = ms.residual_jacobian(th0, unscaled=False)
    sigma2 = REL_NOISE_FLOOR**2 * float(d @ d) / d.size
    rng = np.random.default_rng(0)
    seen = set()
    for scale in (1e-7, 1e-6, 1e-5, 1e-3):
        delta = scale * rng.standard_normal(th0.size)
        sol = ms.solve(theta_start=th0 + delta, ipopt_options={"max_iter": 0})
        distance2 = float(delta @ (J0.T @ J0) @ delta) / sigma2
        if scale == 1e-7:  # below 1e-12 of ‖d‖²: exact, by the older test
            assert sol.converged and not sol.resolved
            continue
        assert sol.predicted_decrease > 0.99  # the relative test cannot pass here
        assert sol.chi2_left == pytest.approx(distance2, rel=0.01), scale
        assert sol.converged == sol.resolved == (distance2 <= RESOLVED_CHI2), (scale, distance2)
        assert sol.reason == "" if sol.converged else "not a stationary point" in sol.reason
        seen.add(sol.converged)
    assert seen == {True, False}  # both verdicts were exercised


@pytest.mark.parametrize("method,space", [("lm", "theta"), ("trf", "natural"), ("trf", "theta")])
def test_every_end_game_stage_alone_brings_the_parameters_home(make_small_problem, truth, method, space):
    """Each stage of the end game (``MultipleShooting.POLISH_STAGES``) and the peers' trf, on
    its own from ±25 %: every parameter within 1 % of the truth on noise-free data."""
    from deccasadi.fit.peers import single_shooting

    prob = make_small_problem(FIT6, truth)
    ms = prob.transcription()
    start = {k: truth[k] * f for k, f in zip(FIT6, (1.2, 0.8, 1.25, 0.85, 1.15, 0.9))}
    out = single_shooting(ms, start, jac="exact", max_nfev=60, method=method, space=space)
    for k in FIT6:
        assert abs(out["params"][k] / truth[k] - 1) < 0.01, (k, out["status"])
    assert out["cost"] == pytest.approx(float(np.sum(ms.residual(out["theta"]) ** 2)), rel=1e-9)


def test_natural_space_jacobian_is_the_chain_rule_of_the_log_space_one(make_small_problem, truth, monkeypatch):
    """single_shooting(space="natural") hands the optimiser J·dθ̃/dz: checked against central
    differences of the residual in the natural variables z = p/s."""
    from deccasadi.fit import peers

    prob = make_small_problem(FIT6, truth)
    ms = prob.transcription()
    seen = {}
    real = peers.least_squares

    def spy(fun, x0, jac=None, **kw):
        seen["fun"], seen["jac"], seen["x0"] = fun, jac, np.array(x0)
        return real(fun, x0, jac=jac, **{**kw, "max_nfev": 1})

    monkeypatch.setattr(peers, "least_squares", spy)
    peers.single_shooting(ms, {k: truth[k] * 1.1 for k in FIT6}, jac="exact", space="natural")
    z = seen["x0"]
    J = seen["jac"](z)
    for i in range(len(z)):
        h = 1e-6 * abs(z[i])
        e = np.zeros_like(z)
        e[i] = h
        fd = (seen["fun"](z + e) - seen["fun"](z - e)) / (2 * h)
        np.testing.assert_allclose(J[:, i], fd, rtol=1e-4, atol=1e-6 * np.abs(J).max())


def test_thresholds_started_30_times_from_their_truth_come_home(make_small_problem, truth):
    """Log-space parametrization: the foot-space tilt threshold started 30x below its truth and
    the leg-space threshold 30x above (both still inside the signals' range, where the dead
    zones have a gradient) reach their truths within 1 %, noise-free, in one start."""
    fitted = ("t_fs", "t_ls", "g_ls", "td_a")
    prob = make_small_problem(fitted, truth)
    start = {"t_fs": truth["t_fs"] / 30, "t_ls": truth["t_ls"] * 30, "g_ls": truth["g_ls"] * 1.1,
             "td_a": truth["td_a"] * 0.9}
    ms = prob.transcription()
    logs = dict(zip(ms.par.names, ms.par.log))
    assert logs["t_fs"] and logs["t_ls"]  # the thresholds live in log space
    sol = ms.solve(params_start={**prob.base.values, **start})
    assert sol.converged, (sol.status, sol.reason)
    for k in fitted:
        assert abs(sol.params[k] / truth[k] - 1) < 0.01, (k, sol.params[k], truth[k])


def test_output_sensitivity_matches_finite_differences(make_small_problem, truth):
    prob = make_small_problem(FIT6, truth)
    p0 = {k: truth[k] for k in FIT6}
    r0, J = output_sensitivity(prob, p0)
    ms = prob.transcription()

    def resid(p):  # forward-simulated residuals at the fit's samples, offset fitted on those samples
        out = []
        for sim, c in zip(prob.simulate(p), prob.conditions):
            avg = sim.average(prob.skip)
            for key in ("LS", "TS"):
                idx = ms.obj.samples
                e = avg[key][idx] - c.measured[key][idx]
                out.append((e - e.mean()) / np.linalg.norm(c.measured[key][idx]))
        return np.concatenate(out)

    np.testing.assert_allclose(r0, resid(p0), atol=1e-10)
    for j, k in enumerate(FIT6):
        h = 1e-5 * abs(p0[k])
        rp = resid({**p0, k: p0[k] + h})
        rm = resid({**p0, k: p0[k] - h})
        np.testing.assert_allclose(J[:, j], (rp - rm) / (2 * h), rtol=2e-3, atol=2e-4 * np.abs(J[:, j]).max())


def test_a_parameter_without_effect_is_called_unidentifiable(make_small_problem, truth):
    """With the visual scene still, the visual-fusion threshold T_f1 cannot matter."""
    from deccasadi.fit.identify import IdentificationProblem
    from deccasadi.data.condition import FitCondition

    prob = make_small_problem(("g_fs", "g_ls", "t_f1"), truth)
    conds = [FitCondition(c.name, c.stimulus.scaled(VS=0.0), c.measured) for c in prob.conditions]
    still = IdentificationProblem(conds, base=prob.base, fitted=prob.fitted, spec=prob.spec, cycles=prob.cycles)
    ident = analyze(still, {k: truth[k] for k in prob.fitted})
    assert "t_f1" not in ident.identifiable
    assert "g_fs" in ident.identifiable and "g_ls" in ident.identifiable
    assert any("t_f1" in w["combination"] for w in ident.weak_directions)


def test_same_seed_same_starts_and_answer(make_small_problem, truth, monkeypatch):
    monkeypatch.setenv("DECCASADI_INPROCESS", "1")
    prob = make_small_problem(("g_fs", "g_ls"), truth)
    a = prob.fit("ipopt", starts=2, seed=7, workers=1)
    b = prob.fit("ipopt", starts=2, seed=7, workers=1)
    assert [s["start"] for s in a.starts] == [s["start"] for s in b.starts]
    assert a.params == pytest.approx(b.params, rel=1e-10)
    c = prob.starts(2, seed=8)
    assert c != [s["start"] for s in a.starts]


def test_thesis_baseline_runs_and_improves(make_small_problem, truth, monkeypatch):
    monkeypatch.setenv("DECCASADI_INPROCESS", "1")
    prob = make_small_problem(("g_fs", "g_ls"), truth)
    start = {"g_fs": truth["g_fs"] * 1.25, "g_ls": truth["g_ls"] * 0.8}
    e0 = float(np.sum(prob.residuals(start) ** 2))
    res = prob.fit("thesis", start_points=[start], workers=1,
                   thesis={"i": 10, "j": 1, "k": 10, "l": 1, "max_nfev": 20})
    rec = res.starts[0]
    assert rec["success"] and rec["objective"] < 0.5 * e0
    assert rec["n_simulations"] >= 20  # random points + neighbours + the gradient search


def test_coverage_of_intervals_on_noisy_self_fits(make_small_problem, truth):
    """Monte Carlo (small): 95 % intervals cover the truth at about their nominal rate, and they
    are not so wide that they cover everything. Fits start 25 % away from the truth."""
    fitted = ("g_fs", "g_ls", "g_ga")
    hits, wrong, total = 0, 0, 0
    for rep in range(8):
        prob = make_small_problem(fitted, truth, noise=5e-4, seed=100 + rep)
        start = {k: truth[k] * (1.25 if (rep + j) % 2 else 0.8) for j, k in enumerate(fitted)}
        sol = prob.transcription().solve(params_start={**prob.base.values, **start})
        assert sol.converged, sol.reason
        ident = analyze(prob, sol.params)
        for k, (lo, hi) in zip(fitted, ident.ci95):
            hits += lo <= truth[k] <= hi
            # a value 10 % off is well outside a 95 % interval at this noise level (a few per cent)
            wrong += lo <= 1.1 * truth[k] <= hi or lo <= truth[k] / 1.1 <= hi
            total += 1
    # 24 intervals at 95 %: P(fewer than 19 hits) < 1 % for a calibrated estimator
    assert hits >= 19, f"{hits}/{total} intervals cover the truth"
    assert wrong <= 2, f"{wrong}/{total} intervals also cover a value 10 % off"


def test_a_fit_that_misses_an_effect_reports_lack_of_fit_and_wider_intervals(truth):
    """Noise-free data with a force lag the fitted model lacks: the converged fit's residual is
    far above the 0.1 % noise floor, so the report says "lack of fit", takes the residual as the
    noise and widens the intervals; the same analysis at an exact fit reports none."""
    from conftest import SMALL, simulator
    from deccasadi.data.condition import FitCondition
    from deccasadi.fit.identify import IdentificationProblem
    from deccasadi.model.stimuli import condition

    def conds_from(sim, params):
        out = []
        for c in SMALL["conditions"]:
            st = condition(c, dt=0.01, period=SMALL["period"])
            K, n = 4, st.n  # three cycles after the first: enough for the cycle-to-cycle noise estimate
            r = sim.run(params, st, K)
            per = {k: getattr(r, k)[:K * n].reshape(K, n)[1:] for k in ("LS", "TS")}  # the cycles: zero noise
            out.append(FitCondition(c, st, r.average(), cycles={"indices": list(range(1, K)), **per}))
        return out

    clean = IdentificationProblem(conds_from(simulator(dt=0.01), truth), base=truth, fitted=FIT6, cycles=4)
    exact = analyze(clean, {k: truth[k] for k in FIT6}, converged=True)
    assert exact.lack_of_fit is None and exact.sigma_floored and exact.noise_source == "cycles"
    sim_e = simulator(dt=0.01, smooth=True, effects=("force_lag",), vision=True)
    prob = IdentificationProblem(conds_from(sim_e, truth.replace(tau_f=0.08)), base=truth, fitted=FIT6, cycles=4)
    sol = prob.transcription().solve(params_start={**truth.values, **{k: truth[k] for k in FIT6}})
    assert sol.converged, sol.reason
    ident = analyze(prob, sol.params, converged=True)
    assert ident.noise_source == "residual"
    assert ident.lack_of_fit is not None and ident.lack_of_fit > 2
    assert any("lack of fit" in n for n in ident.notes)
    assert ident.identifiable == []  # nothing claimed at a point that does not fit the data
    # the widening: the floor-based standard errors are the ones the residual replaced
    from deccasadi.fit import identifiability as idm

    old = idm.LACK_OF_FIT
    try:
        idm.LACK_OF_FIT = float("inf")
        naive = analyze(prob, sol.params, converged=True)
    finally:
        idm.LACK_OF_FIT = old
    assert naive.lack_of_fit is None
    assert np.all(ident.std_errors >= naive.std_errors * 2)


def test_below_the_floor_a_cycle_change_the_model_lacks_is_lack_of_fit_not_noise(truth):
    """Noise-free data whose cycles carry a deterministic change the model does not make (a 1-Hz
    sinusoid whose amplitude changes from cycle to cycle — what a truth's own oscillation looks
    like at a fit that does not reproduce it), about 15 % of the 0.1 % floor: the cycles' spread
    is then misfit, not noise (none was added; none shows above 10 Hz, where sway has none), and
    the residual of the average is of its size (0.9x the spread's level). The report must say
    lack of fit and call nothing identifiable (it took the spread as the noise: the recovery
    study's truth 3 was called identifiable in W_f2 at 0.998, truth 0.464). White noise of the
    same size, below the floor too, is noise: no lack of fit."""
    from conftest import SMALL, simulator
    from deccasadi.data.condition import FitCondition
    from deccasadi.fit.identify import IdentificationProblem
    from deccasadi.model.stimuli import condition

    sim = simulator(dt=0.01)
    amps = np.array([1.5, -0.5, 0.5])  # cycles 1-3: mean 0.5, spread 1 (the average's noise level 0.58)

    def conds(kind, rng):
        out = []
        for c in SMALL["conditions"]:
            st = condition(c, dt=0.01, period=SMALL["period"])
            K, n = 4, st.n
            r = sim.run(truth, st, K)
            t = np.arange(n) * st.dt
            per = {}
            for k in ("LS", "TS"):
                y = getattr(r, k)[:K * n].reshape(K, n)[1:]
                a = 4e-4 * np.sqrt(np.mean(y.mean(0) ** 2))  # s_res about 0.15 of the floor
                if kind == "change":
                    y = y + a * amps[:, None] * np.sin(2 * np.pi * 1.0 * t)[None, :]
                else:
                    y = y + a * 0.6 * rng.standard_normal(y.shape)
                per[k] = y
            out.append(FitCondition(c, st, {k: per[k].mean(0) for k in per},
                                    cycles={"indices": list(range(1, K)), **per}))
        return out

    rng = np.random.default_rng(3)
    at = {k: truth[k] for k in FIT6}
    changed = analyze(IdentificationProblem(conds("change", rng), base=truth, fitted=FIT6, cycles=4), at,
                      converged=True)
    assert changed.sigma_floored
    assert changed.lack_of_fit is not None and changed.lack_of_fit > 2
    assert changed.identifiable == [] and any("lack of fit" in n for n in changed.notes)
    white = analyze(IdentificationProblem(conds("white", rng), base=truth, fitted=FIT6, cycles=4), at,
                    converged=True)
    assert white.sigma_floored and white.noise_source == "cycles"
    assert white.lack_of_fit is None and white.identifiable


def test_a_parameter_on_its_bound_is_exactly_the_bound_and_passes_validation(make_small_problem, truth):
    """θ̃ on a log parameter's bound maps back to the bound itself, not to exp(log(bound)) a few
    ulps outside (a zoo case's base fit once failed validation with G_p,a = 5 + 1 ulp > 5)."""
    prob = make_small_problem(("g_pa", "g_fs", "t_fs"), truth)
    ms = prob.transcription()
    par = ms.par
    for th in (par.theta_upper, par.theta_lower):
        v = par.values(th)
        assert np.all(v <= par.upper) and np.all(v >= par.lower)
        prob.base.replace(**ms.fitted_values(th))  # validated against the registry's bounds: no error


def test_natural_variables_invert_and_their_derivative_is_right(make_small_problem, truth):
    """Parametrization's natural view z = p/s: θ̃ -> z -> θ̃ is the identity inside the bounds,
    z is p/s, and dθ̃/dz against central differences."""
    prob = make_small_problem(FIT6, truth)
    ms = MultipleShooting(prob.simulator, prob.objective(), prob.base, FIT6)
    par = ms.par
    assert par.log.any()  # the log branch is exercised
    th = par.theta({**prob.base.values, **{k: truth[k] * 1.1 for k in FIT6}})
    z = par.natural(th)
    np.testing.assert_allclose(z, par.values(th) / par.scale, rtol=1e-15)
    np.testing.assert_allclose(par.theta_of_natural(z), th, rtol=1e-12, atol=1e-14)
    h = 1e-6 * np.abs(z)
    fd = (par.theta_of_natural(z + h) - par.theta_of_natural(z - h)) / (2 * h)
    np.testing.assert_allclose(par.dtheta_dnatural(z), fd, rtol=1e-6)
    # outside the bounds: projected
    assert np.all(par.theta_of_natural(par.natural_upper * 2 + 1) <= par.theta_upper + 1e-12)


def test_a_second_minimum_as_good_as_the_fit_widens_its_interval():
    """r(θ) = a (θ₁ − 1)(θ₁ − 3) + b (θ₂ − 2) + noise has two minima as good as each other
    (θ₁ = 1 and 3). The linearisation at θ₁ = 1 calls θ₁ determined to 0.1 %; told of the
    other converged point, the report must not: θ₁'s interval covers 3 and θ₁ is unreliable,
    θ₂ (the same at both) stays identifiable. A point far worse than the threshold (θ₁ = 1.5)
    changes nothing."""
    rng = np.random.default_rng(0)
    N = 400
    a, b, e = rng.standard_normal(N), rng.standard_normal(N), 0.01 * rng.standard_normal(N)

    def res(p):
        return a * (p["t1"] - 1) * (p["t1"] - 3) + b * (p["t2"] - 2) + e

    class Model:
        param_names = ("t1", "t2")

    class Stub:  # a transcription: forward residual at a parameter point
        model, p_base = Model(), np.zeros(2)

        def theta_from_params(self, v):
            return dict(v)

        def residual(self, th):
            return res(th)

    class Problem:
        fitted = ("t1", "t2")

        def transcription(self):
            return Stub()

    best = {"t1": 1.0, "t2": 2.0}
    J = np.column_stack([-2 * a, b])
    plain = analyze(Problem(), best, r=res(best), J=J, converged=True)
    assert set(plain.identifiable) == {"t1", "t2"}
    assert plain.ci95[0][1] < 1.01  # narrow about 1: the linearisation cannot see θ₁ = 3
    two = analyze(Problem(), best, r=res(best), J=J, converged=True, alternatives=[{"t1": 3.0, "t2": 2.0}])
    assert two.identifiable == ["t2"] and "t1" in two.unreliable
    assert two.ci95[0][0] <= 1.0 and two.ci95[0][1] >= 3.0
    far = analyze(Problem(), best, r=res(best), J=J, converged=True, alternatives=[{"t1": 1.5, "t2": 2.0}])
    assert set(far.identifiable) == {"t1", "t2"}
    np.testing.assert_allclose(far.ci95, plain.ci95)


def test_a_time_budget_stops_the_multistart_between_starts_and_resuming_does_the_rest(make_small_problem, truth,
                                                                                       tmp_path):
    """``max_time``: the start begun runs to its end, the rest are named as not run (in the
    result and its message) and have no journal line; resumed without a budget, exactly those
    run, and the answer is the multistart's."""
    from deccasadi.errors import InputError
    from deccasadi.fit.identify import fit
    from deccasadi.fit.runner import read_journal

    prob = make_small_problem(("g_fs", "td_a"), truth, noise=1e-4, seed=3)
    with pytest.raises(InputError, match="max_time"):
        fit(prob, starts=3, max_time=0)
    # a start (a fresh worker process, the model loaded and fitted) lasts far longer than 0.3 s
    cut = fit(prob, starts=3, seed=1, workers=1, run_dir=tmp_path, max_time=0.3)
    assert [r["index"] for r in cut["starts"]] == [0] and cut["not_run"] == [1, 2]
    assert "2 of 3 start(s) not run" in cut["message"] and "not_run" in cut.to_json()
    assert len(read_journal(tmp_path / "starts.jsonl")) == 1
    full = fit(prob, starts=3, seed=1, workers=1, run_dir=tmp_path, resume=True)
    assert sorted(r["index"] for r in full["starts"]) == [0, 1, 2] and full["not_run"] == []
    assert len(read_journal(tmp_path / "starts.jsonl")) == 3 and "not run" not in full["message"]
    assert full["objective"] <= cut["objective"]


def test_cold_cache_builds_start_in_order_and_carry_no_index_list(make_small_problem, truth, tmp_path,
                                                                  monkeypatch):
    """A cold solve's critical build, the multiple-shooting sensitivities, starts first; the
    interval Function compiles beside it, and the end game's single-shooting sensitivities only
    after that. The sensitivities' C holds no constant as long as the output Jacobian (the row
    ordering was once a gather whose index list was most of the file)."""
    import re

    import casadi as ca

    import deccasadi.sim.compile as comp

    if comp.have_compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("DECCASADI_CACHE", str(tmp_path / "cache"))
    events = []
    start, finish = comp._start_build, comp._finish_build
    monkeypatch.setattr(comp, "_start_build", lambda fn, *a: events.append(("start", fn.name())) or start(fn, *a))
    monkeypatch.setattr(comp, "_finish_build", lambda b, so: events.append(("done", so.name)) or finish(b, so))
    prob = make_small_problem(FIT6, truth)
    ms = MultipleShooting(prob.simulator, prob.objective(), prob.base, FIT6)
    events.clear()
    ms.intervals.prefetch()
    assert [e for e, _ in events] == ["start", "start", "done", "start"], events
    assert [n for _, n in events[:2]] == ["ms_phi_jac", "ms_phi"] and events[3][1] == "ss_phi_sens", events
    assert events[2][1].startswith("ms_phi_") and not events[2][1].startswith("ms_phi_jac"), events
    assert ms.intervals.phi_jac_core is not None and ms.intervals.phi_sens is not None  # the builds finish
    assert not comp._PENDING
    jac, _ = ms.intervals._jac_function()
    cg = ca.CodeGenerator("probe_jac.c", {"with_header": False})
    cg.add(jac)
    cg.generate(str(tmp_path) + "/")
    src = (tmp_path / "probe_jac.c").read_text()
    sizes = [int(n) for n in re.findall(r"static const casadi_int casadi_s\d+\[(\d+)\]", src)]
    ncol = ms.model.nx + len(FIT6)
    assert sizes and max(sizes) < 2 * ncol * ms.L, (max(sizes), 2 * ncol * ms.L)
