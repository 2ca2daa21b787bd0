"""Assembly of the closed loop: one fixed-step CasADi Function for Fig. 4.

Order within a step (t_k → t_k+1):

1. inputs (stimuli at t_k; effects may transform them)
2. delayed active torques from the delay lines (fractional, ``blocks.delay_weights``)
3. passive (undelayed) joint stiffness and damping
4. plant accelerations (TMT, ``plant.py``) from the total torques and forces
5. sensors → fusion → disturbance estimates → conversion boxes → PD commands
6. state update: semi-implicit Euler for the pendulum, the controller's integrators
   and filters, and the delay lines shift by one slot taking the new commands

The active torques reach the plant only through the delay lines, so there is no
algebraic loop as long as td >= 2·dt (the kernel's support must not reach the
current, not yet computed, command).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..blocks import SMOOTH_KAPPA, delay_length, delay_weights
from ...errors import InputError
from ..parameters import BASE, REGISTRY
from ..plant import tmt_accelerations
from .context import StepContext
from .estimates import estimate
from .fusion import fuse
from .modules import convert_and_control
from .sensors import sense

#: Stimulus channels, per step: support-surface tilt and its rate, visual-scene tilt and
#: its first two rates, hip and shoulder rod forces, support-surface AP acceleration.
INPUTS = ("FS", "FS_dot", "VS", "VS_dot", "VS_ddot", "F_h", "F_s", "a_b")
OUTPUTS = ("LS", "TS")

#: Controller and plant states (the delay lines and effect states follow).
SCHEMES = ("midpoint", "euler")
#: the delayed-torque reads of each scheme: (delay line, read this many steps early)
READS = {"euler": (("h", 0.0), ("a", 0.0)), "midpoint": (("h", 0.0), ("a", 0.0), ("h", 0.5), ("a", 0.5))}

CORE_STATES = (("q", 2), ("qd", 2), ("ls_hat", 1), ("fs_hat", 1), ("bw_ih", 2), ("bw_eh", 2),
               ("bw_ea", 2), ("lp_ph", 1), ("lp_pa", 1))


@dataclass(frozen=True)
class ModelSpec:
    """How to build the model.

    dt      : fixed step (s); the default fitting resolution is 10 ms
    smooth  : smooth dead zones (for gradient-based fitting) or sharp ones (checking)
    effects : names of effects from ``deccasadi.effects`` switched on
    td_max  : longest delay the delay lines hold (s)
    vision  : False for eyes closed (Fusion uses the vestibular channel only)
    kappa   : dead-zone smoothing width as a fraction of each threshold
    scheme  : "midpoint" (default: second-order half-step corrections, docs/model.md
              "Integration") or "euler" (the first-order scheme of earlier versions)
    """

    dt: float = 0.01
    smooth: bool = True
    effects: tuple = ()
    td_max: float = 0.25
    vision: bool = True
    kappa: float = SMOOTH_KAPPA
    scheme: str = "midpoint"

    def __post_init__(self):
        from ..effects import check_effect_name

        if not (1e-4 <= self.dt <= 0.05):
            raise InputError(f"model: dt = {self.dt!r} s outside [0.0001, 0.05]")
        eff = tuple(self.effects)
        for e in eff:
            check_effect_name(e, "model")
        if len(set(eff)) != len(eff):
            raise InputError("model: an effect is given twice")
        object.__setattr__(self, "effects", tuple(sorted(eff)))
        if self.scheme not in SCHEMES:
            raise InputError(f"model: scheme must be one of {', '.join(SCHEMES)}, got {self.scheme!r}")

    @property
    def delay_shift(self) -> float:
        """Steps by which the delay lines are read early: the midpoint scheme applies the delayed
        torque of the middle of the step (t_k + dt/2) to the step from t_k to t_k+1."""
        return 0.5 if self.scheme == "midpoint" else 0.0

    @property
    def td_min(self) -> float:
        """Shortest delay the delay lines can represent without reading the current, not yet
        computed command (Keys' kernel reaches two slots)."""
        return (2.0 + self.delay_shift) * self.dt


@dataclass
class Model:
    """The built model: CasADi Functions and the layouts of their vectors.

    step(x, u, p, w) -> (x_next, y)     one fixed step; y = [LS, TS] at t_k
    probe(x, u, p, w) -> s              every named internal signal at t_k
    weights(p) -> w                     delay-line weights, one block of D per read (``reads``)
    core(xc, T, u, p) -> (xc_next, y, u_h, u_a)
                                        the step without its delay lines: the states
                                        before the lines (``n_core`` of them) and the
                                        delayed active torques T (one per read: hip and
                                        ankle at t_k, then at t_k + dt/2 for "midpoint")
                                        in, the new commands out
    """

    spec: ModelSpec
    param_names: tuple
    state_layout: tuple
    D: int
    step: ca.Function
    probe: ca.Function
    weights: ca.Function
    signal_names: tuple
    core: ca.Function = None
    n_core: int = 0
    reads: tuple = ()
    _slices: dict = field(default_factory=dict, repr=False)

    @property
    def nx(self) -> int:
        return sum(n for _, n in self.state_layout)

    @property
    def np(self) -> int:
        return len(self.param_names)

    @property
    def nw(self) -> int:
        """Length of the delay-weight vector (one block of D per read)."""
        return len(self.reads) * self.D

    def state_slice(self, name: str) -> slice:
        return self._slices[name]

    def param_vector(self, params) -> np.ndarray:
        """Numeric parameter vector in ``param_names`` order from a ParameterSet (or a plain
        ``{name: value}`` mapping such as ``PRESETS["subject2"]``: taken as
        ``ParameterSet.from_mapping`` takes it — the start preset with these values on top, the
        default body)."""
        from collections.abc import Mapping

        from ..parameters import ParameterSet

        if isinstance(params, Mapping):
            params = ParameterSet.from_mapping(params)
        elif not hasattr(params, "get"):
            raise InputError(f"parameters: expected a ParameterSet or a {{name: value}} mapping, "
                             f"got {type(params).__name__}")
        out = np.empty(len(self.param_names))
        for i, n in enumerate(self.param_names):
            v = params.get(n)
            v = REGISTRY[n].default if v is None else v
            if v is None:
                raise InputError(f"parameters: no value for {n!r} (a ParameterSet gives every "
                                 f"body-derived one)")
            out[i] = v
        td_min = self.spec.td_min
        for n in ("td_h", "td_a"):
            v = out[self.param_names.index(n)]
            if not (td_min - 1e-12 <= v <= self.spec.td_max + 1e-12):
                raise InputError(f"parameters: {n} = {v:g} s outside [{td_min:g}, {self.spec.td_max:g}] "
                                 f"({2 + self.spec.delay_shift:g} model steps to the delay line's length)")
        return out

    def x0(self) -> np.ndarray:
        """Initial state: upright at rest, all estimates and filters zero."""
        return np.zeros(self.nx)

    def step_jacobian(self, wrt, of: str = "x_next") -> ca.Function:
        """Symbolic Jacobian of one step's ``x_next`` or ``y`` w.r.t. the named parameters.

        Returns a CasADi Function (x, u, p, w) -> J whose columns follow ``wrt``.
        """
        for n in wrt:
            if n not in self.param_names:
                raise InputError(f"step_jacobian: unknown parameter {n!r}")
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", len(INPUTS))
        p = ca.SX.sym("p", self.np)
        w = ca.SX.sym("w", self.nw)
        xn, y = self.step(x, u, p, w)
        out = {"x_next": xn, "y": y}[of]
        idx = [self.param_names.index(n) for n in wrt]
        J = ca.jacobian(out, p)[:, idx]
        return ca.Function(f"jac_{of}", [x, u, p, w], [J], ["x", "u", "p", "w"], ["jac"])


def build_model(spec: ModelSpec | None = None, gains=None):
    """Build the closed-loop step Function for ``spec``.

    With ``gains`` (a sequence of threshold names), the dead zones are replaced by linear gains
    (describing functions, ``model/linear.py``) and only the core is returned, with an extra
    input ``gains`` holding one gain per name."""
    from ..effects import EFFECTS

    spec = spec or ModelSpec()
    gsym = None
    if gains is not None:
        gsym = ca.SX.sym("gains", len(gains))
        gains = {n: gsym[i] for i, n in enumerate(gains)}
    effects = [EFFECTS[e] for e in spec.effects]
    D = delay_length(spec.td_max, spec.dt)
    param_names = tuple(BASE) + tuple(q.name for e in effects for q in e.params)
    layout = list(CORE_STATES)
    for e in effects:
        layout += [(f"{e.name}.{n}", k) for n, k in e.states]
    layout += [("buf_h", D), ("buf_a", D)]
    layout = tuple(layout)

    psym = ca.SX.sym("p", len(param_names))
    p = {n: psym[i] for i, n in enumerate(param_names)}
    n_core = sum(k for _, k in layout) - 2 * D
    # the delayed torques the core reads from the lines: at t_k (for the sensors), and with the
    # midpoint scheme also at t_k + dt/2 (for integrating the plant over the step)
    reads = READS[spec.scheme]
    xcsym = ca.SX.sym("xc", n_core)
    Tsym = ca.SX.sym("T_act", len(reads))
    usym = ca.SX.sym("u", len(INPUTS))
    slices, x, i0 = {}, {}, 0
    for name, k in layout:
        slices[name] = slice(i0, i0 + k)
        if i0 < n_core:
            x[name] = xcsym[i0] if k == 1 else xcsym[i0:i0 + k]
        i0 += k
    u = {n: usym[i] for i, n in enumerate(INPUTS)}
    ctx = StepContext(p=p, x=x, u=u, dt=spec.dt, smooth=spec.smooth, kappa=spec.kappa, vision=spec.vision,
                      scheme=spec.scheme, gains=gains)
    s = ctx.sig

    def hook(stage):
        for e in effects:
            fn = e.hooks.get(stage)
            if fn is not None:
                fn(ctx, e)

    hook("inputs")
    q, qd = x["q"], x["qd"]
    # 2.-4. delayed active torques at t_k, passive torques, plant accelerations at t_k
    qdd = _plant_pass(ctx, hook, q, qd, Tsym[0], Tsym[1])
    # 5. controller
    hook("sensors")
    sense(ctx)
    hook("sensed")
    fuse(ctx)
    estimate(ctx)
    hook("estimated")
    convert_and_control(ctx)
    hook("command")
    # 6. state update (the delay lines are shifted outside the core)
    nxt, dt = ctx.nxt, spec.dt
    if spec.scheme == "midpoint":
        # explicit midpoint rule for the pendulum: accelerations at t_k + dt/2 from the state
        # predicted there and the delayed torques read at t_k + dt/2 (docs/model.md, "Integration")
        q_mid, qd_mid = q + 0.5 * dt * qd, qd + 0.5 * dt * qdd
        sig, uu = ctx.sig, ctx.u
        ctx.sig = {}
        ctx.u = {**uu, "FS": uu["FS"] + 0.5 * dt * uu["FS_dot"]}
        qdd_mid = _plant_pass(ctx, hook, q_mid, qd_mid, Tsym[2], Tsym[3])
        ctx.sig, ctx.u = sig, uu
        s["LS_ddot_mid"], s["TS_ddot_mid"] = qdd_mid[0], qdd_mid[1]
        nxt["q"] = q + dt * qd_mid
        nxt["qd"] = qd + dt * qdd_mid
    else:  # semi-implicit Euler
        nxt["qd"] = qd + dt * qdd
        nxt["q"] = q + dt * nxt["qd"]
    hook("update")
    parts = []
    for name, k in layout:
        if name in ("buf_h", "buf_a"):
            continue
        v = nxt[name]
        parts.append(ca.vertcat(*v) if isinstance(v, tuple) else v)
    xc_next = ca.vertcat(*parts)
    assert xc_next.shape[0] == n_core
    y = ca.vertcat(s["LS"], s["TS"])
    extra = [] if gains is None else [gsym]
    core = ca.Function("dec_core", [xcsym, Tsym, usym, psym, *extra], [xc_next, y, s["u_h"], s["u_a"]],
                       ["xc", "T", "u", "p", *(["gains"] if extra else [])], ["xc_next", "y", "u_h", "u_a"])
    if gains is not None:
        return core
    sig_names = tuple(k for k, v in s.items() if isinstance(v, (ca.SX, float, int)) and ca.SX(v).numel() == 1)
    core_probe = ca.Function("dec_core_probe", [xcsym, Tsym, usym, psym], [ca.vertcat(*[s[k] for k in sig_names])])

    # the full step: delay lines (fractional read-out, shift by one slot) around the core
    xsym = ca.SX.sym("x", n_core + 2 * D)
    wsym = ca.SX.sym("w", len(reads) * D)
    lines = {"h": xsym[n_core:n_core + D], "a": xsym[n_core + D:]}
    T = ca.vertcat(*[ca.dot(wsym[i * D:(i + 1) * D], lines[ln]) for i, (ln, _) in enumerate(reads)])
    xcn, yy, uh, ua = core(xsym[:n_core], T, usym, psym)
    bh, ba = lines["h"], lines["a"]
    xnext = ca.vertcat(xcn, uh, bh[:-1], ua, ba[:-1])
    step = ca.Function("dec_step", [xsym, usym, psym, wsym], [xnext, yy], ["x", "u", "p", "w"], ["x_next", "y"])
    probe = ca.Function("dec_probe", [xsym, usym, psym, wsym], [core_probe(xsym[:n_core], T, usym, psym)],
                        ["x", "u", "p", "w"], ["signals"])
    td = {"h": psym[param_names.index("td_h")], "a": psym[param_names.index("td_a")]}
    weights = ca.Function("delay_weights", [psym],
                          [ca.vertcat(*[delay_weights(td[ln] - shift * spec.dt, spec.dt, D) for ln, shift in reads])],
                          ["p"], ["w"])
    return Model(spec=spec, param_names=param_names, state_layout=layout, D=D, step=step, probe=probe,
                 weights=weights, signal_names=sig_names, core=core, n_core=n_core, reads=reads, _slices=slices)


def _plant_pass(ctx, hook, q, qd, T_act_h, T_act_a):
    """Delayed active torques through the actuator effects, passive joint torques (not
    delayed) and the plant's accelerations at the state (q, qd); the signals go to ``ctx.sig``."""
    s, p, u = ctx.sig, ctx.p, ctx.u
    s["LS"], s["TS"], s["LS_dot"], s["TS_dot"] = q[0], q[1], qd[0], qd[1]
    s["T_act_h"], s["T_act_a"] = T_act_h, T_act_a
    hook("actuator")
    lf, lfd = s["LS"] - u["FS"], s["LS_dot"] - u["FS_dot"]
    tl, tld = s["TS"] - s["LS"], s["TS_dot"] - s["LS_dot"]
    s["T_pas_a"] = -p["kpas_a"] * lf - p["bpas_a"] * lfd
    s["T_pas_h"] = -p["kpas_h"] * tl - p["bpas_h"] * tld
    hook("passive")
    s["T_a"] = s["T_act_a"] + s["T_pas_a"]
    s["T_h"] = s["T_act_h"] + s["T_pas_h"]
    qdd = tmt_accelerations(q, qd, s["T_a"], s["T_h"], u["F_h"], u["F_s"], u["a_b"], p)
    s["LS_ddot"], s["TS_ddot"] = qdd[0], qdd[1]
    return qdd
