"""The registry of every model parameter, and the named presets.

One table (``REGISTRY``) holds, for each parameter, its code name, the thesis
symbol, the unit (SI, angles in rad), its group, default, bounds and a one-line
meaning. It is the glossary of the package: a reader holding the thesis finds
each block of Fig. 4 here by its symbol.

Groups
------
``fitted``        the 22 parameters of Table AI (defaults: Table IIa "Start")
``fixed``         the 13 fixed values of Table I (see docs/model.md for how the
                  unlabelled Table I rows were matched to parameters)
``biomechanical`` the 14 parameters of Table AIII, computed from a
                  :class:`~deccasadi.body.Body`
``effect``        parameters of the optional effects (``deccasadi.effects``)

Values in a :class:`ParameterSet` are always SI. Fixed torque gains whose
thesis value is a multiple of ``m g h`` (e.g. ``1.5 m_b g h_b``) are stored in
the registry as that factor and resolved against the body.
"""
from __future__ import annotations

import math
from dataclasses import InitVar, dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from ..errors import InputError

__all__ = [
    "Parameter",
    "REGISTRY",
    "FITTED",
    "FIXED",
    "BIOMECHANICAL",
    "PRESETS",
    "ParameterSet",
    "fitted_names",
    "glossary",
]


@dataclass(frozen=True)
class Parameter:
    """One model parameter.

    Attributes
    ----------
    name : code name (snake_case of the thesis symbol)
    symbol : thesis symbol in LaTeX-like notation
    unit : SI unit string
    group : "fitted", "fixed", "biomechanical" or "effect"
    default : default value in SI, or None when it follows from the body
    lower, upper : bounds used for fitting and validation
    meaning : one-line physiological / physical meaning
    kind : gain, weight, threshold, delay, pd, passive, cutoff, length, mass,
           inertia, constant, effect
    mgh : for fixed torque gains, which ``m g h`` the default factor multiplies
          ("trunk" -> m_t g h_t, "body" -> m_b g h_b)
    factor : the multiple of ``m g h`` (Table I) when ``mgh`` is set
    smooth_floor : for thresholds, the floor of the dead-zone smoothing width
    effect : for effect parameters, the effect's name
    """

    name: str
    symbol: str
    unit: str
    group: str
    default: float | None
    lower: float
    upper: float
    meaning: str
    kind: str
    mgh: str | None = None
    factor: float | None = None
    smooth_floor: float | None = None
    effect: str | None = None

    def default_for(self, body) -> float:
        """Default value in SI for ``body`` (resolves ``factor * m g h``)."""
        if self.mgh is not None:
            scale = body.mgh_trunk if self.mgh == "trunk" else body.mgh_body
            return float(self.factor) * scale
        if self.group == "biomechanical":
            return float(getattr(body, self.name))
        return float(self.default)

    def bounds_for(self, body) -> tuple[float, float]:
        if self.mgh is not None:
            scale = body.mgh_trunk if self.mgh == "trunk" else body.mgh_body
            return self.lower * scale, self.upper * scale
        return self.lower, self.upper


def _fit(name, symbol, unit, default, lower, upper, meaning, kind, floor=None):
    return Parameter(name, symbol, unit, "fitted", default, lower, upper, meaning, kind, smooth_floor=floor)


