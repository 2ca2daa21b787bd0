"""The effect library: nested in the base model, each with a visible moderate magnitude."""
import numpy as np
import pytest

from deccasadi.model.effects import EFFECTS, LIBRARY, parse_effect_arg
from deccasadi.errors import InputError
from deccasadi.metrics import vaf
from deccasadi.model.parameters import REGISTRY, ParameterSet
from deccasadi.model.stimuli import condition


@pytest.fixture(scope="module")
def reference(get_sim):
    P = ParameterSet.from_preset("subject2")
    st = condition("high", dt=0.01, period=8.0)
    return P, st, get_sim(dt=0.01).run(P, st, 3)


@pytest.mark.parametrize("name", list(EFFECTS))
def test_effect_at_null_reproduces_the_base_model(name, reference, get_sim):
    P, st, base = reference
    e = EFFECTS[name]
    r = get_sim(dt=0.01, effects=(name,)).run(P.replace(**e.null()), st, 3)
    np.testing.assert_allclose(r.LS, base.LS, rtol=0, atol=1e-13)
    np.testing.assert_allclose(r.TS, base.TS, rtol=0, atol=1e-13)


# the generic augmentations have no documented magnitude (their shapes are fitted), so only the
# named effects are held to "moderate"
@pytest.mark.parametrize("name", [n for n in EFFECTS if n != "vestibular_bias" and not EFFECTS[n].augmentation])
def test_moderate_magnitude_changes_the_sway(name, reference, get_sim):
    P, st, base = reference
    e = EFFECTS[name]
    r = get_sim(dt=0.01, effects=(name,)).run(P.replace(**e.moderate), st, 3)
    avg, ref = r.average(), base.average()
    v = min(vaf(avg[k], ref[k]) for k in ("LS", "TS"))
    assert v < 0.9995, f"{name} at its moderate magnitude barely changes the sway (VAF {v:.5f})"
    assert v > 0.5, f"{name} at its moderate magnitude is not moderate (VAF {v:.3f})"


def test_vestibular_bias_is_a_lean_that_zero_mean_sway_hides(reference, get_sim):
    """The bias tilts the body (the set point moves) but barely changes the zero-mean sway:
    a documented limit of what zero-mean data can show (docs/model.md, "Effects")."""
    P, st, base = reference
    b = EFFECTS["vestibular_bias"].moderate["b_ves"]
    r = get_sim(dt=0.01, effects=("vestibular_bias",)).run(P.replace(b_ves=b), st, 3)
    n = st.n
    assert abs(r.TS[-n:].mean() - base.TS[-n:].mean()) > 0.5 * b
    avg, ref = r.average(), base.average()
    assert min(vaf(avg[k], ref[k]) for k in ("LS", "TS")) > 0.99  # a lean: far less than its sway effect


def test_every_effect_is_documented_in_the_registry():
    for e in EFFECTS.values():
        assert e.meaning and e.moderate
        for p in e.params:
            reg = REGISTRY[p.name]
            assert reg.group == "effect" and reg.unit and reg.meaning
            assert reg.lower <= reg.default <= reg.upper
            assert reg.lower <= e.moderate.get(p.name, reg.default) <= reg.upper
    assert "torque_saturation" not in LIBRARY and set(LIBRARY) >= {
        "activation_lag", "torque_feedback", "integral_control", "ankle_stiffness_cubic", "vestibular_bias",
        "force_lag"}


def test_effect_arguments():
    assert parse_effect_arg("force_lag") == ("force_lag", {"tau_f": EFFECTS["force_lag"].moderate["tau_f"]})
    assert parse_effect_arg("torque_feedback:g_tf=0.2") == ("torque_feedback", {"g_tf": 0.2, "tau_tf": EFFECTS["torque_feedback"].moderate["tau_tf"]})
    with pytest.raises(InputError, match="unknown effect"):
        parse_effect_arg("nonsense")
    with pytest.raises(InputError, match="must be a number"):
        parse_effect_arg("force_lag:tau_f=abc")


def test_threshold_augmentation_is_the_models_dead_zone_at_its_entry_point(reference, get_sim):
    """The generic threshold at the vestibular sensor against the out-of-library vestibular
    dead zone written separately (same dead zone, smoothing widths 5e-6 apart), and a small
    threshold moves the sway (the family is not flat at its null, so a score test can see it)."""
    P, st, base = reference
    T = 0.004
    a = get_sim(dt=0.01, effects=("aug_threshold_vestibular_sensor",)).run(P.replace(t_vestibular_sensor=T), st, 3)
    b = get_sim(dt=0.01, effects=("vestibular_dead_zone",)).run(P.replace(t_vdz=T), st, 3)
    assert min(vaf(a.average()[k], b.average()[k]) for k in ("LS", "TS")) > 0.9999
    assert min(vaf(a.average()[k], base.average()[k]) for k in ("LS", "TS")) < 0.9995
    small = get_sim(dt=0.01, effects=("aug_threshold_vestibular_sensor",)).run(P.replace(t_vestibular_sensor=1e-4), st, 3)
    assert np.max(np.abs(small.TS - base.TS)) > 1e-7


