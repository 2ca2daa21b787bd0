"""deccasadi: the multisegmental DEC model of human balance, in CasADi.

The package is layered in the order of the work (each layer imports only the ones
before it): ``model`` (parameters, body, plant, DEC blocks, stimuli, effects) →
``sim`` (the compiled simulator) → ``data`` (trial files, FRF estimator) → ``fit``
(the NLP, identification, identifiability) → ``loop`` (residuals, discovery) →
``experiments`` (the Freiburg lab) → the application modules (``cli``, ``runs``,
``bench``, ``report``, ``plots``).

The names people script with are importable from here::

    from deccasadi import ParameterSet, Simulator, condition, IdentificationProblem, analyze, discover
"""
__version__ = "0.2.0"

from .model import effects as _effects  # registers the effect parameters  # noqa: F401

#: public name -> module that defines it (imported on first use, so ``import deccasadi`` stays cheap)
_API = {
    "Body": "model.body", "ParameterSet": "model.parameters", "REGISTRY": "model.parameters",
    "PRESETS": "model.parameters", "FITTED": "model.parameters", "glossary": "model.parameters",
    "ModelSpec": "model.dec", "build_model": "model.dec", "condition": "model.stimuli", "Stimulus": "model.stimuli",
    "EFFECTS": "model.effects", "LIBRARY": "model.effects", "AUGMENTATIONS": "model.effects",
    "Simulator": "sim.simulator", "simulate_trial": "sim.synthetic",
    "FitCondition": "data.condition", "read_trial": "data.io", "read_trials": "data.io", "write_trial": "data.io",
    "IdentificationProblem": "fit.identify", "IdentificationResult": "fit.identify",
    "MultipleShooting": "fit.transcription", "analyze": "fit.identifiability", "profile_intervals": "fit.profile",
    "discover": "loop.discover", "residual_analysis": "loop.residuals",
    "FreiburgProblem": "experiments.freiburg", "load_freiburg": "experiments.freiburg",
    "frf_study": "experiments.frf_fit", "person_fit": "experiments.frf_fit", "read_frf_file": "data.frf_files",
}
__all__ = sorted(_API) + ["__version__"]


def __getattr__(name):
    if name in _API:
        import importlib

        value = getattr(importlib.import_module(f".{_API[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'deccasadi' has no attribute {name!r}")


def __dir__():
    return __all__