# --- Table AI / IIa "Start": the 22 fitted parameters ---------------------------------
# Bounds: weights in [0, 1]; gains and thresholds non-negative with generous upper limits
# (the thesis saw gains up to 2.4); delays from two model steps (numerical floor of the
# fractional delay line at the default 10 ms grid) to 0.25 s (physiological range 0.1-0.18 s).
_FITTED = [
    _fit("w_f1", "W_{f1}", "1", 0.995, 0.0, 1.0, "weight of the vestibular trunk angle in Fusion 1 (1 - weight goes to vision)", "weight"),
    _fit("t_f1", "T_{f1}", "rad", 0.00196, 0.0, 0.1, "detection threshold of the visual-scene tilt estimate vs (Fusion 1)", "threshold", 1e-5),
    _fit("w_f2", "W_{f2}", "1", 0.768, 0.0, 1.0, "weight of the vestibular trunk velocity in Fusion 2", "weight"),
    _fit("t_f2", "T_{f2}", "rad/s", 0.00130, 0.0, 0.5, "detection threshold of the visual-scene velocity estimate (Fusion 2)", "threshold", 1e-5),
    _fit("g_ih", "G_{i,h}", "1", 0.0941, 0.0, 5.0, "gain of the inertial hip torque estimate T_i,h", "gain"),
    _fit("t_ih", "T_{i,h}", "N*m", 0.00696, 0.0, 5.0, "threshold of the inertial hip torque estimate", "threshold", 1e-4),
    _fit("g_gh", "G_{g,h}", "1", 0.967, 0.0, 5.0, "gain of the gravitational hip torque estimate T_g,h (thresholded path)", "gain"),
    _fit("t_gh", "T_{g,h}", "N*m", 0.0165, 0.0, 5.0, "threshold of the gravitational hip torque estimate", "threshold", 1e-4),
    _fit("g_ph", "G_{p,h}", "1", 0.131, 0.0, 5.0, "gain of the parallel low-pass path of T_g,h", "gain"),
    _fit("g_eh", "G_{e,h}", "1", 0.154, 0.0, 5.0, "gain of the external hip torque estimate T_e,h", "gain"),
    _fit("t_eh", "T_{e,h}", "N*m", 0.00470, 0.0, 5.0, "threshold of the external hip torque estimate", "threshold", 1e-4),
    _fit("g_ls", "G_{ls}", "1", 2.39, 0.0, 5.0, "gain of the leg-in-space tilt velocity estimate", "gain"),
    _fit("t_ls", "T_{ls}", "rad/s", 5.94e-4, 0.0, 0.5, "threshold of the leg-in-space tilt velocity estimate", "threshold", 1e-5),
    _fit("g_ga", "G_{g,a}", "1", 0.975, 0.0, 5.0, "gain of the gravitational ankle torque estimate T_g,a (thresholded path)", "gain"),
    _fit("t_ga", "T_{g,a}", "N*m", 0.0225, 0.0, 5.0, "threshold of the gravitational ankle torque estimate", "threshold", 1e-4),
    _fit("g_pa", "G_{p,a}", "1", 6.16e-4, 0.0, 5.0, "gain of the parallel low-pass path of T_g,a", "gain"),
    _fit("g_ea", "G_{e,a}", "1", 0.748, 0.0, 5.0, "gain of the external ankle torque estimate T_e,a", "gain"),
    _fit("t_ea", "T_{e,a}", "N*m", 0.00183, 0.0, 5.0, "threshold of the external ankle torque estimate", "threshold", 1e-4),
    _fit("g_fs", "G_{fs}", "1", 1.88, 0.0, 5.0, "gain of the foot-in-space (support-surface) tilt velocity estimate", "gain"),
    _fit("t_fs", "T_{fs}", "rad/s", 0.0988, 0.0, 0.5, "threshold of the foot-in-space tilt velocity estimate", "threshold", 1e-5),
    _fit("td_h", "td_h", "s", 0.0349, 0.02, 0.25, "lumped neural time delay of the hip module's active torque", "delay"),
    _fit("td_a", "td_a", "s", 0.0823, 0.02, 0.25, "lumped neural time delay of the ankle module's active torque", "delay"),
]


def _fix(name, symbol, unit, default, lower, upper, meaning, kind, mgh=None, factor=None):
    return Parameter(name, symbol, unit, "fixed", default, lower, upper, meaning, kind, mgh=mgh, factor=factor)


