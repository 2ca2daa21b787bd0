"""Writes the notebooks (saved without outputs). Run: python notebooks/_make.py"""
from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).parent
SETUP = """import os, sys
from pathlib import Path
sys.path.insert(0, str(Path.cwd().parent))  # the repository root, when run from notebooks/
QUICK = os.environ.get("DECCASADI_QUICK", "0") == "1"  # the test suite runs the notebooks small
import numpy as np
import matplotlib.pyplot as plt
%matplotlib inline"""


def nb(cells):
    book = nbf.v4.new_notebook()
    book.cells = [nbf.v4.new_markdown_cell(c[3:]) if c.startswith("md:") else nbf.v4.new_code_cell(c) for c in cells]
    book.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    return book


books = {
    "01_model_and_jacobians.ipynb": [
        "md:# The DEC model and its symbolic Jacobians\nThe closed loop of Fig. 4 as one CasADi Function per step; "
        "a BalRoom-like trial; the Jacobian of a step with respect to named parameters, and its sparsity.",
        SETUP,
        """from deccasadi.model.dec import build_model, ModelSpec, INPUTS
from deccasadi.model.parameters import ParameterSet, glossary
from deccasadi.sim.simulator import Simulator
from deccasadi.model.stimuli import condition
model = build_model(ModelSpec())
print(model.nx, "states,", model.np, "parameters,", model.step.n_instructions(), "instructions per step")""",
        "md:## The parameter registry (the glossary of the thesis' symbols)",
        "from IPython.display import Markdown\nMarkdown(glossary())",
        "md:## A trial of the `high` condition with the Start set",
        """sim = Simulator()
P = ParameterSet.from_preset("start")
period = 8.0 if QUICK else 16.0
st = condition("high", period=period)
r = sim.run(P, st, 8, signals=["fs_hat", "ls_hat", "T_ea", "e_a"])
fig, ax = plt.subplots(3, 1, figsize=(9, 6), sharex=True)
ax[0].plot(r.t, np.degrees(r.inputs[INPUTS.index("FS")]), label="FS (support surface)")
ax[0].plot(r.t, np.degrees(r.signals["fs_hat"]), label="foot-in-space estimate")
ax[1].plot(r.t, np.degrees(r.LS), label="LS"); ax[1].plot(r.t, np.degrees(r.TS), label="TS")
ax[2].plot(r.t, r.signals["T_ea"], label="external ankle torque estimate (N·m)")
for a in ax: a.legend(fontsize=8); a.grid(alpha=.3)
ax[0].set_ylabel("deg"); ax[1].set_ylabel("deg"); ax[2].set_xlabel("time (s)")""",
        "md:## The Jacobian of one step with respect to named parameters\n`Model.step_jacobian` returns a "
        "CasADi Function; here evaluated at a state of the trial, and its sparsity pattern.",
        """names = ["g_fs", "t_fs", "g_ls", "td_a", "kp_a"]
Jf = model.step_jacobian(names, of="x_next")
print(Jf)
p = model.param_vector(P); w = np.asarray(model.weights(p)).ravel()
x = np.zeros(model.nx); u = st.cycle()[:, 100]
J = np.asarray(Jf(x, u, p, w))
plt.figure(figsize=(4, 6)); plt.spy(Jf.sparsity_out(0), markersize=3, aspect="auto")
plt.xticks(range(len(names)), names, rotation=90); plt.ylabel("state"); plt.title("∂x_next/∂p: structure")""",
        "md:## The sparsity of the identification NLP (a small problem), in its two transcriptions",
        """from deccasadi.fit.identify import IdentificationProblem
from deccasadi.data.condition import FitCondition
conds = [FitCondition(c, s, sim.run(P, s, 3).average()) for c in ("low", "high") for s in [condition(c, period=4.0)]]
prob = IdentificationProblem(conds, base=P, fitted=("g_fs", "g_ls", "td_a"), cycles=3)
from deccasadi.fit.transcription import MultipleShooting
fig, ax = plt.subplots(2, 2, figsize=(9, 8))
for j, form in enumerate(("lifted", "condensed")):  # two transcriptions of one NLP (docs/model.md)
    ms = MultipleShooting(prob.simulator, prob.objective(), prob.base, prob.fitted, formulation=form)
    ms.build_solver()
    print(f"{form}: {ms.nv} variables, {ms.ng} constraints, {ms.jac_sparsity.nnz()} Jacobian and "
          f"{ms.hess_sparsity.nnz()} Hessian nonzeros")
    ax[0, j].spy(ms.jac_sparsity, markersize=0.2, aspect="auto"); ax[0, j].set_title(f"{form}: constraint Jacobian")
    ax[1, j].spy(ms.hess_sparsity, markersize=0.2, aspect="auto"); ax[1, j].set_title(f"{form}: Gauss-Newton Hessian")
print("chosen by default:", "lifted" if prob.transcription().lifted else "condensed")""",
        "md:## Named parameter sensitivities of the fitted sway",
        """from deccasadi.fit.identifiability import output_sensitivity
r, Jr = output_sensitivity(prob, {k: P[k] for k in prob.fitted})
rel = np.linalg.norm(Jr * np.array([P[k] for k in prob.fitted]), axis=0)
plt.bar(prob.fitted, rel); plt.ylabel("‖∂r/∂log θ‖"); plt.title("sensitivity of the relative error to each parameter")""",
    ],
    "02_identification.ipynb": [
        "md:# Identification and identifiability\nA self-fit: data simulated with a known parameter set, fitted "
        "by the multiple-shooting NLP from a start within ±30 %, then the identifiability analysis.",
        SETUP,
        """from deccasadi.fit.identify import IdentificationProblem
from deccasadi.fit.identifiability import analyze
from deccasadi.model.parameters import ParameterSet
from deccasadi.plots import singular_values, correlation_heatmap, recovery, sway_fit
from deccasadi.sim.simulator import Simulator
from deccasadi.model.stimuli import condition
from deccasadi.data.condition import FitCondition
sim = Simulator()
truth = ParameterSet.from_preset("subject3")
period, cycles = (4.0, 3) if QUICK else (16.0, 8)
fitted = ("g_fs", "t_fs", "g_ls", "g_ga", "td_h", "td_a") if QUICK else None
conds = [FitCondition(c, s, sim.run(truth, s, cycles).average()) for c in ("low", "med", "high")
         for s in [condition(c, period=period)]]
prob = IdentificationProblem(conds, base=truth, fitted=fitted, cycles=cycles)
starts = prob.starts(2, seed=1, center={k: truth[k] for k in prob.fitted})
res = prob.fit("ipopt", start_points=starts, workers=1)
print(res.message); res.vaf""",
        """ident = analyze(prob, res.params)
print(ident.summary())
singular_values(ident.singular_values);""",
        "correlation_heatmap(ident.correlation, prob.fitted);",
        "recovery([s['params'] for s in res.starts if s.get('params')], truth.values, prob.fitted);",
        """ev = prob.evaluate(res.params)
sway_fit(prob.conditions, {s.condition: s.average() for s in ev['simulations']});""",
    ],
    "03_closing_the_loop.ipynb": [
        "md:# Closing the loop\nData with an undeclared effect (a lag in the rod forces, at a magnitude the package "
        "does not document); the pipeline fits the base model, attributes the residual to the perturbations' "
        "pathways, scores every library effect and every generic augmentation without refitting, refits the best "
        "and judges them on held-out cycles and on a held-out condition.",
        SETUP,
        """from deccasadi.model.body import Body
from deccasadi.sim.synthetic import simulate_trial
from deccasadi.loop.discover import discover
from deccasadi.model.effects import EFFECTS
from deccasadi.data.io import Trial
from deccasadi.model.parameters import ParameterSet
from deccasadi.plots import residual_spectrum
body = Body.winter(); truth = ParameterSet.from_preset("subject2", body)
period, conds = (4.0, ("low", "high")) if QUICK else (16.0, ("low", "med", "high"))
trials = []
for i, c in enumerate(conds):
    t, d, m = simulate_trial(truth, body, c, 8, 2e-4, i, ("force_lag",), {"tau_f": 0.11}, period=period)
    trials.append(Trial(f"<{c}>", t, d, m))
kw = dict(fitted=("g_fs", "g_ls", "g_ga", "td_a"), n_refit=1, augment=False,
          base=truth.replace(**{k: ParameterSet.from_preset("start")[k] for k in ("g_fs", "g_ls", "g_ga", "td_a")})) if QUICK else {}
res = discover(trials, **kw)
print(res["verdict"])""",
        "residual_spectrum(res['_spectra']);",
        """for r in res['ranking'][:10]: print(f"{r['effect']:34s} score {r['score']:10.2f}  p {r['p_value']:.2g}")
print('before', res['baseline']['objective'], 'after', res['after']['objective'])""",
    ],
    "04_measured_data.ipynb": [
        "md:# Measured data: the Freiburg tilt FRFs\nOne person, eyes closed: the group-mean fit, then this person's "
        "fit on both amplitudes and segments (the quasi-linear search model, judged by the time-domain simulation "
        "with the lab's estimator), each amplitude predicted from the other, against the noise ceiling and the "
        "leave-one-out group mean (data: `../shared/data/freiburg`, see its README).",
        SETUP,
        """from deccasadi.experiments.freiburg import load_freiburg
from deccasadi.experiments.frf_fit import (FRFModel, FRF_SEARCH_FITTED, fit_frf, group_mean, person_fit,
                                           noise_ceiling, loo_group_mean)
from deccasadi.model.parameters import ParameterSet
from deccasadi.plots import bode
data = load_freiburg()
subject = sorted({s for s, _ in data})[0]
meas = data[(subject, "closed")]
G = group_mean(data, "closed")
g = fit_frf(FRFModel("closed", FRF_SEARCH_FITTED, ParameterSet.from_preset("start").replace(g_fs=1.5, t_fs=0.004)),
            G, n_random=0, max_iter=20 if QUICK else 160)
print("group mean: frf_vaf", round(g["frf_vaf"], 3))
rec = person_fit(meas, "closed", ParameterSet.from_preset("start"), {"g_fs": 1.5, "t_fs": 0.004, **g["params"]},
                 fitted=("g_ls", "g_fs", "td_h", "td_a", "kp_a", "kd_a", "kp_h", "kd_h"), discover=False,
                 max_iter=15 if QUICK else 40)
print(subject, "frf_vaf", round(rec["frf_vaf"], 3), "held-out amplitude", round(rec["heldout_frf_vaf"], 3),
      "ceiling", round(noise_ceiling(data, subject, "closed"), 3), "group mean of the others",
      round(loo_group_mean(data, subject, "closed"), 3))""",
        """import numpy as np
H = {(k.rsplit("_", 1)[0], float(k.rsplit("_", 1)[1])): np.asarray(v) for k, v in rec["H"].items()}
bode([("measured", meas, {"ls": "-", "marker": "o", "ms": 3}), ("model", H, {"ls": "--"})],
     title=f"{subject}, eyes closed");""",
    ],
}
for name, cells in books.items():
    nbf.write(nb(cells), HERE / name)
print("wrote", ", ".join(books))
