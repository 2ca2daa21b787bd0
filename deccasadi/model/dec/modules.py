"""Conversion boxes (Section II.B.3), hip module and ankle module (Appendix A.C).

Conversion boxes: torque estimate → gain → dead zone → filter, then divided by
m g h to an angle equivalent (Eqs. 21, 22). The gravitational estimates have a
thresholded path plus a parallel 1st-order low-pass path with its own gain. The
tilt-velocity estimates (ls, fs) pass gain and dead zone and are integrated.

Both controllers are PD. The D part acts on the angle part of the error only (the
ts estimate ls̈+tl for the hip, the bs estimate for the ankle), whose rates are
sensed signals; the torque-equivalent terms enter the P part. docs/model.md
("PD controllers") gives the reason.
"""
from __future__ import annotations

from ..blocks import butterworth2_step, lowpass1_step
from .estimates import body_weights


def convert_and_control(ctx) -> None:
    s, p, x, nxt, dt = ctx.sig, ctx.p, ctx.x, ctx.nxt, ctx.dt
    # --- hip conversion box ------------------------------------------------------------
    in_ih = ctx.dz("t_ih", p["g_ih"] * s["T_ih"])
    in_eh = ctx.dz("t_eh", p["g_eh"] * s["T_eh"])
    # the filters' outputs: with the midpoint scheme half a step ahead of the state (y + dt/2·ẏ),
    # which removes the half-step lag of holding the filter input over the step
    lead = 0.5 * dt if ctx.scheme == "midpoint" else 0.0
    s["y_ih"] = x["bw_ih"][0] + lead * x["bw_ih"][1]
    s["y_gh"] = ctx.dz("t_gh", p["g_gh"] * s["T_gh"]) + p["g_ph"] * x["lp_ph"]
    s["y_eh"] = x["bw_eh"][0] + lead * x["bw_eh"][1]
    s["ls_hat_dot"] = ctx.dz("t_ls", p["g_ls"] * s["ls_dot_est"])
    # --- ankle conversion box ----------------------------------------------------------
    in_ea = ctx.dz("t_ea", p["g_ea"] * s["T_ea"])
    s["y_ga"] = ctx.dz("t_ga", p["g_ga"] * s["T_ga"]) + p["g_pa"] * x["lp_pa"]
    s["y_ea"] = x["bw_ea"][0] + lead * x["bw_ea"][1]
    s["fs_hat_dot"] = ctx.dz("t_fs", p["g_fs"] * s["fs_dot_est"])
    # the velocity integrators' outputs: with the midpoint scheme the state is the integral up to
    # t_k minus half a step of the current rate, so state + dt/2·rate is the trapezoid integral
    half = 0.5 * dt if ctx.scheme == "midpoint" else 0.0
    s["ls_hat"] = x["ls_hat"] + half * s["ls_hat_dot"]
    s["fs_hat"] = x["fs_hat"] + half * s["fs_hat_dot"]

    # --- hip module (Eq. 21) -------------------------------------------------------------
    mgh_t = p["m_t"] * p["g"] * p["h_t"]
    s["ts_h"] = s["ls_hat"] + s["tl"]
    s["ts_h_dot"] = s["ls_hat_dot"] + s["tl_dot"]
    s["e_h"] = s["ts_h"] + (s["y_ih"] + s["y_gh"] + s["y_eh"]) / mgh_t
    s["u_h"] = -(p["kp_h"] * s["e_h"] + p["kd_h"] * s["ts_h_dot"])
    # --- ankle module (Eq. 22) -----------------------------------------------------------
    c_l, c_t, mh = body_weights(p)
    mgh_b = p["m_b"] * p["g"] * p["h_b"]
    s["ls_a"] = s["fs_hat"] + s["lf"]
    s["bs_a"] = (c_l * s["ls_a"] + c_t * s["ts"]) / mh
    s["bs_a_dot"] = (c_l * (s["fs_hat_dot"] + s["lf_dot"]) + c_t * s["ts_dot"]) / mh
    s["e_a"] = s["bs_a"] + (s["y_ga"] + s["y_ea"]) / mgh_b
    s["u_a"] = -(p["kp_a"] * s["e_a"] + p["kd_a"] * s["bs_a_dot"])

    # --- next values of the controller's states -----------------------------------------
    nxt["ls_hat"] = x["ls_hat"] + dt * s["ls_hat_dot"]
    nxt["fs_hat"] = x["fs_hat"] + dt * s["fs_hat_dot"]
    for name, inp, fc in (("bw_ih", in_ih, "fc_ih"), ("bw_eh", in_eh, "fc_eh"), ("bw_ea", in_ea, "fc_ea")):
        y, v = butterworth2_step(x[name][0], x[name][1], inp, p[fc], dt, ctx.scheme == "midpoint")
        nxt[name] = (y, v)
    nxt["lp_ph"] = lowpass1_step(x["lp_ph"], s["T_gh"], p["fc_ph"], dt)
    nxt["lp_pa"] = lowpass1_step(x["lp_pa"], s["T_ga"], p["fc_pa"], dt)