# --- Table I: the 13 fixed values (order and reading: docs/model.md, "Table I") ---------
_FIXED = [
    _fix("fc_ih", "f_{i,h}", "Hz", 2.0, 0.05, 20.0, "cut-off of the 2nd-order Butterworth low-pass on the inertial hip torque estimate", "cutoff"),
    _fix("fc_ph", "f_{p,h}", "Hz", 0.01, 1e-4, 1.0, "cut-off of the 1st-order parallel low-pass path of the gravitational hip torque", "cutoff"),
    _fix("fc_eh", "f_{e,h}", "Hz", 2.0, 0.05, 20.0, "cut-off of the 2nd-order Butterworth low-pass on the external hip torque estimate", "cutoff"),
    _fix("fc_pa", "f_{p,a}", "Hz", 0.01, 1e-4, 1.0, "cut-off of the 1st-order parallel low-pass path of the gravitational ankle torque", "cutoff"),
    _fix("fc_ea", "f_{e,a}", "Hz", 2.0, 0.05, 20.0, "cut-off of the 2nd-order Butterworth low-pass on the external ankle torque estimate", "cutoff"),
    _fix("kpas_h", "K_{pas,h}", "N*m/rad", None, 0.0, 2.0, "passive (intrinsic + reflexive) hip stiffness, 0.15 m_t g h_t", "passive", "trunk", 0.15),
    _fix("bpas_h", "B_{pas,h}", "N*m*s/rad", None, 0.0, 1.0, "passive hip damping, 0.03 m_t g h_t (x 1 s)", "passive", "trunk", 0.03),
    _fix("kpas_a", "K_{pas,a}", "N*m/rad", None, 0.0, 2.0, "passive ankle stiffness, 0.15 m_b g h_b", "passive", "body", 0.15),
    _fix("bpas_a", "B_{pas,a}", "N*m*s/rad", None, 0.0, 1.0, "passive ankle damping, 0.045 m_b g h_b (x 1 s)", "passive", "body", 0.045),
    _fix("kp_h", "K_{P,h}", "N*m/rad", None, 0.0, 10.0, "proportional gain of the hip PD controller, 1.5 m_t g h_t", "pd", "trunk", 1.5),
    _fix("kd_h", "K_{D,h}", "N*m*s/rad", None, 0.0, 5.0, "derivative gain of the hip PD controller, 0.3 m_t g h_t (x 1 s)", "pd", "trunk", 0.3),
    _fix("kp_a", "K_{P,a}", "N*m/rad", None, 0.0, 10.0, "proportional gain of the ankle PD controller, 1.5 m_b g h_b", "pd", "body", 1.5),
    _fix("kd_a", "K_{D,a}", "N*m*s/rad", None, 0.0, 5.0, "derivative gain of the ankle PD controller, 0.3 m_b g h_b (x 1 s)", "pd", "body", 0.3),
]


def _bio(name, symbol, unit, lower, upper, meaning, kind):
    return Parameter(name, symbol, unit, "biomechanical", None, lower, upper, meaning, kind)


# --- Table AIII: the 14 biomechanical parameters (defaults from body.Body.winter) -------
_BIO = [
    _bio("l_l", "l_l", "m", 0.3, 1.5, "leg length, ankle to hip joint (F_h acts here)", "length"),
    _bio("l_t", "l_t", "m", 0.2, 1.2, "trunk length, hip joint to the vestibular organ (head acceleration sensor)", "length"),
    _bio("h_s", "h_s", "m", 0.1, 1.0, "shoulder height above the hip joint along the trunk (F_s acts here)", "length"),
    _bio("h_l", "h_l", "m", 0.1, 1.2, "height of the leg COM above the ankle", "length"),
    _bio("h_t", "h_t", "m", 0.05, 1.0, "height of the trunk (HAT) COM above the hip", "length"),
    _bio("g", "g", "m/s^2", 8.0, 12.0, "gravitational acceleration", "constant"),
    _bio("m_l", "m_l", "kg", 3.0, 80.0, "mass of both legs (thighs and shanks; the feet stand on the plate)", "mass"),
    _bio("m_t", "m_t", "kg", 10.0, 200.0, "mass of the head-arms-trunk (HAT) segment", "mass"),
    _bio("j_l", "J_l", "kg*m^2", 0.01, 30.0, "moment of inertia of the legs about their COM", "inertia"),
    _bio("j_t", "J_t", "kg*m^2", 0.05, 40.0, "moment of inertia of the trunk about its COM", "inertia"),
    _bio("m_b", "m_b", "kg", 13.0, 280.0, "total moving mass m_l + m_t (controller's internal model)", "mass"),
    _bio("h_b", "h_b", "m", 0.3, 1.6, "height of the whole-body COM above the ankle, Eq. 17", "length"),
    _bio("j_th", "J_{t,h}", "kg*m^2", 0.1, 80.0, "trunk inertia about the hip, Eq. 11", "inertia"),
    _bio("j_ba", "J_{b,a}", "kg*m^2", 1.0, 400.0, "whole-body inertia about the ankle, Eq. 19", "inertia"),
]

