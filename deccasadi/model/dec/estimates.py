"""Appendix A.B: the seven disturbance estimates, from unmodified signals (Section II.B.3).

Gains, thresholds and filters are applied afterwards, in the conversion boxes
(``modules.py``); the estimates here are the "accurate" ones.
"""
from __future__ import annotations


def body_weights(p):
    """Eq. 15 weights: bs = (c_l·ls + c_t·ts) / (m_b h_b)."""
    return p["m_l"] * p["h_l"] + p["m_t"] * p["l_l"], p["m_t"] * p["h_t"], p["m_b"] * p["h_b"]


def estimate(ctx) -> None:
    s, p = ctx.sig, ctx.p
    # A.B.2 inertial hip torque (Eq. 9): hip acceleration from head acceleration minus
    # the trunk's rotation (small angles), then the trunk's inertial torque about the hip
    s["x_h_ddot"] = s["x_ves_ddot"] - p["l_t"] * s["ts_ddot"]
    s["T_ih"] = -p["m_t"] * p["h_t"] * s["x_h_ddot"]
    # A.B.3 gravitational hip torque (Eq. 10), small angles
    s["T_gh"] = p["m_t"] * p["g"] * p["h_t"] * s["ts"]
    # A.B.4 external hip torque (Eqs. 11-13): net torque minus the known torques
    s["T_toth"] = p["j_th"] * s["ts_ddot"]
    s["T_eh"] = s["T_toth"] - s["T_gh"] - s["T_ih"] - s["T_ah_sensed"]
    # A.B.5 leg-in-space tilt velocity (Eq. 14)
    s["ls_dot_est"] = s["ts_dot"] - s["tl_dot"]
    # A.B.6 gravitational ankle torque (Eqs. 15-17)
    c_l, c_t, mh = body_weights(p)
    s["ls_est"] = s["ts"] - s["tl"]
    s["bs"] = (c_l * s["ls_est"] + c_t * s["ts"]) / mh
    s["T_ga"] = p["m_b"] * p["g"] * p["h_b"] * s["bs"]
    # A.B.7 external ankle torque (Eqs. 18-19): bs differentiated twice, times J_b,a,
    # minus the gravitational and the active ankle torque (external + internal coupling)
    s["bs_ddot"] = (c_l * (s["ts_ddot"] - s["tl_ddot"]) + c_t * s["ts_ddot"]) / mh
    s["T_tota"] = p["j_ba"] * s["bs_ddot"]
    s["T_ea"] = s["T_tota"] - s["T_ga"] - s["T_aa_sensed"]
    # A.B.8 foot-in-space (support-surface) tilt velocity (Eq. 20)
    s["fs_dot_est"] = s["ts_dot"] - s["tl_dot"] - s["lf_dot"]
