"""The Python workflow of flatres, named after the paper's objects; the command line is a thin layer over it.

```python
import flatres
quad = flatres.system("quad2d", "paper", overrides={"train.epochs": 5})
data = quad.simulate(seed=0)        # plant data (Section 5); or quad.load_data(path)
residual, report = quad.fit(data, seed=0)  # Δ̂_Θ, lower-triangular (Definition 1)
flat_map = quad.compose(residual)        # (Φ̂, Ψ̂) of f̄ + Δ̂ (Theorem 3)
[ol] = quad.open_loop(residual, reference="circle")   # Section 6.1
run = quad.closed_loop(residual, reference="circle")  # Section 6.2, flatness control
results = quad.reproduce("open-loop", seeds=2, out="results/q")  # open_loop.*
```

Every result is the pydantic model (or dataclass) that the command line writes.

**Threads.** Training runs with one torch thread per job, as the command line does
(:data:`flatres.experiments.executor.DEFAULT_THREADS`; on a shared two-core machine many threads made a
training about 20 times slower): :meth:`Experiment.fit` and :meth:`Experiment.reproduce` take ``threads=``
(default 1) and restore the caller's ``torch.get_num_threads()`` afterwards.

Every argument is checked before any work: a wrong type or a value of another system or configuration is
refused with a one-line :class:`~flatres.errors.UsageError` that names the argument and what was expected.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel

from .config import ExperimentConfig
from .errors import UsageError
from .plugins import SystemPlugin, get_system
from .resolve import _apply, apply_overrides, load_config_file, resolve_config, validate_params

__all__ = ["Experiment", "system", "experiment", "systems", "resolve_config", "load_config_file", "validate_params",
           "apply_overrides", "torch_threads"]


def _short(value: Any, width: int = 60) -> str:
    """``repr(value)`` cut to ``width`` characters, for a one-line message."""
    text = repr(value).replace("\n", " ")
    return text if len(text) <= width else text[: width - 1] + "…"


def _check_overrides(overrides: Any, where: str) -> None:
    """Refuse ``overrides`` that are not a mapping of dotted keys (a ``"KEY=VALUE"`` string, a list, …)."""
    if overrides is None or isinstance(overrides, Mapping):
        bad = [k for k in (overrides or {}) if not isinstance(k, str)]
        if bad:
            raise UsageError(f"{where}: overrides keys must be dotted strings such as 'train.epochs', got "
                             f"{_short(bad[0])}")
        return
    hint = ""
    if isinstance(overrides, str) and "=" in overrides:
        key, _, value = overrides.partition("=")
        hint = f" (for {overrides!r}: overrides={{{key.strip()!r}: {value.strip()}}})"
    raise UsageError(f"{where}: overrides must be a mapping of dotted keys to values, e.g. "
                     f"{{'train.epochs': 5}}, got {type(overrides).__name__} {_short(overrides)}{hint}")


@contextmanager
def torch_threads(threads: int | None = None) -> Iterator[int]:
    """Run a block with ``threads`` torch threads (default :data:`~flatres.experiments.executor.DEFAULT_THREADS`,
    one per job, the command line's default for training the residual of Section 5), restoring the caller's
    ``torch.get_num_threads()`` afterwards.

    Parameters
    ----------
    threads
        Torch threads inside the block, a whole number >= 1, or ``None`` for the default (1).

    Yields
    ------
    int
        The number of threads in effect inside the block.

    Raises
    ------
    UsageError
        ``threads`` is not a whole number >= 1 or ``None``.
    """
    import torch

    from .experiments.executor import DEFAULT_THREADS

    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, (int, np.integer))
                                or threads < 1):
        raise UsageError(f"threads must be a whole number >= 1 or None (the default, {DEFAULT_THREADS}), "
                         f"got {_short(threads)}")
    n = DEFAULT_THREADS if threads is None else int(threads)
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield n
    finally:
        torch.set_num_threads(before)


class Experiment:
    """A system with one resolved configuration: the plugin, the nominal model ``f̄`` in pure-feedback form
    (Assumption 1) and everything the paper does with it.

    Build it with :func:`system`.

    Attributes
    ----------
    plugin : SystemPlugin
        The registered plugin.
    config : ExperimentConfig
        The resolved configuration (:class:`~flatres.config.ExperimentConfig`).
    model : PureFeedbackSystem
        The nominal model (:class:`~flatres.system.PureFeedbackSystem`).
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
        """The same system with dotted overrides applied to its configuration (the settings of Sections 5 and 6).

        Parameters
        ----------
        overrides
            Dotted keys and values, e.g. ``{"train.epochs": 5, "references.1.period": 10}``.

        Returns
        -------
        Experiment
            A new experiment; this one is unchanged.

        Raises
        ------
        UsageError
            ``overrides`` is not a mapping, or a key or value is refused by the configuration.
        """
        _check_overrides(overrides, "with_overrides")
        return Experiment(self.plugin, validate_params(self.plugin, _apply(self.config, overrides)))

    # ------------------------------------------------------------------ the model and the truth
    @property
    def true_residual(self):
        """The true residual ``Δ`` (Definition 1) of the simulated plant, or ``None`` if the plugin has none."""
        from .admission import _true_residual_or_none

        return _true_residual_or_none(self.plugin, self.config)

    def true_plant(self):
        """The real system ``ẋ_p = f_p(x_p, u_p)`` that experiments simulate (Section 6), a CasADi Function."""
        return self.plugin.true_plant(self.config)

    def references(self) -> list:
        """The configuration's flat-output references ``y_ref(t)`` (Section 6)."""
        return self.plugin.references(self.config)

    def reference(self, name: str | None = None):
        """One flat-output reference ``y_ref(t)`` of Section 6 by name.

        Parameters
        ----------
        name
            The reference's name (default: the configuration's first).

        Returns
        -------
        Reference
            The :class:`~flatres.reference.Reference`.

        Raises
        ------
        UsageError
            The configuration has no reference of that name.
        """
        refs = self.references()
        if name is None:
            return refs[0]
        if not isinstance(name, str):
            raise UsageError(f"reference must be a reference's name (one of {[r.name for r in refs]}) or None, got "
                             f"{type(name).__name__} {_short(name)}")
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
        """Assumptions 2 and 3 on the plugin's region (:func:`flatres.admission.admit_model`).

        Parameters
        ----------
        n
            Points sampled in the region.
        seed
            Seed of the sample.

        Returns
        -------
        ModelReport
            The report of the check.

        Raises
        ------
        AdmissionError
            The model fails Assumption 2 or 3 on its region.
        """
        from .admission import admit_model

        return admit_model(self.plugin, self.config, n=n, seed=seed)

    def check_references(self, residual=None, model: str = "") -> list:
        """Reference admission (Assumption 2 along ``y_ref``, :func:`flatres.admission.check_reference`) of every
        reference for the flat map of ``f̄ + residual``.

        Parameters
        ----------
        residual
            As in :meth:`compose`.
        model
            The label of the model in the reports (default: ``"nominal"`` or ``"given"``).

        Returns
        -------
        list of ReferenceReport
            One per reference (``report.ok``, ``report.message()``); never raises for a failing reference.
        """
        from .admission import check_reference

        fm = self.compose(residual)
        return [check_reference(fm, ref, model=model or ("nominal" if residual is None else "given"))
                for ref in self.references()]

    # ------------------------------------------------------------------ data and learning (Section 5)
    def simulate(self, seed: int = 0):
        """Plant data by the configuration's sampling protocol (Section 5 and the paper's appendix).

        Parameters
        ----------
        seed
            Seed of the initial states and inputs.

        Returns
        -------
        Dataset
            The trajectories (:class:`~flatres.data.Dataset`).
        """
        from .sampling import sample_data

        return sample_data(self.plugin, self.config, seed)

    def load_data(self, *paths: str | Path, **options):
        """Recorded plant data for Section 5's training from ``.csv`` / ``.npz`` files (see :mod:`flatres.data`).

        Parameters
        ----------
        *paths
            One or more files; their trajectories are concatenated.
        **options
            Passed to :func:`flatres.data.load_datasets` (for example ``nonfinite=``).

        Returns
        -------
        Dataset
            The trajectories, checked against this system's plant columns.

        Raises
        ------
        UsageError
            A file is missing or malformed (the message names the file, row and column).
        """
        from . import data as _data

        if not paths:
            raise UsageError("load_data: give at least one .csv or .npz file")
        bad = [p for p in paths if not isinstance(p, (str, Path))]
        if bad:
            raise UsageError(f"load_data: paths must be file names (str or Path), got {type(bad[0]).__name__} "
                             f"{_short(bad[0])}")
        return _data.load_datasets([Path(p) for p in paths], self.model, **options)

    def _check_data(self, data, where: str = "fit") -> None:
        """Refuse what is not a :class:`~flatres.data.Dataset` of this system's plant (a path, data of another
        system) before the training starts."""
        from .data import Dataset

        if isinstance(data, (str, Path)):
            raise UsageError(f"{where}(data): got the path {str(data)!r}; {where} takes a Dataset: read the file "
                             f"with {self.name}.load_data({str(data)!r}) first")
        if not isinstance(data, Dataset):
            raise UsageError(f"{where}(data): expected a flatres Dataset (from simulate() or load_data()), got "
                             f"{type(data).__name__} {_short(data)}")
        s = self.model
        xs, us = list(s.plant_state_names), list(s.plant_input_names)
        tr = data.trajectories[0]
        n_x, n_u = tr.x.shape[1], tr.u.shape[1]
        got = f"{n_x} states{f' {data.state_names}' if data.state_names else ''} and {n_u} inputs" + \
              (f" {data.input_names}" if data.input_names else "")
        if (n_x, n_u) != (len(xs), len(us)) or (data.state_names is not None and list(data.state_names) != xs) \
                or (data.input_names is not None and list(data.input_names) != us):
            raise UsageError(f"{where}(data): the dataset has {got}; the plant of {self.name} has {len(xs)} states "
                             f"{xs} and {len(us)} inputs {us} (data of another system?)")

    def fit(self, data, seed: int = 0, progress: bool | None = False, threads: int | None = None):
        """Train ``Δ̂_Θ`` on ``data`` (Section 5, eq. ``loss-fn``) with the configuration's ``train`` settings.

        Parameters
        ----------
        data : Dataset
            Plant data from :meth:`simulate` or :meth:`load_data` (not a file name).
        seed
            Seed of the initialisation, the validation split and the batches.
        progress
            ``True``: a progress bar (or, without a terminal, a line at least every 10 s) on stderr; ``False``
            (the default): silent; ``None``: a bar when stderr is a terminal.
        threads
            Torch threads of the training (default ``None``: 1, as the command line; see the module
            docstring).  The caller's ``torch.get_num_threads()`` is restored afterwards.

        Returns
        -------
        tuple of (NeuralResidual, TrainReport)
            The learned residual (lower-triangular, Definition 1) and its training report.

        Raises
        ------
        UsageError
            ``data`` is not a Dataset, or its states and inputs are not this system's plant's, or ``threads``
            is not a whole number >= 1.
        """
        from .train import train_residual

        self._check_data(data)
        with torch_threads(threads):
            res, report = train_residual(self.model, data, self.structure(), self.config.train, seed,
                                         progress=progress)
        # where it belongs: compose() and the controllers refuse it for another system, configuration or parameters
        res.trained_for = {"system": self.name, "config": self.config.name, "params": dict(self.config.params)}
        return res, report

    # ------------------------------------------------------------------ flat maps and controllers
    def compose(self, residual=None):
        """The flat map ``(Φ̂, Ψ̂)`` of ``f̄ + residual`` and the forward map (Theorem 3).

        Parameters
        ----------
        residual
            ``None`` or ``"nominal"``: the nominal map of Theorem 1; ``"true"``: the plugin's true residual; a
            checkpoint's path; or a residual object.  A trained one (from :meth:`fit` or
            :func:`flatres.checkpoints.load_checkpoint`) must have this configuration's residual structure, and
            one from :meth:`fit` this system, configuration and parameters.

        Returns
        -------
        FlatMap
            The :class:`~flatres.flatmap.FlatMap`.

        Raises
        ------
        UsageError
            ``residual`` is of another type, or of another system, configuration or parameters (its ``m``,
            ``r``, block structure, angle features or the record of :meth:`fit` differ).
        NotFlatError
            The residual is not lower-triangular (Definition 1).
        """
        from .flatmap import compose

        return compose(self.model, self._residual(residual))

    def _residual(self, residual):
        if isinstance(residual, Path):
            residual = str(residual)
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
            return self._checked_residual(res)
        return self._checked_residual(residual)

    def _checked_residual(self, residual):
        """``residual`` when it is ``None`` or a residual of this system and configuration (module docstring)."""
        from .flatmap import FlatMap
        from .residual import LowerTriangularResidual, NeuralResidual, periodic_inputs

        if residual is None:
            return None
        expected = ("None, 'nominal', 'true', a checkpoint's path or a residual from fit() or load_checkpoint()")
        if isinstance(residual, FlatMap):
            raise UsageError(f"residual: expected {expected}, got a FlatMap (pass flat_map=… where a function takes "
                             "one, or its .residual)")
        if not isinstance(residual, LowerTriangularResidual):
            raise UsageError(f"residual: expected {expected}, got {type(residual).__name__} {_short(residual)}")
        s = self.model
        if residual.m != s.m or residual.structure.r != s.r:
            raise UsageError(f"residual: a model with m={residual.m}, r={residual.structure.r}; {self.name} has "
                             f"m={s.m}, r={s.r} (a residual of another system)")
        origin = getattr(residual, "trained_for", None)
        if origin is not None:
            if origin.get("system") != self.name:
                raise UsageError(f"residual: trained for system {origin.get('system')!r}, not {self.name!r}")
            if origin.get("config") != self.config.name:
                raise UsageError(f"residual: trained with configuration {origin.get('config')!r} of {self.name}, not "
                                 f"{self.config.name!r} (its nominal model and residual structure belong to that one; "
                                 f"use flatres.system({self.name!r}, config={origin.get('config')!r}))")
            theirs, ours = origin.get("params", {}), dict(self.config.params)
            from .plugins import evaluation_params

            skip = evaluation_params(self.plugin)
            diff = sorted(k for k in set(theirs) | set(ours) if k not in skip and theirs.get(k) != ours.get(k))
            if diff:
                k = diff[0]
                raise UsageError(f"residual: trained for params.{k} = {theirs.get(k)!r}, this experiment has "
                                 f"params.{k} = {ours.get(k)!r} (a residual belongs to the nominal model it was "
                                 f"trained beside; {len(diff)} parameter(s) differ)")
        if isinstance(residual, NeuralResidual) and getattr(residual, "domain", None) is not None:
            # a trained residual (from fit() or a checkpoint): it must have this configuration's structure
            want = self.structure()
            have = {i: list(d) for i, d in sorted(residual.structure.blocks.items())}
            if residual.structure != want:
                raise UsageError(
                    f"residual: learned blocks {have} differ from configuration {self.config.name}'s residual "
                    f"structure {dict(sorted(self.config.residual.items()))} (a model of another configuration or "
                    "system; train it with this configuration, or choose the configuration it was trained with)")
            if residual.periodic != periodic_inputs(s, want):
                raise UsageError(
                    f"residual: its angle features {residual.periodic} differ from those {self.name} declares "
                    f"({periodic_inputs(s, want)}, from PureFeedbackSystem.periodic): a model of another system")
        return residual

    def _flat_map(self, residual, flat_map):
        """The resolved residual and the flat map: ``flat_map`` when given (checked against ``residual``), else
        composed once."""
        from .flatmap import FlatMap

        if flat_map is None:
            res = self._residual(residual)
            return res, self.compose(res)
        if not isinstance(flat_map, FlatMap):
            raise UsageError(f"flat_map: expected a FlatMap from compose(), got {type(flat_map).__name__} "
                             f"{_short(flat_map)}")
        if flat_map.system is not self.model:
            raise UsageError(f"flat_map: composed for another model ({flat_map.system.name}); use "
                             f"{self.name}.compose(…) of this experiment")
        if residual is None:
            return flat_map.residual, flat_map
        res = self._residual(residual)
        if res is not flat_map.residual:
            raise UsageError("flat_map: composed with another residual than the one given; pass the residual the "
                             "flat map was composed with, or only flat_map=")
        return res, flat_map

    def flatness_controller(self, residual=None, *, source: str | None = None, backend: str | None = None,
                            on_nonfinite: str | None = None, design=None, flat_map=None):
        """The flatness controller of Section 6 (eq. ``flat-controller-gain``) with the configuration's gains.

        Parameters
        ----------
        residual
            The model, as in :meth:`compose` (default: nominal, or the residual of ``flat_map``).
        source : {"observer", "forward-map"}, optional
            Where the flat state comes from (default: ``closed_loop.flat_state``).
        backend : {"c", "buffer", "function"}, optional
            Generated C, the interpreted buffer API or a normal CasADi call (default: ``closed_loop.backend``).
        on_nonfinite : {"raise", "hold"}, optional
            A non-finite measurement, reference or input raises, or holds the last finite input (default:
            ``closed_loop.on_nonfinite``).
        design : ChainDesign, optional
            The gains and observer (default: from ``closed_loop``'s gains or poles, for its ``dt``).
        flat_map : FlatMap, optional
            A flat map from :meth:`compose` of the same residual, used instead of composing it again.

        Returns
        -------
        FlatnessController
            Call ``reset(jet_ref(0))`` first, then ``ctrl(measured plant state, jet_ref(t_k))`` every period.

        Raises
        ------
        UsageError
            The configuration has no ``closed_loop`` settings, or ``residual`` / ``flat_map`` do not belong to
            this experiment.
        """
        from .control.flat import FlatnessController
        from .experiments.closed_loop import flat_design

        cl = self._closed_loop_config()
        res, fm = self._flat_map(residual, flat_map)
        if design is None:
            design = flat_design(self.model, cl, residual=res,
                                 references=[r.from_rest(cl.lead_in) for r in self.references()], flat_map=fm)
        return FlatnessController(self.model, res, design,
                                  source or ("observer" if design.kind == "lqg" else cl.flat_state),
                                  backend or cl.backend,
                                  on_nonfinite=on_nonfinite or cl.on_nonfinite, flat_map=fm)

    def nmpc(self, residual=None, *, config=None, jit: bool | None = None, on_nonfinite: str | None = None,
             flat_map=None):
        """The NMPC baseline of Section 6.2 on ``f̄ + residual`` with the configuration's settings.

        Parameters
        ----------
        residual
            The model it predicts with, as in :meth:`compose` (default: nominal).
        config : NMPCConfig, optional
            The solver's settings (default: ``closed_loop.nmpc``, the paper's NMPC).
        jit : bool, optional
            Compile the stage Function to C (default: ``config.jit``; ``FLATRES_NMPC_JIT=0`` turns it off).
        on_nonfinite : {"raise", "hold"}, optional
            A non-finite measurement raises, or applies the previous plan (default: ``closed_loop.on_nonfinite``).
        flat_map : FlatMap, optional
            A flat map from :meth:`compose` of the same residual, for the references (not composed again).

        Returns
        -------
        NMPC
            Call ``reset(x0, u0, window)`` first, then ``nmpc(measured plant state, reference window)``.

        Raises
        ------
        UsageError
            The configuration has no ``closed_loop`` settings, or ``residual`` / ``flat_map`` do not belong to
            this experiment.
        """
        from .control.nmpc import NMPC

        cl = self._closed_loop_config()
        res = self._residual(residual) if flat_map is None else self._flat_map(residual, flat_map)[0]
        return NMPC(self.model, res, config if config is not None else cl.nmpc, jit=jit,
                    on_nonfinite=on_nonfinite or cl.on_nonfinite, flat_map=flat_map)

    def _closed_loop_config(self):
        if self.config.closed_loop is None:
            raise UsageError(f"configuration {self.config.name} of {self.name} has no closed_loop settings")
        return self.config.closed_loop

    # ------------------------------------------------------------------ evaluations (Section 6)
    def open_loop(self, residual=None, reference: str | None = None, plant=None) -> list:
        """The open-loop protocol of Section 6.1: the feed-forward ``Ψ̂(jet_ref)`` of ``f̄ + residual`` on the true
        plant.

        Parameters
        ----------
        residual
            The model, as in :meth:`compose` (default: nominal).
        reference
            One reference's name (default: every reference of the configuration).
        plant
            The plant to run on, a CasADi Function ``(x_p, u_p) ↦ ẋ_p`` or an :class:`~flatres.plant.ExternalPlant`
            (default: :meth:`true_plant`).

        Returns
        -------
        list of OpenLoopResult
            One :class:`~flatres.experiments.open_loop.OpenLoopResult` per reference.

        Raises
        ------
        UsageError
            A bad ``residual`` or an unknown ``reference``.
        """
        from .experiments.open_loop import evaluate_open_loop

        fm = self.compose(residual)
        refs = [self.reference(reference)] if reference is not None else self.references()
        plant = plant if plant is not None else self.true_plant()
        return [evaluate_open_loop(self.model, fm, self.true_residual, ref, self.config.open_loop.dt, plant=plant)
                for ref in refs]

    def closed_loop(self, residual=None, reference: str | None = None, controller: str = "flat", seed: int = 0,
                    plant=None, sensor=None):
        """The closed loop of Section 6.2 on the true plant with the flatness controller or the NMPC on
        ``f̄ + residual``, started on the reference; the flat map is composed once and shared.

        Parameters
        ----------
        residual
            The controller's model, as in :meth:`compose` (default: nominal).
        reference
            The reference's name (default: the configuration's first).
        controller : {"flat", "nmpc"}
            The flatness controller (eq. ``flat-controller-gain``) or the paper's NMPC.
        seed
            Seed of the measurement and actuation noise.
        plant
            The plant to run on (default: :meth:`true_plant`).
        sensor
            ``sensor(k, meas) -> meas``: replaces the measurement of step ``k`` (fault injection).

        Returns
        -------
        ClosedLoopRun
            Error, flat-output path, inputs, update times (:class:`~flatres.experiments.closed_loop.ClosedLoopRun`).

        Raises
        ------
        UsageError
            No ``closed_loop`` settings, a bad ``residual``, ``reference`` or ``controller``.
        NonFiniteError
            A non-finite value reached the controller (with ``on_nonfinite = "raise"``) or the plant diverged.
        """
        from .experiments.closed_loop import run_flat, run_nmpc
        from .integration import choose_substeps

        if controller not in ("flat", "nmpc"):
            raise UsageError(f"controller must be 'flat' or 'nmpc', got {_short(controller)}")
        cl = self._closed_loop_config()
        res = self._residual(residual)
        ref = self.reference(reference).from_rest(cl.lead_in)  # closed_loop.lead_in: started from rest
        fm = self.compose(res)
        jet0 = ref.jet(0.0, self.model.r)[0]
        xp0, up0 = self.model.pf_to_plant()(*fm.flat(jet0))
        x0, u0 = np.asarray(xp0).ravel(), np.asarray(up0).ravel()
        plant = plant if plant is not None else self.true_plant()
        # the true plant's RK4 sub-steps from its stiffness along the reference (the points of this flat map, which
        # is composed already), as the closed-loop part takes them
        t = np.linspace(0.0, ref.duration, 401)
        xs, us = fm.along(ref, t)
        xp, up = self.model.pf_to_plant().map(t.size)(xs.T, us.T)
        S = choose_substeps(plant, cl.dt, np.asarray(xp).T, np.asarray(up).T, cl.plant_substeps,
                            what=f"{self.name}: closed loop at dt = {cl.dt:g} s",
                            state_names=self.model.plant_state_names)
        if controller == "flat":
            return run_flat(self.model, res, self.true_residual, ref, cl, x0, seed, plant=plant, sensor=sensor,
                            flat_map=fm, substeps=S)[0]
        return run_nmpc(self.model, res, self.true_residual, ref, cl, x0, u0, seed, plant=plant, sensor=sensor,
                        flat_map=fm, substeps=S)

    def reproduce(self, part: str, seeds: int, out: str | Path, *, nmpc_seeds: int | None = None, jobs: int = 1,
                  allow_infeasible: bool = False, progress: bool | None = None,
                  threads: int | None = None) -> BaseModel | list[BaseModel]:
        """The paper's experiments of Section 6 (Tables 1 and 2) over seeds ``0 … seeds−1``, written into ``out``
        as ``flatres reproduce`` does (``open_loop.*``, ``closed_loop.*``).

        Parameters
        ----------
        part : {"open-loop", "closed-loop", "all"}
            Section 6.1 (Table 1), Section 6.2 (Table 2) or both.
        seeds
            Number of seeds (one trained model each), at least 1.
        out
            Output folder (created; its ``models/`` keeps the trained checkpoints for reuse).
        nmpc_seeds
            Seeds on which the NMPC rows run too, ``0 … seeds`` (default: all ``seeds``).
        jobs
            Seeds run at once, in spawned processes when above 1 (default 1: in this process).
        allow_infeasible
            Run references that fail their admission (Assumption 2, input bounds), with a warning, instead of
            refusing them.
        progress
            A progress bar or line on stderr (``None``: when stderr is a terminal).
        threads
            Torch threads of each job (default ``None``: 1, as the command line); the caller's setting is
            restored afterwards.

        Returns
        -------
        OpenLoopResults or ClosedLoopResults or list
            The results object of the part, or both for ``"all"`` (open loop first).

        Raises
        ------
        UsageError
            A bad ``part``, count or folder, or a configuration without ``closed_loop`` settings.
        AdmissionError
            The model or a reference fails its check (and ``allow_infeasible`` is not set).
        """
        from .admission import admit_experiment
        from .experiments.reproduce import run_open_loop

        if part not in ("open-loop", "closed-loop", "all"):
            raise UsageError(f"part must be 'open-loop', 'closed-loop' or 'all', got {_short(part)}")
        for what, v, low in (("seeds", seeds, 1), ("jobs", jobs, 1), ("nmpc_seeds", nmpc_seeds, 0)):
            if what == "nmpc_seeds" and v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise UsageError(f"{what} must be a whole number >= {low}, got {_short(v)}")
        if nmpc_seeds is not None and nmpc_seeds > seeds:
            raise UsageError(f"nmpc_seeds must be between 0 and seeds = {seeds}, got {nmpc_seeds}")
        if not isinstance(out, (str, Path)):
            raise UsageError(f"out must be a folder name (str or Path), got {type(out).__name__} {_short(out)}")
        if part in ("closed-loop", "all"):
            self._closed_loop_config()
        out = Path(out)
        with torch_threads(threads) as n_threads:
            admit_experiment(self.plugin, self.config, allow_infeasible=allow_infeasible,
                             warn=lambda msg: print(f"flatres: {msg}", file=sys.stderr))
            results = []
            if part in ("open-loop", "all"):
                results.append(run_open_loop(self.name, self.config, seeds, out, jobs=jobs, progress=progress,
                                             admitted=True, threads=n_threads))
            if part in ("closed-loop", "all"):
                from .experiments.closed_loop import run_closed_loop

                results.append(run_closed_loop(self.name, self.config, seeds,
                                               seeds if nmpc_seeds is None else nmpc_seeds, out, jobs=jobs,
                                               progress=progress, admitted=True, threads=n_threads))
        return results[0] if len(results) == 1 else results


def system(name: str, config: str | None = None, overrides: Mapping[str, Any] | None = None, *,
           config_file: str | Path | None = None) -> Experiment:
    """A registered system with a resolved configuration (Section 6's protocol): the entry point of the Python
    workflow (module docstring).

    Parameters
    ----------
    name
        A registered system, as :func:`systems` lists them (``flatres list``).
    config
        A named configuration (default: the plugin's default).
    overrides
        Dotted keys and values applied to the configuration, e.g. ``{"train.epochs": 5}`` (as ``--set``).
    config_file
        A whole configuration from a TOML (or JSON) file, instead of ``config``.

    Returns
    -------
    Experiment
        The system with its resolved configuration.

    Raises
    ------
    UsageError
        An unknown system or configuration, ``overrides`` that are not a mapping, or a refused key or value.
    """
    if not isinstance(name, str):
        raise UsageError(f"system: name must be a registered system's name (one of {list(systems())}), got "
                         f"{type(name).__name__} {_short(name)}")
    if config is not None and not isinstance(config, str):
        raise UsageError(f"system: config must be a configuration's name or None, got {type(config).__name__} "
                         f"{_short(config)} (a file: config_file=…)")
    _check_overrides(overrides, "system")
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