REGISTRY: dict[str, Parameter] = {p.name: p for p in (*_FITTED, *_FIXED, *_BIO)}
FITTED: tuple[str, ...] = tuple(p.name for p in _FITTED)
FIXED: tuple[str, ...] = tuple(p.name for p in _FIXED)
BIOMECHANICAL: tuple[str, ...] = tuple(p.name for p in _BIO)
BASE: tuple[str, ...] = FITTED + FIXED + BIOMECHANICAL
assert len(FITTED) == 22 and len(FIXED) == 13 and len(BIOMECHANICAL) == 14


def register_effect_parameter(p: Parameter) -> None:
    """Add an effect parameter to the registry (called by ``deccasadi.effects``)."""
    if p.group != "effect" or p.effect is None:
        raise ValueError(f"effect parameter {p.name!r} needs group='effect' and an effect name")
    if p.name in REGISTRY and REGISTRY[p.name] != p:
        raise ValueError(f"parameter {p.name!r} is already registered differently")
    REGISTRY[p.name] = p


# --- Table IIa: "Start" and the six fitted subjects ----------------------------------------
_TABLE_IIA = {
    # name:   start,    s1,      s2,      s3,       s4,      s5,      s6
    "w_f1": (0.995, 1.00, 1.00, 0.994, 0.903, 1.00, 0.997),
    "t_f1": (0.00196, 0.0230, 0.0268, 0.00136, 0.00469, 0.00252, 0.00237),
    "w_f2": (0.768, 0.861, 1.00, 0.647, 0.999, 1.00, 1.0),
    "t_f2": (0.00130, 0.00974, 1.57e-6, 0.00227, 7.94e-6, 0.0475, 6.29e-7),
    "g_ih": (0.0941, 0.0858, 0.283, 0.170, 0.337, 0.190, 0.394),
    "t_ih": (0.00696, 0.0911, 0.0291, 0.00421, 0.0999, 0.0394, 3.70e-4),
    "g_gh": (0.967, 0.928, 0.182, 0.544, 0.200, 6.28e-6, 0.626),
    "t_gh": (0.0165, 0.00841, 0.00446, 8.82e-4, 0.00804, 0.0948, 0.00364),
    "g_ph": (0.131, 0.0332, 0.00292, 0.00221, 0.019, 1.00, 0.00399),
    "g_eh": (0.154, 0.178, 0.752, 0.327, 0.608, 0.00156, 0.611),
    "t_eh": (0.00470, 0.0947, 0.0871, 0.068, 6.01e-5, 0.0973, 0.0988),
    "g_ls": (2.39, 1.97, 1.48, 1.62, 1.40, 1.45, 2.01),
    "t_ls": (5.94e-4, 1.73e-5, 0.00113, 0.00289, 4.75e-4, 3.57e-5, 0.0164),
    "g_ga": (0.975, 1.18, 0.911, 0.921, 0.647, 0.607, 0.579),
    "t_ga": (0.0225, 1.24e-4, 5.83e-4, 0.00390, 0.093, 0.0166, 0.0294),
    "g_pa": (6.16e-4, 0.00454, 0.0103, 0.240, 1.54e-4, 0.0172, 5.53e-7),
    "g_ea": (0.748, 0.834, 0.846, 0.586, 0.530, 0.586, 0.541),
    "t_ea": (0.00183, 0.0250, 0.0197, 1.09e-5, 1.13e-4, 0.0754, 0.0994),
    "g_fs": (1.88, 2.21, 2.30, 2.32, 2.31, 1.82, 1.75),
    "t_fs": (0.0988, 0.138, 0.148, 0.150, 0.148, 0.100, 0.0872),
    "td_h": (0.0349, 0.0303, 0.0359, 0.0328, 0.0406, 0.0477, 0.0481),
    "td_a": (0.0823, 0.0576, 0.0502, 0.0674, 0.0534, 0.0556, 0.0789),
}
PRESETS: dict[str, dict[str, float]] = {
    "start": {k: v[0] for k, v in _TABLE_IIA.items()},
    **{f"subject{i}": {k: v[i] for k, v in _TABLE_IIA.items()} for i in range(1, 7)},
}
assert all(set(p) == set(FITTED) for p in PRESETS.values())


def fitted_names() -> tuple[str, ...]:
    return FITTED


