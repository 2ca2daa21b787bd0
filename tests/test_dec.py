"""The DEC blocks: each disturbance estimate against the true disturbance, and stability."""
import numpy as np
import pytest

from deccasadi.model import plant
from deccasadi.model.dec import INPUTS, ModelSpec, build_model
from deccasadi.errors import FallError
from deccasadi.model.parameters import FITTED, PRESETS, ParameterSet
from deccasadi.model.stimuli import condition


def _ideal(params):
    """Gains 1, thresholds 0 (weights as given): every estimate should be accurate."""
    ch = {}
    for n in FITTED:
        if n.startswith("g_"):
            ch[n] = 1.0
        if n.startswith("t_") or n in ("t_f1", "t_f2"):
            ch[n] = 0.0
    return params.replace(**ch)


@pytest.fixture(scope="module")
def model():
    return build_model(ModelSpec(dt=0.01))


def _probe(model, params, q, qd, u, T_act_h, T_act_a):
    """Every internal signal at one constructed state: the delay lines hold constant commands
    (Keys weights sum to 1, so the delayed torques are exactly those constants)."""
    x = np.zeros(model.nx)
    x[model.state_slice("q")] = q
    x[model.state_slice("qd")] = qd
    x[model.state_slice("buf_h")] = T_act_h
    x[model.state_slice("buf_a")] = T_act_a
    p = model.param_vector(params)
    w = np.asarray(model.weights(p)).ravel()
    uv = np.array([u.get(k, 0.0) for k in INPUTS])
    s = np.asarray(model.probe(x, uv, p, w)).ravel()
    return dict(zip(model.signal_names, s))


def _random_case(rng, scale=0.02):
    q = rng.uniform(-1, 1, 2) * scale
    qd = rng.uniform(-1, 1, 2) * scale * 5
    u = {"FS": rng.uniform(-1, 1) * scale, "FS_dot": rng.uniform(-0.1, 0.1), "VS": rng.uniform(-1, 1) * scale,
         "VS_dot": rng.uniform(-0.1, 0.1), "VS_ddot": rng.uniform(-0.5, 0.5), "F_h": rng.uniform(-30, 30),
         "F_s": rng.uniform(-15, 15), "a_b": rng.uniform(-0.2, 0.2)}
    return q, qd, u, rng.uniform(-20, 20), rng.uniform(-60, 60)


def test_sensory_estimates_are_exact(model, start, rng):
    P = _ideal(start)
    for _ in range(20):
        q, qd, u, Th, Ta = _random_case(rng)
        s = _probe(model, P, q, qd, u, Th, Ta)
        qdd = plant.accelerations(q, qd, s["T_a"], s["T_h"], u["F_h"], u["F_s"], P, base_accel=u["a_b"])
        assert s["vs_est"] == pytest.approx(u["VS"], abs=1e-14)  # visual-scene estimate = VS
        assert s["vs_dot_est"] == pytest.approx(u["VS_dot"], abs=1e-14)
        assert s["ts"] == pytest.approx(q[1], abs=1e-14)  # fused trunk angle = TS
        assert s["ts_dot"] == pytest.approx(qd[1], abs=1e-14)
        assert s["ts_ddot"] == pytest.approx(qdd[1], rel=1e-9, abs=1e-12)  # ideal differentiation
        assert s["ls_dot_est"] == pytest.approx(qd[0], abs=1e-14)  # leg-space tilt velocity
        assert s["fs_dot_est"] == pytest.approx(u["FS_dot"], abs=1e-14)  # foot-space tilt velocity = FS rate
        assert s["T_act_h"] == pytest.approx(Th) and s["T_act_a"] == pytest.approx(Ta)


def test_torque_estimates_match_true_torques(model, start, rng):
    """Torque estimates against the torques computed from the plant (small-angle errors only)."""
    P = _ideal(start)
    b = {k: P[k] for k in plant.PLANT_BODY}
    for scale in (0.02, 0.005):
        errs = []
        for _ in range(20):
            q, qd, u, Th, Ta = _random_case(rng, scale)
            s = _probe(model, P, q, qd, u, Th, Ta)
            LS, TS = q
            qdd = plant.accelerations(q, qd, s["T_a"], s["T_h"], u["F_h"], u["F_s"], P, base_accel=u["a_b"])
            hip_acc = u["a_b"] + b["l_l"] * (np.cos(LS) * qdd[0] - np.sin(LS) * qd[0] ** 2)
            true = {
                "T_ih": -b["m_t"] * b["h_t"] * hip_acc,  # inertial torque of the trunk about the hip
                "T_gh": b["m_t"] * b["g"] * b["h_t"] * np.sin(TS),  # gravity on the trunk
                "T_eh": u["F_s"] * b["h_s"] * np.cos(TS) + s["T_pas_h"],  # moment of F_s (+ passive, not subtracted)
                "T_ga": b["g"] * ((b["m_l"] * b["h_l"] + b["m_t"] * b["l_l"]) * np.sin(LS) + b["m_t"] * b["h_t"] * np.sin(TS)),
            }
            ref = {"T_ih": 5.0, "T_gh": 1.0, "T_eh": 5.0, "T_ga": 5.0}
            errs.append(max(abs(s[k] - true[k]) / (abs(true[k]) + ref[k]) for k in true))
        err = max(errs)
        if scale == 0.02:
            err_big = err
        else:
            # small-angle errors shrink with the square of the amplitude
            assert err < 1e-3
            assert err < err_big / 4


