"""Anthropometrics: the 14 biomechanical parameters of Table AIII from height and mass.

Segment lengths, masses, centre-of-mass locations and radii of gyration follow
Winter, *Biomechanics and Motor Control of Human Movement* (4th ed., 2009),
Fig. 4.1 and Table 4.1 (thesis ref. [22]). The legs are thighs plus shanks of
both sides (the feet stand on the plate and do not move); the trunk is Winter's
HAT segment (head, arms, trunk) from the greater trochanter to the glenohumeral
joint. The derived quantities m_b, h_b, J_t,h and J_b,a (Eqs. 11, 17, 19) are
computed in one place, :func:`derived`.
"""
from __future__ import annotations

from dataclasses import InitVar, asdict, dataclass, fields, replace

from ..errors import InputError

__all__ = ["Body", "derived", "DERIVED", "DEFAULT_HEIGHT", "DEFAULT_MASS"]

#: Default anthropometry (an average adult; documented in docs/model.md).
DEFAULT_HEIGHT = 1.70  # m
DEFAULT_MASS = 68.0  # kg

# Winter Fig. 4.1: landmark heights as fractions of body height H.
_ANKLE, _KNEE, _HIP, _SHOULDER, _EAR = 0.039, 0.285, 0.530, 0.818, 0.936
# Winter Table 4.1 (per side for the limbs): mass fraction, COM from proximal end / length,
# radius of gyration about the COM / length.
_THIGH = (0.100, 0.433, 0.323)
_SHANK = (0.0465, 0.433, 0.302)
_HAT = (0.678, 0.626, 0.496)

DERIVED = ("m_b", "h_b", "j_th", "j_ba")


def derived(v) -> dict[str, float]:
    """m_b, h_b, J_t,h, J_b,a from segment values (a mapping with l_l, h_l, h_t, m_l, m_t, j_l, j_t)."""
    m_b = v["m_l"] + v["m_t"]
    h_b = (v["m_l"] * v["h_l"] + v["m_t"] * (v["l_l"] + v["h_t"])) / m_b  # Eq. 17
    j_th = v["j_t"] + v["m_t"] * v["h_t"] ** 2  # Eq. 11
    j_ba = v["j_l"] + v["m_l"] * v["h_l"] ** 2 + v["j_t"] + v["m_t"] * (v["l_l"] + v["h_t"]) ** 2  # Eq. 19
    return {"m_b": m_b, "h_b": h_b, "j_th": j_th, "j_ba": j_ba}


