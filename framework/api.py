"""The Python workflow of flatres, named after the paper's objects; the command line is a thin layer over it.

::

    import flatres
    quad = flatres.system("quad2d", config="paper", overrides={"train.epochs": 5})
    data = quad.simulate(seed=0)                  # plant data (Section 5), or quad.load_data("run.csv")
    residual, report = quad.fit(data, seed=0)     # Δ̂_Θ, lower-triangular (Definition 1)
    flat_map = quad.compose(residual)             # (Φ̂, Ψ̂) of f̄ + Δ̂ (Theorem 3)
    [ol] = quad.open_loop(residual, reference="circle")            # Section 6.1
    run = quad.closed_loop(residual, reference="circle")           # Section 6.2, flatness controller
    results = quad.reproduce("open-loop", seeds=2, out="results/q")  # open_loop.json/.md/.png

Every result is the pydantic model (or dataclass) that the command line writes.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel

from .config import ExperimentConfig
from .errors import UsageError
from .plugins import SystemPlugin, get_system
from .resolve import _apply, apply_overrides, load_config_file, resolve_config, validate_params

__all__ = ["Experiment", "system", "experiment", "systems", "resolve_config", "load_config_file", "validate_params",
           "apply_overrides"]


class Experiment:
    """A system with one resolved configuration: the plugin, the nominal model ``f̄`` in pure-feedback form
    (Assumption 1) and everything the paper does with it.

    Build it with :func:`system`.  ``model`` is the :class:`~flatres.system.PureFeedbackSystem`,
    ``config`` the :class:`~flatres.config.ExperimentConfig`.
    """

    def __init__(self, plugin: SystemPlugin, config: ExperimentConfig):
        self.plugin = plugin
        self.config = config
        self.model = plugin.build(config)

    def __repr__(self) -> str:
        return f"Experiment({self.plugin.name!r}, config={self.config.name!r}, m={self.model.m}, r={self.model.r})"

    @property
    def name(self) -> str:
        """The system's registered name."""
        return self.plugin.name

    def with_overrides(self, overrides: Mapping[str, Any]) -> Experiment:
        """The same system with dotted overrides applied to its configuration."""
        return Experiment(self.plugin, validate_params(self.plugin, _apply(self.config, overrides)))

    # ------------------------------------------------------------------ the model and the truth
    @property
    def true_residual(self):
        """The true residual ``Δ`` (Definition 1) of the simulated plant, or ``None`` if the plugin has none."""
        from .admission import _true_residual_or_none

        return _true_residual_or_none(self.plugin, self.config)

    def true_plant(self):
        """The real system ``ẋ_p = f_p(x_p, u_p)`` that experiments simulate (a CasADi Function)."""
        return self.plugin.true_plant(self.config)

    def references(self) -> list:
        """The configuration's flat-output references ``y_ref(t)`` (Section 6)."""
        return self.plugin.references(self.config)

    def reference(self, name: str | None = None):
        """One reference by name (default: the first)."""
        refs = self.references()
        if name is None:
            return refs[0]
        for r in refs:
            if r.name == name:
                return r
        raise UsageError(f"{self.name} ({self.config.name}) has no reference {name!r}; it has "
                         f"{[r.name for r in refs]}")

    def structure(self):
        """The learned residual's lower-triangular structure (Definition 1) from the configuration."""
        return self.plugin.residual_structure(self.config)

    # ------------------------------------------------------------------ checks
    def check(self, n: int = 2000, seed: int = 0):
        """Assumptions 2 and 3 on the plugin's region (:func:`flatres.admission.admit_model`, refusing on failure)."""
        from .admission import admit_model

        return admit_model(self.plugin, self.config, n=n, seed=seed)

    def check_references(self, residual=None, model: str = "") -> list:
        """Reference admission (:func:`flatres.admission.check_reference`) of every reference for the flat map of
        ``f̄ + residual``; returns the reports (``report.ok``, ``report.message()``)."""
        from .admission import check_reference

        fm = self.compose(residual)
        return [check_reference(fm, ref, model=model or ("nominal" if residual is None else "given"))
                for ref in self.references()]

    # ------------------------------------------------------------------ data and learning (Section 5)
    def simulate(self, seed: int = 0):
        """Plant data by the configuration's sampling protocol (the paper's appendix) with ``seed``."""
        from .sampling import sample_data

        return sample_data(self.plugin, self.config, seed)

    def load_data(self, *paths: str | Path, **options):
        """Recorded plant data from ``.csv`` / ``.npz`` files (see :mod:`flatres.data`)."""
        from . import data as _data

        return _data.load_datasets([Path(p) for p in paths], self.model, **options)

    def fit(self, data, seed: int = 0, progress: bool | None = False):
        """Train ``Δ̂_Θ`` on ``data`` (Section 5, eq. ``loss-fn``); returns the residual and its report."""
        from .train import train_residual

        return train_residual(self.model, data, self.structure(), self.config.train, seed, progress=progress)

    # ------------------------------------------------------------------ flat maps and controllers
    def compose(self, residual=None):
        """The flat map ``(Φ̂, Ψ̂)`` of ``f̄ + residual`` and the forward map (Theorem 3); ``None``: nominal."""
        from .flatmap import compose

        return compose(self.model, self._residual(residual))

    def _residual(self, residual):
        if isinstance(residual, str):
            if residual == "nominal":
                return None
            if residual == "true":
                true = self.true_residual
                if true is None:
                    raise UsageError(f"{self.name} has no true residual (the plugin gives none)")
                return true
            from .checkpoints import check_compatible, load_checkpoint

            res, meta = load_checkpoint(residual)
            check_compatible(meta, self.plugin, self.config, f"checkpoint {residual}", self.model)
            return res
        return residual

    def flatness_controller(self, residual=None, **options):
        """The flatness controller of Section 6 (eq. ``flat-controller-gain``) with the configuration's gains."""
        from .control.flat import FlatnessController
        from .experiments.closed_loop import flat_design

        cl = self._closed_loop_config()
        return FlatnessController(self.model, self._residual(residual), flat_design(self.model, cl),
                                  options.pop("source", cl.flat_state), options.pop("backend", cl.backend),
                                  on_nonfinite=options.pop("on_nonfinite", cl.on_nonfinite), **options)

    def nmpc(self, residual=None, **options):
        """The NMPC baseline (Section 6.2) on ``f̄ + residual`` with the configuration's settings."""
        from .control.nmpc import NMPC

        cl = self._closed_loop_config()
        return NMPC(self.model, self._residual(residual), cl.nmpc, on_nonfinite=cl.on_nonfinite, **options)

    def _closed_loop_config(self):
        if self.config.closed_loop is None:
            raise UsageError(f"configuration {self.config.name} of {self.name} has no closed_loop settings")
        return self.config.closed_loop

    # ------------------------------------------------------------------ evaluations (Section 6)
    def open_loop(self, residual=None, reference: str | None = None, plant=None) -> list:
        """The open-loop protocol of Section 6.1 for the flat map of ``f̄ + residual`` on the true plant (or
        ``plant``), on one reference or all; returns :class:`~flatres.experiments.open_loop.OpenLoopResult` s."""
        from .experiments.open_loop import evaluate_open_loop

        fm = self.compose(residual)
        refs = [self.reference(reference)] if reference is not None else self.references()
        plant = plant if plant is not None else self.true_plant()
        return [evaluate_open_loop(self.model, fm, self.true_residual, ref, self.config.open_loop.dt, plant=plant)
                for ref in refs]

    def closed_loop(self, residual=None, reference: str | None = None, controller: str = "flat", seed: int = 0,
                    plant=None, sensor=None):
        """The closed loop of Section 6.2 on the true plant (or ``plant``) with the flatness controller
        (``controller="flat"``) or the NMPC (``"nmpc"``) on ``f̄ + residual``; returns a
        :class:`~flatres.experiments.closed_loop.ClosedLoopRun`."""
        from .experiments.closed_loop import run_flat, run_nmpc

        cl = self._closed_loop_config()
        res = self._residual(residual)
        ref = self.reference(reference)
        fm = self.compose(res)
        jet0 = ref.jet(0.0, self.model.r)[0]
        xp0, up0 = self.model.pf_to_plant()(*fm.flat(jet0))
        x0, u0 = np.asarray(xp0).ravel(), np.asarray(up0).ravel()
        plant = plant if plant is not None else self.true_plant()
        if controller == "flat":
            return run_flat(self.model, res, self.true_residual, ref, cl, x0, seed, plant=plant, sensor=sensor)[0]
        if controller == "nmpc":
            return run_nmpc(self.model, res, self.true_residual, ref, cl, x0, u0, seed, plant=plant, sensor=sensor)
        raise UsageError(f"controller must be 'flat' or 'nmpc', got {controller!r}")

    def reproduce(self, part: str, seeds: int, out: str | Path, *, nmpc_seeds: int | None = None, jobs: int = 1,
                  allow_infeasible: bool = False, progress: bool | None = None) -> BaseModel | list[BaseModel]:
        """The paper's experiment over seeds ``0 … seeds−1``, written into ``out`` as the command line does
        (``open_loop.*``, ``closed_loop.*``); returns the results object(s)."""
        from .admission import admit_experiment
        from .experiments.reproduce import run_open_loop

        if part not in ("open-loop", "closed-loop", "all"):
            raise UsageError(f"part must be open-loop, closed-loop or all, got {part!r}")
        out = Path(out)
        admit_experiment(self.plugin, self.config, allow_infeasible=allow_infeasible,
                         warn=lambda msg: print(f"flatres: {msg}", file=sys.stderr))
        results = []
        if part in ("open-loop", "all"):
            results.append(run_open_loop(self.name, self.config, seeds, out, jobs=jobs, progress=progress,
                                         admitted=True))
        if part in ("closed-loop", "all"):
            from .experiments.closed_loop import run_closed_loop

            results.append(run_closed_loop(self.name, self.config, seeds, seeds if nmpc_seeds is None else nmpc_seeds,
                                           out, jobs=jobs, progress=progress, admitted=True))
        return results[0] if len(results) == 1 else results


def system(name: str, config: str | None = None, overrides: Mapping[str, Any] | None = None, *,
           config_file: str | Path | None = None) -> Experiment:
    """A registered system with a resolved configuration (named, the default, or from a file, with dotted
    ``overrides``): the entry point of the Python workflow (module docstring)."""
    try:
        plugin = get_system(name)
    except KeyError as e:
        raise UsageError(e.args[0] if e.args else str(e)) from None
    return Experiment(plugin, resolve_config(plugin, config, config_file=config_file, overrides=overrides))


def systems() -> Sequence[str]:
    """The names of the registered systems."""
    from .plugins import registry

    return sorted(registry())


#: the same as :func:`system`, under a name that no module shadows
experiment = system