def test_external_ankle_torque_in_rigid_motion(model, start, rng):
    """With the hip held straight (LS = TS, equal accelerations), T_e,a equals the moments of
    F_h and F_s about the ankle plus the passive ankle torque (the coupling term vanishes)."""
    P = _ideal(start)
    b = {k: P[k] for k in plant.PLANT_BODY}
    for _ in range(10):
        th, om = rng.uniform(-0.003, 0.003), rng.uniform(-0.01, 0.01)
        q, qd = np.array([th, th]), np.array([om, om])
        Fh, Fs, Ta = rng.uniform(-30, 30), rng.uniform(-15, 15), rng.uniform(-40, 40)
        u = {"F_h": Fh, "F_s": Fs}
        # hip torque that keeps the accelerations equal: solve M [a, a] = f(Ta, Th) for (a, Th)
        s0 = _probe(model, P, q, qd, u, 0.0, Ta)
        acc = lambda Th: plant.accelerations(q, qd, s0["T_a"], Th + s0["T_pas_h"], Fh, Fs, P)  # noqa: E731
        d0, d1 = np.diff(acc(0.0))[0], np.diff(acc(1.0))[0]
        Th = -d0 / (d1 - d0)
        s = _probe(model, P, q, qd, u, Th, Ta)
        qdd = plant.accelerations(q, qd, s["T_a"], s["T_h"], Fh, Fs, P)
        assert abs(qdd[0] - qdd[1]) < 1e-9
        true = Fh * b["l_l"] * np.cos(th) + Fs * (b["l_l"] + b["h_s"]) * np.cos(th) + s["T_pas_a"]
        assert s["T_ea"] == pytest.approx(true, rel=2e-3, abs=0.02)


@pytest.mark.parametrize("preset", list(PRESETS))
def test_presets_stay_upright_and_periodic(preset, get_sim):
    sim = get_sim(dt=0.01)
    P = ParameterSet.from_preset(preset)
    for c in ("low", "med", "high"):
        r = sim.run(P, condition(c, dt=0.01))  # raises FallError on a fall
        assert np.max(np.abs(r.LS)) < 0.15 and np.max(np.abs(r.TS)) < 0.15
        assert r.periodicity() < 0.02


def test_sharp_dead_zones_also_stay_upright(get_sim):
    sim = get_sim(dt=0.01, smooth=False)
    for preset in ("start", "subject1"):
        r = sim.run(ParameterSet.from_preset(preset), condition("high", dt=0.01))
        assert np.max(np.abs(r.LS)) < 0.15


def test_a_fall_is_reported_with_time_and_condition(start, get_sim):
    sim = get_sim(dt=0.01)
    # K_P,a (1 + G_g,a) + K_pas,a below m_b g h_b: too little ankle stiffness, the body falls
    weak = start.replace(kp_a=0.1 * start["kp_a"])
    with pytest.raises(FallError) as e:
        sim.run(weak, condition("med", dt=0.01))
    assert "condition 'med'" in str(e.value) and e.value.time is not None and e.value.time >= 0


def test_smooth_model_approaches_sharp_model_as_width_shrinks(start, get_sim):
    sharp = get_sim(dt=0.01, smooth=False).run(start, condition("high", dt=0.01)).average()
    diffs = []
    for kappa in (0.1, 0.01):
        sm = get_sim(dt=0.01, kappa=kappa).run(start, condition("high", dt=0.01)).average()
        diffs.append(np.max(np.abs(sm["LS"] - sharp["LS"])))
    assert diffs[1] < diffs[0]


def test_a_plain_mapping_of_values_simulates_as_its_parameter_set(get_sim):
    """``PRESETS["subject2"]`` (a dict without the body's values) once gave NaN sway and a
    'fall' at t = 0.01 s; it is now read as ``ParameterSet.from_mapping`` reads it."""
    from deccasadi.errors import InputError

    sim = get_sim(dt=0.01)
    c = condition("low", dt=0.01)
    a = sim.run(PRESETS["subject2"], c, 2)
    b = sim.run(ParameterSet.from_preset("subject2"), c, 2)
    assert np.array_equal(a.LS, b.LS) and np.array_equal(a.TS, b.TS)
    with pytest.raises(InputError, match="expected a ParameterSet"):
        sim.run([1.0, 2.0], c, 2)
