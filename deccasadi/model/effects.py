"""The effect library: switchable extensions of the DEC model.

Every effect is *nested*: at its null value (the registry default of each of its
parameters) the model with the effect switched on reproduces the base model
exactly (``tests/test_effects.py`` checks it). An effect declares its parameters
(registered in the one parameter registry, group "effect"), its extra states
(zero initially) and hooks into the stages of a model step
(``dec/closedloop.py``):

``inputs``    transform the stimuli (e.g. rod forces through a lag)
``actuator``  act on the delayed active torques
``passive``   add to the passive joint torques
``sensors``   bias a sensory signal (before the sensors are read)
``sensed``    transform a sensed signal (after the sensors are read)
``estimated`` transform a disturbance estimate (after Appendix A.B's estimates, before the
              conversion boxes apply their gains, thresholds and filters)
``command``   add to the PD commands
``update``    next values of the effect's own states

``moderate`` is the documented moderate magnitude used by
``deccasadi simulate --effect NAME``. ``score`` names the parameters whose score
(Lagrange-multiplier) statistic at the null value ranks the effect; the others
are nuisance parameters held at their defaults for that test. Effects with
``library=False`` exist to test discovery on an effect it does not know.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca

from ..errors import InputError
from .parameters import Parameter, register_effect_parameter

__all__ = ["Effect", "EFFECTS", "LIBRARY", "AUGMENTATIONS", "ENTRY_POINTS", "CROSS_PARTNER", "COUPLING_ENTRY", "entry_words",
           "parse_effect_arg", "null_values",
           "moderate_values"]


@dataclass(frozen=True)
class Effect:
    name: str
    meaning: str
    params: tuple  # of Parameter
    moderate: dict
    score: tuple
    states: tuple = ()
    hooks: dict = field(default_factory=dict)
    library: bool = True
    augmentation: str | None = None  # the entry point of a generic augmentation
    #: values of a nuisance parameter of the score test (not in ``score``) at which the score is
    #: also evaluated; the test takes the largest (a sup-score: the nuisance is not identified at
    #: the null), its p-value corrected for the grid's size (Bonferroni), and the refit starts at
    #: the best value. Empty: the nuisance stays at its registry default.
    score_grid: dict = field(default_factory=dict)

    @property
    def param_names(self) -> tuple:
        return tuple(p.name for p in self.params)

    def null(self) -> dict:
        return {p.name: p.default for p in self.params}

    def at_null(self, values: dict, rel: float = 1e-6) -> bool:
        """Whether ``values`` (some of this effect's parameters) sit at the null, to ``rel`` of
        each parameter's range (a fit at its bound stops that close): the model with the effect
        is then the base model."""
        return all(abs(values[p.name] - p.default) <= rel * (p.upper - p.lower) for p in self.params if p.name in values)


def _par(effect, name, symbol, unit, null, lower, upper, meaning, kind="effect"):
    p = Parameter(name, symbol, unit, "effect", null, lower, upper, meaning, kind, effect=effect)
    register_effect_parameter(p)
    return p


def _implicit_lag(z, target, tau, dt):
    """Backward-Euler first-order lag τż = target − z: exactly ``target`` at τ = 0,
    with a non-zero derivative in τ there (so a score test can see it)."""
    return (tau * z + dt * target) / (tau + dt)


# --- activation_lag ------------------------------------------------------------------
def _act_actuator(ctx, e):
    s, p, x, dt = ctx.sig, ctx.p, ctx.x, ctx.dt
    s["T_act_a"] = _implicit_lag(x["activation_lag.z_a"], s["T_act_a"], p["tau_act_a"], dt)
    s["T_act_h"] = _implicit_lag(x["activation_lag.z_h"], s["T_act_h"], p["tau_act_h"], dt)


def _act_update(ctx, e):
    ctx.nxt["activation_lag.z_a"] = ctx.sig["T_act_a"]
    ctx.nxt["activation_lag.z_h"] = ctx.sig["T_act_h"]


# --- torque_feedback ---------------------------------------------------------------------
def _tf_command(ctx, e):
    s, p = ctx.sig, ctx.p
    s["u_tf"] = p["g_tf"] * ctx.x["torque_feedback.lp"]
    s["u_a"] = s["u_a"] + s["u_tf"]


def _tf_update(ctx, e):
    from .blocks import lowpass1_step

    tau = ctx.p["tau_tf"]
    ctx.nxt["torque_feedback.lp"] = lowpass1_step(ctx.x["torque_feedback.lp"], ctx.sig["T_act_a"],
                                                  1 / (2 * 3.141592653589793 * tau), ctx.dt)


# --- integral_control --------------------------------------------------------------------
def _int_command(ctx, e):
    s, p = ctx.sig, ctx.p
    s["u_int"] = -p["kp_a"] * p["ki_a"] * ctx.x["integral_control.ie"]
    s["u_a"] = s["u_a"] + s["u_int"]


def _int_update(ctx, e):
    ctx.nxt["integral_control.ie"] = ctx.x["integral_control.ie"] + ctx.dt * ctx.sig["e_a"]


# --- ankle_stiffness_cubic ---------------------------------------------------------------
def _cubic_passive(ctx, e):
    s, p, u = ctx.sig, ctx.p, ctx.u
    lf = s["LS"] - u["FS"]
    if ctx.gains is not None and "cubic_a" in ctx.gains:
        # the quasi-linear loop (model/linear.py): lf³ replaced by its describing gain κ·lf,
        # κ = Σ lf⁴ / Σ lf² over the ankle angle that reaches it (statistical linearisation)
        s["T_pas_a"] = s["T_pas_a"] - p["k3_a"] * ctx.gains["cubic_a"] * lf
    else:
        s["T_pas_a"] = s["T_pas_a"] - p["k3_a"] * lf**3


# --- vestibular_bias ---------------------------------------------------------------------
def _bias_sensors(ctx, e):
    ctx.sig["vestibular_offset"] = ctx.p["b_ves"]


# --- force_lag ---------------------------------------------------------------------------
def _force_inputs(ctx, e):
    u, x, p, dt = ctx.u, ctx.x, ctx.p, ctx.dt
    ctx.sig["F_h_applied"] = _implicit_lag(x["force_lag.z_h"], u["F_h"], p["tau_f"], dt)
    ctx.sig["F_s_applied"] = _implicit_lag(x["force_lag.z_s"], u["F_s"], p["tau_f"], dt)
    u["F_h"], u["F_s"] = ctx.sig["F_h_applied"], ctx.sig["F_s_applied"]


def _force_update(ctx, e):
    ctx.nxt["force_lag.z_h"] = ctx.sig["F_h_applied"]
    ctx.nxt["force_lag.z_s"] = ctx.sig["F_s_applied"]


# --- tilt_scale --------------------------------------------------------------------------
def _tilt_inputs(ctx, e):
    ctx.u["FS"] = ctx.p["s_fs"] * ctx.u["FS"]
    ctx.u["FS_dot"] = ctx.p["s_fs"] * ctx.u["FS_dot"]


# --- torque_saturation (not in the library: a test of discovery) ----------------------------
def _sat_actuator(ctx, e):
    s, p = ctx.sig, ctx.p
    c = p["c_sat"]  # 1 / saturation torque; 0 = no saturation
    T = s["T_act_a"]
    # T / sqrt(1 + (cT)^2): equals T at c = 0, saturates at ±1/c
    s["T_act_a"] = T / ca.sqrt(1 + (c * T) ** 2)


# --- hip_ankle_coupling, vestibular_dead_zone (not in the library: tests of discovery) -----------
def _joint_angles(ctx):
    """(ankle, hip) joint angles: leg to foot (support surface), trunk to leg."""
    s, u = ctx.sig, ctx.u
    return s["LS"] - u["FS"], s["TS"] - s["LS"]


def _coupling_passive(ctx, e):
    s, p = ctx.sig, ctx.p
    lf, tl = _joint_angles(ctx)
    k = p["k_ah"]  # a biarticular-like passive coupling: each joint's torque depends on the other's angle
    s["T_pas_a"] = s["T_pas_a"] - k * tl
    s["T_pas_h"] = s["T_pas_h"] - k * lf


def _vdz_sensed(ctx, e):
    from .blocks import dead_zone_smooth

    T = ctx.p["t_vdz"]
    ctx.sig["ts_ves"] = dead_zone_smooth(ctx.sig["ts_ves"], T, 0.1 * T + 1e-6)


# --- proprioceptive_delay (not in the library: a test of discovery) ---------------------------
#: stages of the cascade that stands in for a transport delay: 1/(1 + sτ/4)⁴ ≈ e^(−sτ), dt-free
#: and smooth in τ (no fractional delay line), and not the first-order lag of any augmentation
PD_STAGES = 4


def _pdelay_sensed(ctx, e):
    s, p = ctx.sig, ctx.p
    tau = p["tau_pd"] / PD_STAGES
    v = s["lf"]
    for i in range(PD_STAGES):
        v = _implicit_lag(ctx.x[f"{e.name}.z{i}"], v, tau, ctx.dt)
        s[f"_pd_z{i}"] = v
    s["lf"] = v


def _pdelay_update(ctx, e):
    for i in range(PD_STAGES):
        ctx.nxt[f"{e.name}.z{i}"] = ctx.sig[f"_pd_z{i}"]


# --- tilt_estimate_saturation (not in the library: a test of discovery) -----------------------
def tanh_saturation(x, c):
    """tanh(c·x)/c: the identity at c = 0 (a series there: no 0/0), saturating at ±1/c."""
    z = c * x
    series = x * (1 - z ** 2 / 3 + 2 * z ** 4 / 15)
    # if_else evaluates both branches: the guarded divisor keeps the unused one finite at c = 0
    return ca.if_else(ca.fabs(z) < 1e-3, series, ca.tanh(z) / ca.if_else(c == 0, 1, c))


def _tsat_estimated(ctx, e):
    ctx.sig["fs_dot_est"] = tanh_saturation(ctx.sig["fs_dot_est"], ctx.p["c_tsat"])


_E = [
    Effect(
        "activation_lag",
        "first-order muscle activation dynamics on the active ankle and hip torques",
        (_par("activation_lag", "tau_act_a", r"\tau_{act,a}", "s", 0.0, 0.0, 0.3, "activation time constant of the ankle muscles"),
         _par("activation_lag", "tau_act_h", r"\tau_{act,h}", "s", 0.0, 0.0, 0.3, "activation time constant of the hip muscles")),
        moderate={"tau_act_a": 0.01, "tau_act_h": 0.01},
        score=("tau_act_a", "tau_act_h"),
        states=(("z_a", 1), ("z_h", 1)),
        hooks={"actuator": _act_actuator, "update": _act_update},
    ),
    Effect(
        "torque_feedback",
        "positive feedback of the active ankle torque through a slow low-pass (Peterka's torque feedback)",
        (_par("torque_feedback", "g_tf", "G_{tf}", "1", 0.0, 0.0, 1.0, "gain of the positive ankle-torque feedback"),
         _par("torque_feedback", "tau_tf", r"\tau_{tf}", "s", 5.0, 0.5, 30.0, "time constant of the torque-feedback low-pass",
              "time_constant")),
        moderate={"g_tf": 0.35, "tau_tf": 2.0},
        score=("g_tf",),
        states=(("lp", 1),),
        hooks={"command": _tf_command, "update": _tf_update},
    ),
    Effect(
        "integral_control",
        "an integral term in the ankle controller (slow removal of a steady ankle error)",
        (_par("integral_control", "ki_a", "K_{I,a}", "1/s", 0.0, 0.0, 5.0, "integral gain of the ankle controller, relative to K_P,a"),),
        moderate={"ki_a": 0.25},
        score=("ki_a",),
        states=(("ie", 1),),
        hooks={"command": _int_command, "update": _int_update},
    ),
    Effect(
        "ankle_stiffness_cubic",
        "a cubic (stiffening) term in the passive ankle stiffness",
        (_par("ankle_stiffness_cubic", "k3_a", "K_{3,a}", "N*m/rad^3", 0.0, 0.0, 5e6, "cubic passive ankle stiffness"),),
        moderate={"k3_a": 1e5},
        score=("k3_a",),
        hooks={"passive": _cubic_passive},
    ),
    Effect(
        "vestibular_bias",
        "a constant offset in the vestibular trunk-angle signal (a lean set point)",
        (_par("vestibular_bias", "b_ves", "b_{ves}", "rad", 0.0, -0.1, 0.1, "offset of the vestibular trunk-in-space angle"),),
        moderate={"b_ves": 0.04},
        score=("b_ves",),
        hooks={"sensors": _bias_sensors},
    ),
    Effect(
        "force_lag",
        "the rod forces reach the body through a first-order lag (the measured force leads the applied one)",
        (_par("force_lag", "tau_f", r"\tau_F", "s", 0.0, 0.0, 0.3, "time constant of the force transmission lag"),),
        moderate={"tau_f": 0.06},
        score=("tau_f",),
        states=(("z_h", 1), ("z_s", 1)),
        hooks={"inputs": _force_inputs, "update": _force_update},
    ),
    Effect(
        "tilt_scale",
        "the support surface moved by a factor times the nominal tilt (platform calibration)",
        (_par("tilt_scale", "s_fs", "s_{FS}", "1", 1.0, 0.3, 3.0, "ratio of the real to the nominal support-surface tilt"),),
        moderate={"s_fs": 1.15},
        score=("s_fs",),
        hooks={"inputs": _tilt_inputs},
    ),
    Effect(
        "torque_saturation",
        "the active ankle torque saturates smoothly (weak ankle muscles); not in the discovery library",
        (_par("torque_saturation", "c_sat", "c_{sat}", "1/(N*m)", 0.0, 0.0, 1.0, "inverse of the ankle torque saturation level"),),
        moderate={"c_sat": 1 / 100.0},
        score=("c_sat",),
        hooks={"actuator": _sat_actuator},
        library=False,
    ),
    Effect(
        "hip_ankle_coupling",
        "a passive coupling of ankle and hip (each joint's passive torque depends on the other's angle); "
        "not in the discovery library",
        (_par("hip_ankle_coupling", "k_ah", "k_{ah}", "N*m/rad", 0.0, -300.0, 300.0,
              "passive ankle-hip coupling stiffness"),),
        moderate={"k_ah": 60.0},
        score=("k_ah",),
        hooks={"passive": _coupling_passive},
        library=False,
    ),
    Effect(
        "proprioceptive_delay",
        "an extra transport delay of the proprioceptive ankle-angle signal (four cascaded lags of τ/4); "
        "not in the discovery library",
        (_par("proprioceptive_delay", "tau_pd", r"\tau_{pd}", "s", 0.0, 0.0, 0.2,
              "extra delay of the proprioceptive ankle-angle signal"),),
        moderate={"tau_pd": 0.04},
        score=("tau_pd",),
        states=tuple((f"z{i}", 1) for i in range(PD_STAGES)),
        hooks={"sensed": _pdelay_sensed, "update": _pdelay_update},
        library=False,
    ),
    Effect(
        "tilt_estimate_saturation",
        "the support-surface tilt velocity estimate saturates (tanh) before its conversion box: tilts faster "
        "than ≈ 1/c are compensated as if slower; not in the discovery library",
        (_par("tilt_estimate_saturation", "c_tsat", "c_{tsat}", "s/rad", 0.0, 0.0, 50.0,
              "inverse of the saturation level of the tilt velocity estimate"),),
        moderate={"c_tsat": 1.5},
        score=("c_tsat",),
        hooks={"estimated": _tsat_estimated},
        library=False,
    ),
    Effect(
        "vestibular_dead_zone",
        "a dead zone on the vestibular trunk-in-space signal (a sensory threshold the model does not have); "
        "not in the discovery library",
        (_par("vestibular_dead_zone", "t_vdz", "T_{vdz}", "rad", 0.0, 0.0, 0.05,
              "threshold of the vestibular dead zone"),),
        moderate={"t_vdz": 0.004},
        score=("t_vdz",),
        hooks={"sensed": _vdz_sensed},
        library=False,
    ),
]

# --- generic augmentations: beyond the library ----------------------------------------------
#: Where a generic augmentation can enter the loop: (stage, signal, typical magnitude X, words).
#: A "threshold" augmentation is the model's own dead zone with its threshold fitted (gain 0
#: for signals inside it — what the static shape, gain 1 at small signals, cannot carry).
#: A "static" augmentation shapes the signal by a monotone odd map x → x·(1 + c(x/X)²)^(∓1/2)
#: (c > 0: the gain falls at large |x|, saturation-like; c < 0: it grows); a "dynamic" one
#: blends in a first-order lag,
#: x → x + g·(lag_τ(x) − x) (g > 0: the signal lags, g < 0: it leads). Both are the identity
#: at c = 0 or g = 0 (nested), and both have one score parameter (τ is a nuisance of the score
#: test, free in the refit). docs/model.md, "Beyond the library".
ENTRY_POINTS = {
    "ankle_actuator": ("actuator", "T_act_a", 30.0, "active ankle torque (actuator)"),
    "hip_actuator": ("actuator", "T_act_h", 10.0, "active hip torque (actuator)"),
    "ankle_command": ("command", "u_a", 30.0, "ankle PD command"),
    "hip_command": ("command", "u_h", 10.0, "hip PD command"),
    "ankle_passive": ("passive", "lf", 0.05, "passive ankle torque (of the ankle angle)"),
    "hip_passive": ("passive", "tl", 0.05, "passive hip torque (of the hip angle)"),
    "vestibular_sensor": ("sensed", "ts_ves", 0.05, "vestibular trunk-in-space signal (sensor)"),
    "ankle_proprioception": ("sensed", "lf", 0.05, "ankle angle sensed by proprioception (sensor)"),
    # the seven disturbance estimates (Appendix A.B), before their conversion boxes; X about twice
    # their RMS in the BalRoom-like low condition (every Table IIa preset: docs/model.md)
    "hip_inertial_estimate": ("estimated", "T_ih", 20.0, "inertial hip torque estimate (disturbance estimate)"),
    "hip_gravity_estimate": ("estimated", "T_gh", 3.0, "gravitational hip torque estimate (disturbance estimate)"),
    "hip_external_estimate": ("estimated", "T_eh", 3.0, "external hip torque estimate (disturbance estimate)"),
    "leg_velocity_estimate": ("estimated", "ls_dot_est", 0.1, "leg-in-space velocity estimate (disturbance estimate)"),
    "ankle_gravity_estimate": ("estimated", "T_ga", 10.0, "gravitational ankle torque estimate (disturbance estimate)"),
    "ankle_external_estimate": ("estimated", "T_ea", 20.0, "external ankle torque estimate (disturbance estimate)"),
    "tilt_velocity_estimate": ("estimated", "fs_dot_est", 0.3,
                               "support-surface tilt velocity estimate (disturbance estimate)"),
}


def odd_shape(x, c, X):
    """x·(1 + c (x/X)²)^(−1/2) for c ≥ 0 (the gain falls at large |x|: saturation-like) and
    x·(1 − c (x/X)²)^(1/2) for c < 0 (it grows); monotone for every c, the identity at c = 0,
    and the same first-order term −c·x³/(2X²) on both sides (C¹ in c)."""
    r2 = (x / X) ** 2
    if isinstance(c, (int, float)):  # a number (the report's curve): numpy, no symbolic branch
        import numpy as np

        return x / np.sqrt(1 + c * r2) if c >= 0 else x * np.sqrt(1 - c * r2)
    return ca.if_else(c >= 0, x / ca.sqrt(1 + c * r2), x * ca.sqrt(1 - c * r2))


def _shape_signal(ctx, stage, sig, shape):
    """Apply a static map ``shape`` (x -> y) at an entry point: on the signal itself, or, at a
    passive entry, on the joint angle the passive stiffness acts on."""
    s, p = ctx.sig, ctx.p
    if stage == "passive":
        ankle = sig == "lf"
        x = _joint_angles(ctx)[0 if ankle else 1]
        k = p["kpas_a"] if ankle else p["kpas_h"]
        key = "T_pas_a" if ankle else "T_pas_h"
        s[key] = s[key] + k * x - k * shape(x)
    else:
        s[sig] = shape(s[sig])


def _aug_shaped(entry, pn, shape):
    """The hook of a one-parameter static map ``shape(x, value of pn, X)`` at ``entry``
    (the static and the threshold families)."""
    stage, sig, X, _ = ENTRY_POINTS[entry]

    def hook(ctx, e):
        _shape_signal(ctx, stage, sig, lambda x: shape(x, ctx.p[pn], X))

    return hook


def _aug_dynamic(entry):
    stage, sig, X, _ = ENTRY_POINTS[entry]
    g, tau, st = f"g_{entry}", f"tau_{entry}", f"aug_dynamic_{entry}.z"

    def value(ctx):
        s = ctx.sig
        if stage == "passive":
            return s["T_pas_a"] if sig == "lf" else s["T_pas_h"]
        return s[sig]

    def hook(ctx, e):
        s, p = ctx.sig, ctx.p
        x = value(ctx)
        z = _implicit_lag(ctx.x[st], x, p[tau], ctx.dt)
        s[f"_aug_{entry}_z"] = z
        y = x + p[g] * (z - x)
        if stage == "passive":
            s["T_pas_a" if sig == "lf" else "T_pas_h"] = y
        else:
            s[sig] = y

    def update(ctx, e):
        ctx.nxt[st] = ctx.sig[f"_aug_{entry}_z"]

    return hook, update


def threshold_shape(x, T, X):
    """The threshold augmentation's map: the model's own smooth dead zone with threshold T and
    smoothing width κT + 1e-4·X (``blocks.smoothing_width``); the identity at T = 0, with
    derivative −x/√(x² + w²) ≈ −sign(x) there (a score test sees it)."""
    from .blocks import dead_zone_smooth, smoothing_width

    return dead_zone_smooth(x, T, smoothing_width(T, 1e-4 * X))


#: Cross-joint augmentations: the other joint's signal leaks into an entry point (a term the
#: one-signal shapes above cannot carry). ``aug_cross_<entry>`` adds g·(X/X')·x' at ``entry``
#: (x' the same signal of the other joint, X, X' their typical sizes; at a passive entry the
#: other joint's angle drives the joint's own stiffness: T_pas −= g·k_pas·θ'); the symmetric
#: passive coupling adds −g·√(k_pas,a k_pas,h) to both off-diagonals of the passive stiffness
#: matrix (a passive elastic structure spanning both joints has a symmetric stiffness matrix:
#: the torques derive from one potential). All are linear, nested at g = 0, with one score
#: parameter.
CROSS_PARTNER = {"ankle_actuator": "hip_actuator", "hip_actuator": "ankle_actuator",
                 "ankle_command": "hip_command", "hip_command": "ankle_command",
                 "ankle_passive": "hip_passive", "hip_passive": "ankle_passive"}
#: the symmetric coupling's pseudo entry point (it enters at both passive torques)
COUPLING_ENTRY = "ankle_hip_passive"


def entry_words(entry: str) -> str:
    """The words for an entry point (the pseudo entry of the symmetric coupling included)."""
    if entry == COUPLING_ENTRY:
        return "passive ankle and hip torques (a symmetric ankle–hip stiffness coupling)"
    return ENTRY_POINTS[entry][3]


def _aug_cross(entry):
    stage, sig, X, _ = ENTRY_POINTS[entry]
    o_stage, o_sig, Xo, _ = ENTRY_POINTS[CROSS_PARTNER[entry]]
    pn = f"x_{entry}"

    def hook(ctx, e):
        s, p = ctx.sig, ctx.p
        if stage == "passive":
            lf, tl = _joint_angles(ctx)
            if sig == "lf":
                s["T_pas_a"] = s["T_pas_a"] - p[pn] * p["kpas_a"] * tl
            else:
                s["T_pas_h"] = s["T_pas_h"] - p[pn] * p["kpas_h"] * lf
        else:
            s[sig] = s[sig] + p[pn] * (X / Xo) * s[o_sig]

    return hook


def _aug_coupling(ctx, e):
    s, p = ctx.sig, ctx.p
    lf, tl = _joint_angles(ctx)
    k = p[f"x_{COUPLING_ENTRY}"] * ca.sqrt(p["kpas_a"] * p["kpas_h"])
    s["T_pas_a"] = s["T_pas_a"] - k * tl
    s["T_pas_h"] = s["T_pas_h"] - k * lf


def _augmentation(family, entry, meaning, pn, symbol, unit, lower, upper, pmeaning, moderate, hooks, kind="effect",
                 extra=(), states=(), score_grid=None):
    """A generic augmentation ``aug_<family>_<entry>``: score parameter ``pn`` (null 0), and
    ``extra`` further parameters (nuisances of the score test)."""
    name = f"aug_{family}_{entry}"
    par = _par(name, pn, symbol, unit, 0.0, lower, upper, pmeaning, kind)
    return Effect(name, meaning, (par, *[_par(name, *a) for a in extra]), moderate=moderate, score=(pn,),
                  states=states, hooks=hooks, library=False, augmentation=entry, score_grid=dict(score_grid or {}))


def _cross_augmentations():
    out = []
    for entry, other in CROSS_PARTNER.items():
        words, owords = ENTRY_POINTS[entry][3], ENTRY_POINTS[other][3]
        pn = f"x_{entry}"
        out.append(_augmentation(
            "cross", entry, f"the {owords} leaks into the {words}", pn, f"x_{{{entry}}}", "1", -10.0, 10.0,
            f"gain of the {owords} added to the {words} (relative to their typical sizes)", {pn: 0.3},
            {ENTRY_POINTS[entry][0]: _aug_cross(entry)}))
    pn = f"x_{COUPLING_ENTRY}"
    out.append(_augmentation(
        "cross", COUPLING_ENTRY, "a symmetric passive stiffness coupling of ankle and hip", pn,
        f"x_{{{COUPLING_ENTRY}}}", "1", -2.0, 2.0,
        "off-diagonal passive stiffness relative to the geometric mean of the joints' stiffnesses", {pn: 0.3},
        {"passive": _aug_coupling}))
    return out


#: the time constants at which the dynamic family's score is evaluated (its τ is not identified
#: at g = 0): half a decade apart over the sway band's time scales, the default 0.1 s among them
#: (docs/model.md, "Beyond the library")
DYNAMIC_TAU_GRID = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0)


def _augmentations():
    out = []
    for entry, (stage, sig, X, words) in ENTRY_POINTS.items():
        pt, pc, pg, pk = f"t_{entry}", f"c3_{entry}", f"g_{entry}", f"tau_{entry}"
        if stage != "estimated":  # every estimate has its own fitted threshold in the base model already
            unit = "N*m" if stage in ("actuator", "command") else "rad"
            out.append(_augmentation(
                "threshold", entry, f"dead zone (threshold) on the {words}", pt, f"T_{{{entry}}}", unit, 0.0, X,
                f"threshold of a dead zone on the {words}", {pt: 0.1 * X}, {stage: _aug_shaped(entry, pt, threshold_shape)},
                "threshold"))
        out.append(_augmentation(
            "static", entry, f"static odd nonlinearity on the {words}", pc, f"c_{{3,{entry}}}", "1", -5.0, 5.0,
            f"shape coefficient on the {words} (> 0 saturating, < 0 growing; at |x| = {X:g})", {pc: 0.5},
            {stage: _aug_shaped(entry, pc, odd_shape)}))
        hook, update = _aug_dynamic(entry)
        out.append(_augmentation(
            "dynamic", entry, f"first-order lag blended into the {words}", pg, f"g_{{{entry}}}", "1", -0.9, 2.0,
            f"gain of the lag blended into the {words}", {pg: 0.5, pk: 0.1}, {stage: hook, "update": update},
            extra=((pk, fr"\tau_{{{entry}}}", "s", 0.1, 0.005, 5.0, f"time constant of the lag blended into the {words}",
                    "time_constant"),), states=(("z", 1),), score_grid={pk: DYNAMIC_TAU_GRID}))
    return out + _cross_augmentations()


for _e in _augmentations():
    _E.append(_e)

EFFECTS: dict[str, Effect] = {e.name: e for e in _E}
#: The effects discovery searches over.
LIBRARY: tuple = tuple(e.name for e in _E if e.library)
#: The generic augmentations discovery falls back to when no library effect explains the data.
AUGMENTATIONS: tuple = tuple(e.name for e in _E if e.augmentation)


def null_values(names) -> dict:
    return {k: v for n in names for k, v in EFFECTS[n].null().items()}


def moderate_values(names) -> dict:
    return {k: v for n in names for k, v in EFFECTS[n].moderate.items()}


def check_effect_name(name, where: str) -> str:
    """``name`` if it is a library effect, else an InputError naming ``where`` (with the
    nearest name and the known ones)."""
    if name not in EFFECTS:
        import difflib

        close = difflib.get_close_matches(str(name), EFFECTS, n=1)
        library = [n for n in EFFECTS if not n.startswith("aug_")]
        raise InputError(f"{where}: unknown effect {name!r}" + (f" (did you mean {close[0]!r}?)" if close else "")
                         + f"; known: {', '.join(library)}"
                         + (f" and {len(EFFECTS) - len(library)} aug_* augmentations" if len(library) < len(EFFECTS) else ""))
    return name


def parse_effect_arg(arg: str, defaults: bool = True) -> tuple[str, dict]:
    """``NAME`` or ``NAME:PARAM=VALUE[,PARAM=VALUE]`` → (name, {param: value}).

    A parameter not given takes the effect's moderate magnitude (``defaults=False``: only the
    values given, for a caller that decides where the others start).
    """
    name, _, rest = arg.partition(":")
    name = check_effect_name(name.strip(), "--effect")
    e = EFFECTS[name]
    vals = dict(e.moderate) if defaults else {}
    if rest:
        for item in rest.split(","):
            k, eq, v = item.partition("=")
            k = k.strip()
            if not eq:
                raise InputError(f"--effect {arg}: expected PARAM=VALUE, got {item!r}")
            if k not in e.param_names:
                raise InputError(f"--effect {arg}: {name} has no parameter {k!r}; it has {', '.join(e.param_names)}")
            try:
                vals[k] = float(v)
            except ValueError:
                raise InputError(f"--effect {arg}: value of {k!r} must be a number, got {v!r}") from None
            from .parameters import check_value

            check_value(k, vals[k], f"--effect {arg}")  # its bounds, named on the option
    return name, vals
