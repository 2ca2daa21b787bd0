"""Figures with units, legends and titles a reader understands without the code."""
from __future__ import annotations

import numpy as np

__all__ = ["sway_fit", "save", "residual_spectrum", "INPUT_COLORS"]

INPUT_COLORS = {"FS": "tab:blue", "VS": "tab:green", "F_h": "tab:orange", "F_s": "tab:red", "a_b": "tab:purple",
                "none": "0.6"}


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def save(fig, path):
    """Write a figure as PNG and close it; an OSError (a full disk, a read-only folder) becomes
    one line naming the file (``jsonio.DiskFullError``, exit status 2 in the CLI)."""
    from pathlib import Path

    from .jsonio import output_error

    path = Path(path)
    try:
        fig.savefig(path, dpi=110)
    except OSError as e:
        raise output_error(path, e) from None
    finally:
        _plt().close(fig)
    return path


def _segment_grid(conds, height, xlabel, ylabel):
    """A figure with the trunk (TS) row above the leg (LS) row and one column per condition;
    yields (ax, condition, signal) with the shared labels and grid already set."""
    plt = _plt()
    fig, axes = plt.subplots(2, len(conds), figsize=(4.2 * len(conds), height), sharex=True, squeeze=False)

    def cells():
        for j, c in enumerate(conds):
            for i, key in enumerate(("TS", "LS")):
                ax = axes[i, j]
                ax.set_ylabel(ylabel.format(key=key))
                ax.grid(alpha=0.3)
                if i == 1:
                    ax.set_xlabel(xlabel)
                yield ax, c, key

    return fig, axes, cells()


def _finish(fig, axes, title, legend_size=8):
    axes[0, 0].legend(fontsize=legend_size, loc="upper right")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def sway_fit(conditions, fitted: dict | list | None = None, title="Measured and fitted sway (cycle average)",
             labels=("fitted",), styles=("--",)):
    """Cycle-averaged LS and TS per condition: measured (solid) and one or more fits.

    ``conditions``: FitCondition list; ``fitted``: one dict {condition: {LS, TS}} or a
    list of them (e.g. before and after adding an effect).
    """
    fits = [] if fitted is None else (fitted if isinstance(fitted, list) else [fitted])
    fig, axes, cells = _segment_grid(conditions, 5.2, "time in cycle (s)", "{key} (deg)")
    for ax, c, key in cells:
        t = c.stimulus.time()
        ax.plot(t, np.degrees(c.measured[key]), "k-", lw=1.2, label="measured")
        for f, lab, sty in zip(fits, labels, styles):
            if c.name in f:
                ax.plot(t, np.degrees(f[c.name][key]), sty, lw=1.2, label=lab)
        ax.set_title(f"{'trunk' if key == 'TS' else 'leg'} in space ({key}), condition {c.name}", fontsize=9)
    return _finish(fig, axes, title)


def residual_spectrum(spectra: dict, title="Residual spectrum by perturbation", f_max=3.2):
    """Amplitude of the residual at each harmonic of the cycle, coloured by the perturbation
    that excites the line (grey: no perturbation: noise and nonlinear distortion).

    ``spectra``: {(condition, signal): {"f", "amp", "lines"}} from ``residual_analysis``.
    """
    conds = sorted({c for c, _ in spectra}, key=lambda c: ["low", "med", "high"].index(c) if c in ("low", "med", "high") else 9)
    fig, axes, cells = _segment_grid(conds, 5.0, "frequency (Hz)", "amplitude (deg)")
    for ax, c, key in cells:
        sp = spectra[(c, key)]
        f, amp = sp["f"], np.degrees(sp["amp"])
        owner = np.full(len(f), "none", dtype=object)
        for name, ks in sp["lines"].items():
            owner[ks[ks < len(f)]] = name
        keep = (f > 0) & (f <= f_max)
        for name in ("none", *sp["lines"]):
            m = keep & (owner == name)
            if m.any():
                ax.vlines(f[m], 0, amp[m], color=INPUT_COLORS.get(name, "k"), lw=1.5 if name != "none" else 0.8,
                          label=name if name != "none" else "no perturbation")
        ax.set_title(f"{key} residual, condition {c}", fontsize=9)
    return _finish(fig, axes, title, legend_size=7)