@dataclass(frozen=True)
class Body:
    """Segment parameters of the double inverted pendulum (SI).

    Attributes are the ten independent values of Table AIII; the four derived ones
    are properties. Use :meth:`winter` to compute them from height and mass.
    """

    l_l: float  # ankle to hip joint
    l_t: float  # hip joint to vestibular organ
    h_s: float  # hip joint to shoulder (F_s application)
    h_l: float  # ankle to leg COM
    h_t: float  # hip to trunk COM
    g: float  # gravity
    m_l: float
    m_t: float
    j_l: float  # leg inertia about its COM
    j_t: float  # trunk inertia about its COM
    height: float | None = None
    mass: float | None = None
    where: InitVar[str] = "body"  # what the error messages name (a file, an option)

    def __post_init__(self, where):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("height", "mass") and v is None:
                continue
            if not isinstance(v, (int, float)) or not (v > 0) or v != v or v == float("inf"):
                raise InputError(f"{where}: {f.name} must be a positive finite number, got {v!r}")

    # --- derived (Eqs. 11, 17, 19) ------------------------------------------------------
    @property
    def m_b(self) -> float:
        return derived(asdict(self))["m_b"]

    @property
    def h_b(self) -> float:
        return derived(asdict(self))["h_b"]

    @property
    def j_th(self) -> float:
        return derived(asdict(self))["j_th"]

    @property
    def j_ba(self) -> float:
        return derived(asdict(self))["j_ba"]

    @property
    def mgh_trunk(self) -> float:
        return self.m_t * self.g * self.h_t

    @property
    def mgh_body(self) -> float:
        return self.m_b * self.g * self.h_b

    # --- construction -------------------------------------------------------------------
    @classmethod
    def winter(
        cls,
        height: float = DEFAULT_HEIGHT,
        mass: float = DEFAULT_MASS,
        leg_length: float | None = None,
        trunk_length: float | None = None,
        shoulder_height: float | None = None,
        g: float = 9.81,
        where: str = "body",
    ) -> "Body":
        """Winter's anthropometric estimate for a person of ``height`` (m) and ``mass`` (kg).

        ``leg_length`` (ankle to hip), ``trunk_length`` (hip to vestibular organ) and
        ``shoulder_height`` (hip to shoulder), when measured, replace Winter's
        estimates; segment COMs and inertias scale with the measured lengths.
        """
        for name, v, lo, hi in (("height", height, 1.0, 2.3), ("mass", mass, 25.0, 250.0)):
            if not isinstance(v, (int, float)) or not (lo <= v <= hi):
                raise InputError(f"{where}: {name} = {v!r} outside the plausible range [{lo}, {hi}]")
        H, M = float(height), float(mass)
        l_l = leg_length if leg_length is not None else (_HIP - _ANKLE) * H
        scale_leg = l_l / ((_HIP - _ANKLE) * H)
        l_thigh = (_HIP - _KNEE) * H * scale_leg
        l_shank = (_KNEE - _ANKLE) * H * scale_leg
        m_th, m_sh = 2 * _THIGH[0] * M, 2 * _SHANK[0] * M
        y_th = l_shank + (1 - _THIGH[1]) * l_thigh  # thigh COM above the ankle
        y_sh = (1 - _SHANK[1]) * l_shank
        m_l = m_th + m_sh
        h_l = (m_th * y_th + m_sh * y_sh) / m_l
        j_l = (
            m_th * (_THIGH[2] * l_thigh) ** 2
            + m_th * (y_th - h_l) ** 2
            + m_sh * (_SHANK[2] * l_shank) ** 2
            + m_sh * (y_sh - h_l) ** 2
        )
        h_s = shoulder_height if shoulder_height is not None else (_SHOULDER - _HIP) * H
        l_hat = h_s  # Winter's HAT runs from the hip to the shoulder joint
        m_t = _HAT[0] * M
        h_t = _HAT[1] * l_hat
        j_t = m_t * (_HAT[2] * l_hat) ** 2
        l_t = trunk_length if trunk_length is not None else (_EAR - _HIP) * H
        return cls(l_l=l_l, l_t=l_t, h_s=h_s, h_l=h_l, h_t=h_t, g=g, m_l=m_l, m_t=m_t, j_l=j_l, j_t=j_t,
                   height=H, mass=M, where=where)

    def replace(self, where: str = "body", **changes) -> "Body":
        return replace(self, where=where, **changes)

    def to_json(self) -> dict:
        d = asdict(self)
        d.update({k: getattr(self, k) for k in DERIVED})
        return d

    @classmethod
    def from_json(cls, data: dict, where: str = "body") -> "Body":
        """From a JSON object: either ``{height, mass[, leg_length, trunk_length, shoulder_height]}``
        (Winter) or explicit segment values, or both (explicit values override Winter)."""
        if not isinstance(data, dict):
            raise InputError(f"{where}: expected a JSON object")
        winter_keys = {"height", "mass", "leg_length", "trunk_length", "shoulder_height"}
        seg_keys = {f.name for f in fields(cls)} - {"height", "mass"}
        unknown = set(data) - winter_keys - seg_keys - set(DERIVED)
        if unknown:
            raise InputError(f"{where}: unknown body field {sorted(unknown)[0]!r}")
        if set(DERIVED) & set(data):
            raise InputError(f"{where}: {sorted(set(DERIVED) & set(data))[0]!r} is derived; override it as a parameter instead")
        try:
            w = {k: float(data[k]) for k in winter_keys if k in data}
            s = {k: float(data[k]) for k in seg_keys if k in data}
        except (TypeError, ValueError):
            raise InputError(f"{where}: body fields must be numbers") from None
        body = cls.winter(**w, where=where) if w or not s else None
        if body is None:
            missing = seg_keys - set(s)
            if missing:
                raise InputError(f"{where}: missing body field {sorted(missing)[0]!r} (or give height and mass)")
            return cls(**s, where=where)
        return body.replace(where, **s) if s else body

    @classmethod
    def from_file(cls, path) -> "Body":
        from ..errors import read_json

        return cls.from_json(read_json(path), str(path))
