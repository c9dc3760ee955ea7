"""flatres: learning flatness-preserving residual dynamics for pure-feedback systems.

Implements Yang, Welde, Matni, "Learning Flatness-Preserving Residuals for Pure-Feedback Systems":
lower-triangular residuals (Definition 1), the augmented flat map (Theorem 3), the learning
procedure (Section 5) and the experiments (Section 6).

The public API is importable from here (loaded on first use, so ``import flatres`` stays fast)::

    import flatres
    quad = flatres.system("quad2d", config="paper", overrides={"train.epochs": 5})
    residual, report = quad.fit(quad.simulate(seed=0))
    [result] = quad.open_loop(residual, reference="circle")

See :mod:`flatres.api` for the workflow and the docs' API reference for every object.
"""

from __future__ import annotations

import importlib
import types

__version__ = "0.1.0"

#: public name -> module that defines it
_EXPORTS = {
    # the workflow
    "system": "api", "experiment": "api", "systems": "api", "Experiment": "api", "resolve_config": "api",
    # Assumption 1, the plant view, angles and singular sets
    "PureFeedbackSystem": "system", "PlantView": "system", "SingularSet": "system",
    # Definition 1
    "ResidualStructure": "residual", "AnalyticResidual": "residual", "NeuralResidual": "residual",
    "LowerTriangularResidual": "residual", "periodic_inputs": "residual",
    # Theorem 3
    "compose": "flatmap", "FlatMap": "flatmap",
    # Assumptions 2 and 3, admission
    "check_model": "regularity", "sample_region": "regularity",
    "check_reference": "admission", "admit_model": "admission", "admit_experiment": "admission",
    # references
    "Reference": "reference", "circle": "reference", "lemniscate": "reference", "polynomial": "reference",
    # data and learning (Section 5)
    "Dataset": "simulate", "sample_dataset": "simulate",
    "train_residual": "train", "load_checkpoint": "checkpoints", "save_checkpoint": "checkpoints",
    # control (Section 6)
    "FlatnessController": "control.flat", "NMPC": "control.nmpc", "ChainDesign": "control.linear",
    "evaluate_open_loop": "experiments.open_loop", "simulate_closed_loop": "experiments.closed_loop",
    "run_open_loop": "experiments.reproduce", "run_closed_loop": "experiments.closed_loop",
    # plugins and configuration
    "SystemPlugin": "plugins", "hookimpl": "plugins", "register": "plugins", "unregister": "plugins",
    "get_system": "plugins", "registry": "plugins",
    "ExperimentConfig": "config", "with_overrides": "config", "config_to_toml": "config",
    # errors
    "FlatresError": "errors", "UsageError": "errors", "AdmissionError": "errors", "NonFiniteError": "errors",
    "CheckpointError": "errors",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'flatres' has no attribute {name!r}")
    if name == "system":  # the module of Assumption 1, callable as the workflow (CallableSystemModule)
        value = importlib.import_module(".system", __name__)
    else:
        value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


class CallableSystemModule(types.ModuleType):
    """``flatres.system`` is the module of Assumption 1 (:mod:`flatres.system`) *and* the entry point of the Python
    workflow: ``flatres.system("quad2d", config="paper", overrides={...})`` is :func:`flatres.api.system`.  The
    package attribute ``system`` names the module once it is imported, so the module's class forwards calls; the
    workflow is loaded on the first call, as every export of the package is."""

    def __call__(self, *args, **kwargs):
        return importlib.import_module(".api", __name__).system(*args, **kwargs)


def __dir__():
    return __all__