def test_cross_joint_augmentations_carry_a_passive_coupling(reference, get_sim):
    """Three transcriptions of one ankle–hip stiffness coupling k (the out-of-library
    effect, written separately): the symmetric coupling augmentation at g = k/√(k_a k_h), and
    the two one-directional passive cross terms together at g = k/k_a and k/k_h. Each
    one-directional term alone is a different model (the coupling is not one-sided)."""
    P, st, base = reference
    k = 60.0
    ka, kh = P["kpas_a"], P["kpas_h"]
    ref = get_sim(dt=0.01, effects=("hip_ankle_coupling",)).run(P.replace(k_ah=k), st, 3)
    sym = get_sim(dt=0.01, effects=("aug_cross_ankle_hip_passive",)).run(
        P.replace(x_ankle_hip_passive=k / np.sqrt(ka * kh)), st, 3)
    both = get_sim(dt=0.01, effects=("aug_cross_ankle_passive", "aug_cross_hip_passive")).run(
        P.replace(x_ankle_passive=k / ka, x_hip_passive=k / kh), st, 3)
    one = get_sim(dt=0.01, effects=("aug_cross_ankle_passive",)).run(P.replace(x_ankle_passive=k / ka), st, 3)
    for r in (sym, both):
        np.testing.assert_allclose(r.LS, ref.LS, rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.TS, ref.TS, rtol=0, atol=1e-12)
    assert np.max(np.abs(ref.TS - base.TS)) > 1e-4
    assert np.max(np.abs(one.TS - ref.TS)) > 0.05 * np.max(np.abs(ref.TS - base.TS))


@pytest.mark.parametrize("entry", ["ankle_actuator", "hip_command"])
def test_cross_joint_augmentation_moves_the_sway(entry, reference, get_sim):
    """The actuator/command cross terms are not flat at their null (a score test sees them)
    and grow with their gain."""
    P, st, base = reference
    name, pn = f"aug_cross_{entry}", f"x_{entry}"
    sim = get_sim(dt=0.01, effects=(name,))
    d1 = np.max(np.abs(sim.run(P.replace(**{pn: 0.002}), st, 3).TS - base.TS))
    d2 = np.max(np.abs(sim.run(P.replace(**{pn: 0.02}), st, 3).TS - base.TS))
    assert 1e-7 < d1 < d2


@pytest.mark.parametrize("c", [0.7, 0.0, -0.4])
def test_static_shape_curve_is_the_models_map(c):
    """The report's curve (numbers) and the model's map (CasADi) are one function: equal on
    both branches, odd, the identity at c = 0."""
    import casadi as ca

    from deccasadi.model.effects import odd_shape

    x = np.linspace(-0.12, 0.12, 25)
    cs = ca.SX.sym("c")
    f = ca.Function("f", [cs], [odd_shape(ca.DM(x), cs, 0.05)])
    np.testing.assert_allclose(odd_shape(x, c, 0.05), np.asarray(f(c)).ravel(), rtol=1e-14, atol=0)
    np.testing.assert_allclose(odd_shape(-x, c, 0.05), -odd_shape(x, c, 0.05), atol=1e-15)
    if c == 0.0:
        np.testing.assert_allclose(odd_shape(x, c, 0.05), x)


def test_estimate_entry_points_act_on_the_estimate_before_its_conversion(reference, get_sim):
    """At a disturbance-estimate entry point the map acts on the accurate estimate of Appendix
    A.B (Eq. 20 for the tilt velocity: ts_dot − tl_dot − lf_dot, recomputed here from the
    recorded sensor signals) and its result is what the conversion box reads: the recorded
    estimate is the map of that sum, for the static family and for the out-of-library tanh
    saturation, and the sway moves."""
    from deccasadi.model.effects import ENTRY_POINTS, odd_shape

    P, st, base = reference
    sig = ["fs_dot_est", "ts_dot", "tl_dot", "lf_dot"]
    X = ENTRY_POINTS["tilt_velocity_estimate"][2]
    for name, pv, f in (("aug_static_tilt_velocity_estimate", {"c3_tilt_velocity_estimate": 0.7},
                         lambda x: odd_shape(x, 0.7, X)),
                        ("tilt_estimate_saturation", {"c_tsat": 3.0}, lambda x: np.tanh(3.0 * x) / 3.0)):
        r = get_sim(dt=0.01, effects=(name,)).run(P.replace(**pv), st, 3, signals=sig)
        s = r.signals
        accurate = s["ts_dot"] - s["tl_dot"] - s["lf_dot"]
        assert np.max(np.abs(accurate)) > 0.1  # the map's nonlinear part is exercised
        np.testing.assert_allclose(s["fs_dot_est"], f(accurate), rtol=0, atol=1e-12)
        assert np.max(np.abs(r.TS - base.TS)) > 1e-4


def test_static_family_matches_the_tanh_saturation_to_its_curvature(reference, get_sim):
    """Two transcriptions of a weak saturation of the tilt velocity estimate: tanh(cx)/c ≈
    x − c²x³/3 and the static family's x(1 + c₃(x/X)²)^(−1/2) ≈ x − c₃x³/(2X²) agree to third
    order at c₃ = 2c²X²/3, so their sways nearly coincide while both move away from the base."""
    from deccasadi.model.effects import ENTRY_POINTS

    P, st, base = reference
    c, X = 0.3, ENTRY_POINTS["tilt_velocity_estimate"][2]
    a = get_sim(dt=0.01, effects=("tilt_estimate_saturation",)).run(P.replace(c_tsat=c), st, 3)
    b = get_sim(dt=0.01, effects=("aug_static_tilt_velocity_estimate",)).run(
        P.replace(c3_tilt_velocity_estimate=2 * c ** 2 * X ** 2 / 3), st, 3)
    moved = np.max(np.abs(a.TS - base.TS))
    assert moved > 1e-5
    assert np.max(np.abs(a.TS - b.TS)) < 0.05 * moved