def bode(curves: list, title="Tilt FRF", keys=None, gain_label="gain (deg/deg)"):
    """Gain and phase of FRFs against frequency.

    ``curves``: list of (label, {(segment, amplitude): complex H (11,)}, style); bins that are
    NaN (not measured) are left out. One colour per amplitude. ``gain_label``: the gain axis'
    label (a ratio of FRFs is dimensionless).
    """
    from .data.frf import F_BINS

    plt = _plt()
    keys = keys or sorted({k for _, H, _ in curves for k in H}, key=lambda k: (k[0], k[1]))
    segs = sorted({k[0] for k in keys}, key=lambda s: ("hip", "shoulder").index(s))
    amps = sorted({k[1] for k in keys})
    palette = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange")
    colors = {a: palette[i % len(palette)] for i, a in enumerate(amps)}
    fig, axes = plt.subplots(2, len(segs), figsize=(5.2 * len(segs), 6.0), sharex=True, squeeze=False)
    for j, seg in enumerate(segs):
        for label, H, style in curves:
            for amp in amps:
                if (seg, amp) not in H:
                    continue
                h = np.asarray(H[(seg, amp)], complex)
                ok = np.isfinite(h)
                ph = np.degrees(np.unwrap(np.angle(h[ok])))
                kw = dict(color=colors[amp], **style)
                axes[0, j].loglog(F_BINS[ok], np.abs(h[ok]), label=f"{label}, {amp:g}°", **kw)
                axes[1, j].semilogx(F_BINS[ok], ph, **kw)
        name = "leg in space (hip marker)" if seg == "hip" else "trunk in space (shoulder - hip)"
        axes[0, j].set_title(name, fontsize=10)
        axes[0, j].set_ylabel(gain_label)
        axes[1, j].set_ylabel("phase (deg)")
        axes[1, j].set_xlabel("frequency (Hz)")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3, which="both")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def frf_vaf_against_ceiling(people: list, title="Per-person frf_vaf against what the data can tell"):
    """Each person-eye fit: frf_vaf (in sample, and on the held-out amplitude) against the
    noise ceiling, with the leave-one-out group-mean predictor; y = x and the overfitting line
    y = x + 0.03."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.2, 5.6))
    marks = {"closed": "o", "open": "s"}
    for eyes, mk in marks.items():
        sub = [p for p in people if p.get("success") and p["eyes"] == eyes]
        if not sub:
            continue
        c = np.array([p["ceiling"] for p in sub])
        ax.scatter(c, [p["frf_vaf_after"] for p in sub], marker=mk, s=22, color="tab:blue",
                   label=f"fit, eyes {eyes}")
        ax.scatter(c, [p.get("heldout_frf_vaf") for p in sub], marker=mk, s=14, facecolors="none",
                   edgecolors="tab:red", label=f"held-out amplitude, eyes {eyes}")
        ax.scatter(c, [p["loo_group_mean"] for p in sub], marker="x", s=14, color="0.5",
                   label=f"leave-one-out group mean, eyes {eyes}")
    lo = 0.3
    ax.plot([lo, 1], [lo, 1], "k-", lw=0.8, label="ceiling")
    ax.plot([lo, 1], [lo + 0.03, 1.03], "k:", lw=0.8, label="ceiling + 0.03 (overfitting)")
    ax.set_xlim(lo, 1.0)
    ax.set_ylim(lo, 1.03)
    ax.set_xlabel("noise ceiling (amplitude-replicate estimate)")
    ax.set_ylabel("frf_vaf")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def population_z(people: list, threshold: float, title="Each person against the other people"):
    """Per fitted parameter, every person-eye's z against the other people's maximum-likelihood
    fits (``population_comparison``), eyes closed and open side by side; the lines at
    ±``threshold`` mark what is called atypical, those points named."""
    plt = _plt()
    recs = [p for p in people if p.get("population_comparison")]
    names = sorted({n for p in recs for n in p["population_comparison"]})
    fig, ax = plt.subplots(figsize=(max(6.0, 0.75 * len(names) + 2), 4.4))
    rng = np.random.default_rng(0)
    for dx, (eyes, mk, col) in zip((-0.17, 0.17), (("closed", "o", "tab:blue"), ("open", "s", "tab:orange"))):
        labelled = False  # the legend entry on the first parameter this eye condition has
        for i, n in enumerate(names):
            z = [(p["population_comparison"][n]["z"], p["subject"]) for p in recs
                 if p["eyes"] == eyes and n in p["population_comparison"]]
            if not z:
                continue
            x = i + dx + rng.uniform(-0.07, 0.07, len(z))
            ax.scatter(x, [np.clip(v, -8, 8) for v, _ in z], marker=mk, s=10, color=col, alpha=0.7,
                       label=None if labelled else f"eyes {eyes}")
            labelled = True
            for xi, (v, s) in zip(x, z):
                if abs(v) >= threshold:
                    ax.annotate(s, (xi, np.clip(v, -8, 8)), fontsize=6, xytext=(3, 0), textcoords="offset points")
    for y in (-threshold, threshold):
        ax.axhline(y, color="k", ls=":", lw=0.8)
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, rotation=45, fontsize=8)
    ax.set_ylabel("z against the other people (clipped at ±8)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def singular_values(sv, title="Singular values of the relative output sensitivity"):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    sv = np.asarray(sv)
    ax.semilogy(np.arange(1, len(sv) + 1), sv / sv[0], "o-")
    ax.axhline(1e-3, color="0.5", ls="--", lw=0.8, label="weak-direction threshold (1e-3)")
    ax.set_xlabel("index")
    ax.set_ylabel("σ_i / σ_1")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def correlation_heatmap(corr, names, title="Parameter correlation at the optimum"):
    plt = _plt()
    n = len(names)
    fig, ax = plt.subplots(figsize=(0.38 * n + 2.5, 0.38 * n + 1.8))
    im = ax.imshow(np.nan_to_num(np.asarray(corr)), vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(n))
    ax.set_yticks(range(n))
    ax.set_xticklabels(names, rotation=90, fontsize=7)
    ax.set_yticklabels(names, fontsize=7)
    fig.colorbar(im, ax=ax, label="correlation")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def recovery(estimates: list, truth: dict, names, title="Parameter recovery (estimate / truth)"):
    """Like the thesis' Fig. 11: each start's estimate normalised by the true value."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(0.42 * len(names) + 3, 4))
    x = np.arange(len(names))
    for i, est in enumerate(estimates):
        ax.plot(x, [est[n] / truth[n] for n in names], "o", ms=5, alpha=0.8, label=f"start {i + 1}")
    ax.axhline(1, color="k", lw=0.8)
    ax.axhspan(0.95, 1.05, color="0.85", label="±5 %")
    ax.set_yscale("log")
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=90, fontsize=8)
    ax.set_ylabel("estimate / truth")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, ncol=3)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return fig


