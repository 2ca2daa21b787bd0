"""The shared state of one model step while it is being built symbolically."""
from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca

from ..blocks import dead_zone_sharp, dead_zone_smooth, smoothing_width
from ..parameters import REGISTRY


#: every dead zone of the model, and the signal that is its input (the fusion thresholds act
#: on the visual-scene estimates; the others on their gain times the estimate)
DZ_INPUT = {"t_f1": "vs_est", "t_f2": "vs_dot_est", **{n: f"dzin_{n}" for n in
                                                       ("t_ih", "t_gh", "t_eh", "t_ls", "t_ga", "t_ea", "t_fs")}}


@dataclass
class StepContext:
    """Symbols and signals of one step: parameters ``p``, states ``x``, inputs ``u``,
    computed signals ``sig`` and the next values of the states ``nxt``."""

    p: dict
    x: dict
    u: dict
    dt: float
    smooth: bool
    kappa: float
    vision: bool = True
    scheme: str = "midpoint"
    gains: dict | None = None  # describing-function gains replacing the dead zones (``model.linear``)
    sig: dict = field(default_factory=dict)
    nxt: dict = field(default_factory=dict)

    def dz(self, threshold_name: str, value):
        """The dead zone of threshold ``threshold_name`` applied to ``value``."""
        if self.gains is not None:
            return self.gains[threshold_name] * value
        if threshold_name in DZ_INPUT and DZ_INPUT[threshold_name].startswith("dzin_"):
            self.sig[DZ_INPUT[threshold_name]] = value  # for statistical linearisation (model/linear.py)
        T = self.p[threshold_name]
        if not self.smooth:
            return dead_zone_sharp(value, T)
        floor = REGISTRY[threshold_name].smooth_floor
        return dead_zone_smooth(value, T, smoothing_width(T, floor, self.kappa))

    def ddt(self, fn, args, rates):
        """Value and time derivative of ``fn(*args)``, a signal built from sensed signals.

        ``rates`` are the time derivatives of ``args``. The derivative is the ideal
        differentiator of the continuous-time model (docs/model.md, "Differentiated
        signals"), formed by the chain rule (CasADi ``jtimes``): exact, no extra states,
        no lag. Returns (value, rate).
        """
        syms = [ca.SX.sym(f"a{i}") for i in range(len(args))]
        rs = [ca.SX.sym(f"r{i}") for i in range(len(args))]
        expr = fn(*syms)
        d = ca.jtimes(expr, ca.vertcat(*syms), ca.vertcat(*rs))
        # parameters used inside fn are symbols of the enclosing step: pass them through
        own = syms + rs
        free = [s for s in ca.symvar(ca.vertcat(expr, d)) if not any(ca.is_equal(s, t) for t in own)]
        F = ca.Function("ddt", own + free, [expr, d])
        return F(*args, *rates, *free)