def check_fitted(fitted, where: str, default=FITTED, what: str = "fitted") -> tuple[str, ...]:
    """The names of the parameters to fit, checked: ``None`` is ``default``; one name (a
    string) is that name; otherwise a non-empty collection of distinct registry names (an
    unknown one with a did-you-mean). An empty list is refused, not read as the default: a
    user who asked to fit nothing did not ask for the 22. ``what`` names the list in the
    messages (e.g. "candidates")."""
    if fitted is None:
        return tuple(default)
    if isinstance(fitted, str):
        fitted = (fitted,)
    try:
        names = tuple(fitted)
    except TypeError:
        raise InputError(f"{where}: {what} must be a list of parameter names, got {fitted!r}") from None
    if not names:
        raise InputError(f"{where}: {what} is empty (leave it out for the default {len(default)})")
    for n in names:
        if not isinstance(n, str):
            raise InputError(f"{where}: {what} holds {n!r}, not a parameter name")
        _check_name(n, where)
    twice = [n for i, n in enumerate(names) if n in names[:i]]
    if twice:
        raise InputError(f"{where}: {what} names {twice[0]!r} twice")
    return names


def _check_name(name: str, where: str) -> Parameter:
    try:
        return REGISTRY[name]
    except KeyError:
        import difflib

        same_case = [k for k in REGISTRY if k.lower() == str(name).lower()]
        close = same_case or difflib.get_close_matches(str(name), REGISTRY, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise InputError(f"{where}: unknown parameter {name!r}{hint}") from None


def check_value(name: str, value, where: str, body=None) -> float:
    """Validate one value against the registry; return it as float."""
    p = _check_name(name, where)
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{where}: parameter {name!r} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise InputError(f"{where}: parameter {name!r} is not finite ({value!r})")
    if body is not None or p.mgh is None:
        lo, hi = p.bounds_for(body) if p.mgh is not None else (p.lower, p.upper)
        if not (lo <= v <= hi):
            raise InputError(
                f"{where}: parameter {name!r} = {v:g}{_unit(p.unit)} is outside its bounds [{lo:g}, {hi:g}]"
            )
    return v


def _unit(unit: str) -> str:
    """' s', ' N·m/rad', …, or nothing for a dimensionless parameter (unit "1")."""
    return "" if unit in ("", "1", "-") else f" {unit}"


@dataclass(frozen=True)
class ParameterSet:
    """A full set of parameter values (SI) bound to a body.

    Only explicit choices are stored (``overrides``); everything else is resolved:
    fitted and fixed values from the registry, biomechanical values from ``body``,
    the derived quantities m_b, h_b, J_t,h, J_b,a from the (possibly overridden)
    segment values (:func:`deccasadi.body.derived`), and the ``m g h``-scaled fixed
    gains from those. So overriding ``m_t`` moves m_b, h_b and K_P,h with it, while
    overriding ``j_ba`` changes only the controller's internal model (the plant
    uses the segment values). Build one with :meth:`from_preset`, :meth:`resolve`
    or :meth:`from_file`; change it with :meth:`replace`.
    """

    body: "object"
    overrides: Mapping[str, float] = field(default_factory=dict)
    where: InitVar[str] = "parameters"  # what the error messages name (a file, an option)

    def __post_init__(self, where):
        checked = {}
        for name, v in dict(self.overrides).items():
            checked[name] = check_value(name, v, where)
        object.__setattr__(self, "overrides", checked)
        object.__setattr__(self, "values", self._resolve())
        for name, v in checked.items():  # bounds of m g h-scaled values need the body
            p = REGISTRY[name]
            if p.mgh is not None:
                check_value(name, v, where, _BodyScale(self.values))

    def _resolve(self) -> dict[str, float]:
        from .body import DERIVED, derived

        o = self.overrides
        vals: dict[str, float] = {}
        for name in BIOMECHANICAL:
            if name not in DERIVED:
                vals[name] = o.get(name, getattr(self.body, name))
        for name, v in derived(vals).items():
            vals[name] = o.get(name, v)
        scale = _BodyScale(vals)
        for name in FITTED + FIXED:
            p = REGISTRY[name]
            vals[name] = o[name] if name in o else p.default_for(scale)
        for name, v in o.items():
            if REGISTRY[name].group == "effect":
                vals[name] = v
        return vals

    # --- construction -------------------------------------------------------------
    @classmethod
    def from_preset(cls, name: str = "start", body=None, **overrides) -> "ParameterSet":
        from .body import Body

        if name not in PRESETS:
            raise InputError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
        vals = dict(PRESETS[name])
        vals.update(overrides)
        return cls(body if body is not None else Body.winter(), vals)

    @classmethod
    def from_mapping(cls, values: Mapping[str, float], body=None, where="parameters") -> "ParameterSet":
        """Start preset, with ``values`` (validated, errors name ``where``) on top."""
        from .body import Body

        vals = dict(PRESETS["start"])
        for k, v in values.items():
            vals[k] = check_value(k, v, where)
        # bounds of m g h-scaled values need the body: checked on construction
        return cls(body if body is not None else Body.winter(), vals, where)

    @classmethod
    def from_file(cls, path, body=None) -> "ParameterSet":
        """Read ``{name: value}`` JSON (the form ``deccasadi params`` prints)."""
        return cls.from_mapping(read_params_json(path), body, where=str(path))

    @classmethod
    def resolve(cls, name_or_file: str, body=None) -> "ParameterSet":
        """A preset name or a JSON file path."""
        if name_or_file in PRESETS:
            return cls.from_preset(name_or_file, body)
        p = Path(name_or_file)
        if not p.exists():
            raise InputError(f"{name_or_file}: neither a preset ({', '.join(PRESETS)}) nor an existing JSON file")
        return cls.from_file(p, body)

    def replace(self, **changes) -> "ParameterSet":
        """A copy with some values set explicitly."""
        return ParameterSet(self.body, {**self.overrides, **changes})

    def with_body(self, body) -> "ParameterSet":
        """Same explicit choices, another body (body-derived values follow the new body)."""
        keep = {k: v for k, v in self.overrides.items() if REGISTRY[k].group != "biomechanical"}
        return ParameterSet(body, keep)

    # --- access ---------------------------------------------------------------------
    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def __contains__(self, name: str) -> bool:
        return name in self.values

    def get(self, name: str, default=None):
        return self.values.get(name, default)

    def fitted(self) -> dict[str, float]:
        return {k: self.values[k] for k in FITTED}

    def vector(self, names: Iterable[str]) -> np.ndarray:
        return np.array([self.values[n] if n in self.values else REGISTRY[n].default for n in names], dtype=float)

    def to_json(self) -> dict[str, float]:
        return dict(self.values)


def resolved_bounds(name: str, values) -> tuple[float, float]:
    """Bounds of parameter ``name`` in SI, the ``m g h``-scaled ones resolved against the
    biomechanical values in ``values`` (a ParameterSet's ``values`` or any mapping)."""
    p = REGISTRY[name]
    return p.bounds_for(_BodyScale(values)) if p.mgh is not None else (p.lower, p.upper)


class _BodyScale:
    """The two m g h scales of Table I from resolved biomechanical values."""

    def __init__(self, vals):
        self.mgh_trunk = vals["m_t"] * vals["g"] * vals["h_t"]
        self.mgh_body = vals["m_b"] * vals["g"] * vals["h_b"]


def read_params_json(path) -> dict[str, float]:
    """Read a ``{name: value}`` JSON file with a one-line error for any problem."""
    from ..errors import read_json

    path = Path(path)
    data = read_json(path)
    if isinstance(data, dict) and "params" in data and isinstance(data["params"], dict):
        data = data["params"]  # a fit's result.json
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object {{name: value}}")
    if "people" in data and "group" in data and not any(k in REGISTRY for k in data):
        raise InputError(f"{path}: a fit-frf result holds one parameter set per person (people[i].params) and per "
                         "eye condition (group.EYES.params), not one; write the one you want as {name: value}")
    out = {}
    for k, v in data.items():
        out[k] = check_value(k, v, str(path))
    return out


def glossary() -> str:
    """A Markdown table of the registry (symbol, code name, unit, group, default, bounds, meaning)."""
    from .body import Body

    body = Body.winter()
    rows = ["| symbol | name | unit | group | default | bounds | meaning |", "|---|---|---|---|---|---|---|"]
    for p in REGISTRY.values():
        d = p.default_for(body) if (p.default is not None or p.mgh or p.group == "biomechanical") else float("nan")
        lo, hi = p.bounds_for(body)
        rows.append(f"| ${p.symbol}$ | `{p.name}` | {p.unit} | {p.group} | {d:.4g} | [{lo:.3g}, {hi:.3g}] | {p.meaning} |")
    return "\n".join(rows)