def delta_vaf_bars(dvaf: dict, title="Change of VAF when a biomechanical parameter changes by ±10 %"):
    """Like the thesis' Fig. 12. ``dvaf``: {param: {"-10%": {"LS", "TS"}, "+10%": {...}}} in %."""
    plt = _plt()
    names = list(dvaf)
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
    for ax, seg in zip(axes, ("TS", "LS")):
        ax.bar(x - 0.2, [dvaf[n]["-10%"][seg] for n in names], 0.4, label="−10 %")
        ax.bar(x + 0.2, [dvaf[n]["+10%"][seg] for n in names], 0.4, label="+10 %")
        ax.set_xticks(x)
        ax.set_xticklabels(names, rotation=90, fontsize=8)
        ax.set_title(f"{'trunk' if seg == 'TS' else 'leg'} segment ({seg})", fontsize=10)
        ax.axhline(0, color="k", lw=0.6)
        ax.grid(alpha=0.3, axis="y")
    axes[0].set_ylabel("ΔVAF (percentage points, mean of 3 conditions)")
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def error_before_after(cases: dict, title="Error before and after adding the selected effect"):
    """``cases``: {true effect: discovery result}. Bars of E_tot of the base fit and of the fit with the
    selected effect (or the best candidate's, hatched, when nothing was selected), log scale."""
    plt = _plt()
    names = list(cases)
    x = np.arange(len(names))
    before = [cases[n]["baseline"]["objective"] for n in names]
    after = [cases[n]["after"]["objective"] for n in names]
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * len(names) + 2), 3.8))
    ax.bar(x - 0.2, before, 0.4, label="base model", color="0.6")
    labelled = set()
    for i, n in enumerate(names):
        sel = cases[n]["selected"]
        lab = "with the selected effect" if sel else "best candidate (not selected)"
        ax.bar(x[i] + 0.2, after[i], 0.4, color="tab:blue" if sel else "white", edgecolor="tab:blue",
               hatch=None if sel else "//", label=None if lab in labelled else lab)
        labelled.add(lab)
        best = cases[n].get("best_candidate")
        ax.text(x[i] + 0.2, after[i], sel or (f"none (best: {best})" if best else "none"), ha="center", va="bottom",
                fontsize=7, rotation=90)
    ax.set_yscale("log")
    ax.set_ylim(top=max(before + after) * 300)  # room for the labels
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=30, ha="right", fontsize=8)
    ax.set_xlabel("effect in the data (undeclared to the fit)")
    ax.set_ylabel("E_tot (Eq. 2, relative)")
    ax.legend(fontsize=8, bbox_to_anchor=(1.01, 1.0), loc="upper left")
    ax.grid(alpha=0.3, axis="y")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def recovery_truths(results: list, names, title="Recovery from the start preset: estimate / truth per truth"):
    """Estimate/truth (log scale) of every parameter for every truth; filled markers: called
    identifiable by the report at that fit; the band is ±1 %."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 4.8))
    x = np.arange(len(names))
    for k, r in enumerate(results):
        if not r.get("params"):
            continue
        ratio = np.array([r["params"][n] / r["truth"][n] for n in names])
        ident = set(r.get("identifiable") or [])
        off = (k - (len(results) - 1) / 2) * 0.07
        face = ["C%d" % (k % 10) if n in ident else "none" for n in names]
        ax.scatter(x + off, ratio, s=18, facecolors=face, edgecolors="C%d" % (k % 10),
                   label=f"truth {k}" + ("" if r.get("converged") else " (not converged)"))
    ax.axhspan(0.99, 1.01, color="0.85", zorder=0)
    ax.set_yscale("log")
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=60, fontsize=8)
    ax.set_ylabel("estimate / truth")
    ax.grid(alpha=0.3, which="both", axis="y")
    ax.legend(fontsize=7, ncol=4)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def coverage_bars(cov: dict, names, title="Coverage of the 95 % intervals (replicates where identifiable)"):
    """Coverage per parameter and preset, with the 90–98 % target band."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 4.2))
    presets = list(cov)
    x = np.arange(len(names))
    w = 0.8 / max(1, len(presets))
    for i, p in enumerate(presets):
        v = [cov[p][n]["coverage"] if cov[p][n]["coverage"] is not None else np.nan for n in names]
        ax.bar(x + (i - (len(presets) - 1) / 2) * w, v, width=w, label=p)
    ax.axhspan(0.90, 0.98, color="0.85", zorder=0, label="target 90–98 %")
    ax.axhline(0.95, color="k", lw=0.8)
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=60, fontsize=8)
    ax.set_ylim(0, 1.02)
    ax.set_ylabel("coverage")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def augmentation_shape(aug: dict, title=None):
    """The fitted augmentation: its input-output map (static) or its frequency response (dynamic)."""
    plt = _plt()
    c = aug["curve"]
    if c["kind"] == "cross":
        fig, ax = plt.subplots(figsize=(5.6, 4.4))
        ax.axhline(0, color="k", lw=0.8, ls=":", label="nothing added (the base model)")
        ax.plot(c["x"], c["y"], "tab:red", label="fitted")
        ax.set_xlabel(c["x_label"])
        ax.set_ylabel(c["y_label"])
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    elif c["kind"] == "static":
        fig, ax = plt.subplots(figsize=(5.6, 4.4))
        x, y = np.asarray(c["x"]), np.asarray(c["y"])
        ax.plot(x, x, "k:", lw=0.8, label="identity (the base model)")
        ax.plot(x, y, "tab:red", label="fitted")
        ax.set_xlabel(f"{aug['signal']} in")
        ax.set_ylabel(f"{aug['signal']} out")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    else:
        fig, axes = plt.subplots(2, 1, figsize=(5.6, 5.2), sharex=True)
        axes[0].semilogx(c["f"], c["gain"], "tab:red")
        axes[0].axhline(1, color="k", lw=0.8, ls=":")
        axes[0].set_ylabel("gain")
        axes[1].semilogx(c["f"], c["phase_deg"], "tab:red")
        axes[1].set_ylabel("phase (deg)")
        axes[1].set_xlabel("frequency (Hz)")
        for ax in axes:
            ax.grid(alpha=0.3, which="both")
    fig.suptitle(title or f"Beyond the library: {aug['where']}\n{aug['shape']}", fontsize=9)
    fig.tight_layout()
    return fig


