"""The plant: the nonlinear double inverted pendulum by the TMT method (Appendix A.D).

Generalised coordinates q = [LS, TS], the angles of legs and trunk from the
vertical, positive forward (Eq. 23). The body coordinates x_i = T_i(q) (Eq. 24),
the reduced mass matrix M̄ = Tᵀ M T (Eq. 26) and reduced force vector
f̄ = Tᵀ (Σf − M g_conv) (Eq. 27) are built symbolically, not linearised.

Inputs
------
ankle_torque   T_a, from foot to legs (acts on the legs), positive forward
hip_torque     T_h, acts on the trunk; its reaction −T_h acts on the legs
hip_force      F_h, horizontal, at the hip joint (distance l_l from the ankle)
shoulder_force F_s, horizontal, at h_s above the hip along the trunk
base_accel     a_b, anterior–posterior acceleration of the support surface
               (the plant is written in the platform frame: each COM feels −m a_b)

Support-surface tilt FS rotates the feet about the ankle axis and so enters only
through the ankle angle lf = LS − FS (proprioception and passive torque), not here.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["tmt_accelerations", "plant_function", "accelerations", "linearized", "energy", "PLANT_BODY"]

#: The body values the plant uses (the segment values; never the derived ones).
PLANT_BODY = ("l_l", "h_s", "h_l", "h_t", "g", "m_l", "m_t", "j_l", "j_t")


def tmt_accelerations(q, qd, ankle_torque, hip_torque, hip_force, shoulder_force, base_accel, b):
    """q̈ of the double pendulum as a CasADi expression (TMT method).

    ``b`` maps the names in :data:`PLANT_BODY` to numbers or CasADi symbols. ``q`` and ``qd``
    may be expressions (the midpoint state of a step): the TMT transfer matrix is then formed
    at fresh symbols and evaluated there.
    """
    if not (q.is_valid_input() and qd.is_valid_input()):
        qs, qds = ca.SX.sym("q", 2), ca.SX.sym("qd", 2)
        ins = [ankle_torque, hip_torque, hip_force, shoulder_force, base_accel] + [b[n] for n in PLANT_BODY]
        syms = [ca.SX.sym(f"a{i}") for i in range(len(ins))]
        bs = dict(zip(PLANT_BODY, syms[5:]))
        F = ca.Function("tmt", [qs, qds, *syms], [tmt_accelerations(qs, qds, *syms[:5], bs)])
        return F(q, qd, *ins)
    LS, TS = q[0], q[1]
    l_l, h_s, h_l, h_t, g = b["l_l"], b["h_s"], b["h_l"], b["h_t"], b["g"]
    m_l, m_t, j_l, j_t = b["m_l"], b["m_t"], b["j_l"], b["j_t"]
    # Eq. 24: COM positions and orientations of legs and trunk
    xi = ca.vertcat(
        h_l * ca.sin(LS), h_l * ca.cos(LS), LS,
        l_l * ca.sin(LS) + h_t * ca.sin(TS), l_l * ca.cos(LS) + h_t * ca.cos(TS), TS,
    )
    T = ca.jacobian(xi, q)  # Eq. 28
    g_conv = ca.jtimes(ca.mtimes(T, qd), q, qd)  # convective acceleration (dT/dq q̇) q̇
    M = ca.diag(ca.vertcat(m_l, m_l, j_l, m_t, m_t, j_t))  # Eq. 30
    # Eq. 29 with the forces at their points of application: F_h at the hip joint,
    # F_s at the shoulder; a force above a COM adds a moment (r_y F_x) about that COM.
    # Torque signs: forward rotation positive. T_a − T_h on the legs, T_h on the trunk.
    f = ca.vertcat(
        hip_force - m_l * base_accel,
        -m_l * g,
        ankle_torque - hip_torque + hip_force * (l_l - h_l) * ca.cos(LS),
        shoulder_force - m_t * base_accel,
        -m_t * g,
        hip_torque + shoulder_force * (h_s - h_t) * ca.cos(TS),
    )
    Mbar = ca.mtimes([T.T, M, T])  # Eq. 26
    fbar = ca.mtimes(T.T, f - ca.mtimes(M, g_conv))  # Eq. 27
    # Eq. 25 solved in closed form (2x2, Cramer's rule; det > 0 for any q)
    a, bb, c, d = Mbar[0, 0], Mbar[0, 1], Mbar[1, 0], Mbar[1, 1]
    det = a * d - bb * c
    return ca.vertcat((d * fbar[0] - bb * fbar[1]) / det, (a * fbar[1] - c * fbar[0]) / det)


def plant_function(body_values=None) -> ca.Function:
    """CasADi Function ``plant(q, qd, T_a, T_h, F_h, F_s, a_b, body) -> qdd``.

    ``body`` is the vector of :data:`PLANT_BODY` values. With ``body_values`` given
    (a mapping), the body is baked in and the function has no ``body`` input.
    """
    q, qd = ca.SX.sym("q", 2), ca.SX.sym("qd", 2)
    Ta, Th, Fh, Fs, ab = (ca.SX.sym(n) for n in ("T_a", "T_h", "F_h", "F_s", "a_b"))
    if body_values is None:
        bsym = ca.SX.sym("body", len(PLANT_BODY))
        b = {n: bsym[i] for i, n in enumerate(PLANT_BODY)}
        qdd = tmt_accelerations(q, qd, Ta, Th, Fh, Fs, ab, b)
        return ca.Function("plant", [q, qd, Ta, Th, Fh, Fs, ab, bsym], [qdd],
                           ["q", "qd", "T_a", "T_h", "F_h", "F_s", "a_b", "body"], ["qdd"])
    b = {n: float(body_values[n]) for n in PLANT_BODY}
    qdd = tmt_accelerations(q, qd, Ta, Th, Fh, Fs, ab, b)
    return ca.Function("plant", [q, qd, Ta, Th, Fh, Fs, ab], [qdd],
                       ["q", "qd", "T_a", "T_h", "F_h", "F_s", "a_b"], ["qdd"])


_PLANT = None


def _body_vector(body) -> np.ndarray:
    get = body.__getitem__ if hasattr(body, "__getitem__") else (lambda n: getattr(body, n))
    return np.array([get(n) for n in PLANT_BODY], dtype=float)


def accelerations(q, qdot, ankle_torque, hip_torque, hip_force, shoulder_force, body, base_accel=0.0) -> np.ndarray:
    """Angular accelerations [LS̈, TS̈] (rad/s²) as numpy.

    Parameters
    ----------
    q, qdot : array_like, shape (2,) or (2, n)
        [LS, TS] in rad and their rates in rad/s.
    ankle_torque, hip_torque : float or array (N·m)
    hip_force, shoulder_force : float or array (N)
    body : :class:`~deccasadi.body.Body` or :class:`~deccasadi.parameters.ParameterSet`
    base_accel : float or array (m/s²), support-surface translation acceleration

    Wraps :func:`plant_function`, the CasADi Function used everywhere in the model.
    """
    global _PLANT
    if _PLANT is None:
        _PLANT = plant_function()
    q = np.asarray(q, float)
    qdot = np.asarray(qdot, float)
    n = 1 if q.ndim == 1 else q.shape[1]
    bvec = _body_vector(body)
    if n == 1:
        out = _PLANT(q, qdot, ankle_torque, hip_torque, hip_force, shoulder_force, base_accel, bvec)
        return np.asarray(out).ravel()
    F = _PLANT.map(n)
    rows = [np.broadcast_to(np.asarray(v, float), (n,))[None, :]
            for v in (ankle_torque, hip_torque, hip_force, shoulder_force, base_accel)]
    out = F(q, qdot, *rows, bvec)
    return np.asarray(out)


def linearized(body):
    """Small-angle model M0 q̈ = K q + B_u u around upright, u = [T_a, T_h, F_h, F_s].

    Derived independently of the TMT code (by hand) so the two can be compared.
    Returns (M0, K, Bu) as numpy arrays.
    """
    b = {n: float(v) for n, v in zip(PLANT_BODY, _body_vector(body))}
    l_l, h_s, h_l, h_t, g, m_l, m_t, j_l, j_t = (b[n] for n in PLANT_BODY)
    M0 = np.array([[j_l + m_l * h_l**2 + m_t * l_l**2, m_t * l_l * h_t],
                   [m_t * l_l * h_t, j_t + m_t * h_t**2]])
    K = np.diag([(m_l * h_l + m_t * l_l) * g, m_t * h_t * g])
    Bu = np.array([[1.0, -1.0, l_l, l_l], [0.0, 1.0, 0.0, h_s]])
    return M0, K, Bu


def energy(q, qdot, body) -> np.ndarray:
    """Mechanical energy (kinetic + potential, J) of the double pendulum."""
    b = {n: float(v) for n, v in zip(PLANT_BODY, _body_vector(body))}
    LS, TS = np.asarray(q, float)
    w1, w2 = np.asarray(qdot, float)
    vx_t = b["l_l"] * np.cos(LS) * w1 + b["h_t"] * np.cos(TS) * w2
    vy_t = -b["l_l"] * np.sin(LS) * w1 - b["h_t"] * np.sin(TS) * w2
    kin = 0.5 * (b["m_l"] * b["h_l"] ** 2 + b["j_l"]) * w1**2 + 0.5 * b["m_t"] * (vx_t**2 + vy_t**2) + 0.5 * b["j_t"] * w2**2
    pot = b["g"] * (b["m_l"] * b["h_l"] * np.cos(LS) + b["m_t"] * (b["l_l"] * np.cos(LS) + b["h_t"] * np.cos(TS)))
    return kin + pot
