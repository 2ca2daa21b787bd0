"""Section II.B.2 and Fig. 5: vestibular–visual fusion with a visual-scene estimate.

Fusion 1 (angles):   vs = ts_ves − tv
                     ts = W_f1·ts_ves + (1 − W_f1)·(tv + dz(vs, T_f1))
Fusion 2 (velocities) is the same with ts_ves_dot, tv_dot, W_f2, T_f2.

Below threshold the scene motion is taken as noise and the two channels are
averaged; above it the detected scene motion is added back to vision, so vision
leaks at most (1 − W)·T of a visual-scene tilt into the trunk estimate (vision is
"largely attenuated"). W weights the vestibular channel, so W → 1 ignores vision
(as the thesis' fitted W_f1 ≈ 1 was read in its discussion). Without vision
(eyes closed, ``ModelSpec.vision = False``) ts = ts_ves and ts_dot = ts_ves_dot.
"""
from __future__ import annotations


def fuse(ctx) -> None:
    s, p = ctx.sig, ctx.p
    s["vs_est"] = s["ts_ves"] - s["tv"]
    s["vs_dot_est"] = s["ts_ves_dot"] - s["tv_dot"]
    if not ctx.vision:
        s["ts"], s["ts_dot"], s["ts_ddot"] = s["ts_ves"], s["ts_ves_dot"], s["ts_ves_ddot"]
        return

    def fusion1(ves, vis):
        return p["w_f1"] * ves + (1 - p["w_f1"]) * (vis + ctx.dz("t_f1", ves - vis))

    def fusion2(ves, vis):
        return p["w_f2"] * ves + (1 - p["w_f2"]) * (vis + ctx.dz("t_f2", ves - vis))

    s["ts"] = fusion1(s["ts_ves"], s["tv"])
    # the fused velocity and its rate (the "ts_dot differentiated" of Eqs. 9 and 12)
    s["ts_dot"], s["ts_ddot"] = ctx.ddt(fusion2, [s["ts_ves_dot"], s["tv_dot"]], [s["ts_ves_ddot"], s["tv_ddot"]])