def confusion_matrix(cases: list, title="Discovery zoo: truth against what was reported"):
    """Rows: the effect in the data (or clean); columns: what discovery reported (a library
    effect, an augmentation's entry point, or nothing)."""
    plt = _plt()
    truths = sorted({c["truth_effect"] or "clean" for c in cases})
    def said(c):
        if c["selected"]:
            return c["selected"]
        a = c.get("augmentation")
        return f"aug: {a['entry_point']}" if a else "nothing"
    cols = sorted({said(c) for c in cases})
    M = np.zeros((len(truths), len(cols)))
    for c in cases:
        M[truths.index(c["truth_effect"] or "clean"), cols.index(said(c))] += 1
    fig, ax = plt.subplots(figsize=(1.0 + 0.7 * len(cols), 1.2 + 0.45 * len(truths)))
    ax.imshow(M, cmap="Blues")
    for i in range(len(truths)):
        for j in range(len(cols)):
            if M[i, j]:
                ax.text(j, i, int(M[i, j]), ha="center", va="center", fontsize=8)
    ax.set_xticks(range(len(cols)))
    ax.set_xticklabels(cols, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(len(truths)))
    ax.set_yticklabels(truths, fontsize=7)
    ax.set_xlabel("reported")
    ax.set_ylabel("in the data")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig
