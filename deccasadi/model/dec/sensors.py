"""Appendix A.A: the four sensory systems.

Physical variables (capitals) become internal signals (lower case). The
"differentiated" signals the estimates need (ts̈, tl̈, tv̈) are carried as rates of
the sensed signals (docs/model.md, "Differentiated signals").
"""
from __future__ import annotations

import casadi as ca


def sense(ctx) -> None:
    s, p, u = ctx.sig, ctx.p, ctx.u
    LS, TS, LSd, TSd, LSdd, TSdd = (s[k] for k in ("LS", "TS", "LS_dot", "TS_dot", "LS_ddot", "TS_ddot"))
    # 1) vestibular: trunk-in-space angle, velocity (and its rate), head acceleration in space
    s["ts_ves"] = TS + s.get("vestibular_offset", 0)
    s["ts_ves_dot"] = TSd
    s["ts_ves_ddot"] = TSdd
    s["x_ves_ddot"] = (
        u["a_b"]
        + p["l_l"] * (ca.cos(LS) * LSdd - ca.sin(LS) * LSd**2)
        + p["l_t"] * (ca.cos(TS) * TSdd - ca.sin(TS) * TSd**2)
    )
    # 2) vision: trunk angle relative to the visual scene
    s["tv"] = TS - u["VS"]
    s["tv_dot"] = TSd - u["VS_dot"]
    s["tv_ddot"] = TSdd - u["VS_ddot"]
    # 3) hip proprioception: trunk relative to legs, and the active hip torque (Golgi)
    s["tl"] = TS - LS
    s["tl_dot"] = TSd - LSd
    s["tl_ddot"] = TSdd - LSdd
    s["T_ah_sensed"] = s["T_act_h"]
    # 4) ankle proprioception: legs relative to the foot (the tilting plate), active ankle torque
    s["lf"] = LS - u["FS"]
    s["lf_dot"] = LSd - u["FS_dot"]
    s["T_aa_sensed"] = s["T_act_a"]
