"""Closed-loop tracking on the true plant (the paper's Section 6.2, Table 2, Figure 3).

The plant runs RK4 steps of the control period with a zero-order hold; the
controller sees the plant state plus measurement noise, its input gets actuation
noise and is clipped to the plant's limits.  The wall time of every control
update is measured with ``time.perf_counter_ns`` around the controller call only.
Error: ``e = (1/K) Σ_{k=1..K} ‖y(kτ) − y_ref(kτ)‖`` (angle entries of ``y`` modulo their period).
An update counts as saturated when the controller clipped its command or the plant clipped
the noisy input; a non-finite measurement, reference or input stops the run with
:class:`~flatres.errors.NonFiniteError` naming the step and time, unless the controller holds.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel

from .. import __version__
from ..acceptance import Acceptance, accept_model
from ..admission import admit_experiment
from ..angles import wrap
from ..config import ClosedLoopConfig, ExperimentConfig, named_protocol, protocol_differences
from ..control.flat import FlatnessController
from ..control.linear import ChainDesign
from ..control.nmpc import NMPC, with_model_substeps
from ..domain import aggregate, along_reference
from ..errors import DivergedError, NonFiniteError, UsageError
from ..flatmap import compose, is_lower_triangular
from ..integration import reference_substeps
from ..plant import describe_plant, is_external, plant_sizes
from ..plugins import (
    closed_loop_references,
    get_system,
    plant_cases,
    real_plant,
    true_residual_or_none,
    true_rows_absent,
)
from ..reference import Reference
from ..residual import LowerTriangularResidual
from ..simulate import rk4_step
from ..system import PureFeedbackSystem
from .executor import job_threads
from .reproduce import run_seed_jobs, trained_model, write_atomic
from .results import Measure

#: the closed-loop controllers: the flatness controller of the configured design (``closed_loop.design``) with the
#: nominal and the learned model; with the paper's design, the LQG design beside it (``flat-lqg``, learned model);
#: the linear MPC on the flat chain (``flat-mpc``, learned); the paper's NMPC, the strong NMPC and the strong
#: NMPC's problem with a fast solver (``nmpc-fast``), all on the learned model
CONTROLLERS = ("flat-nominal", "flat-learned", "flat-lqg", "flat-mpc", "flat-adaptive", "nmpc-paper", "nmpc",
               "nmpc-fast")
#: the same controllers with the true model (``true_model_rows``)
TRUE_CONTROLLERS = {"true:flat": "flat-true", "true:flat-lqg": "flat-lqg", "true:flat-mpc": "flat-mpc",
                    "true:nmpc-paper": "nmpc-paper", "true:nmpc": "nmpc", "true:nmpc-fast": "nmpc-fast"}


@dataclass
class ClosedLoopRun:
    """One closed-loop simulation: error, flat-output path, plant inputs applied, update times (ns), plant states."""

    error: float
    path: np.ndarray
    inputs: np.ndarray
    times_ns: np.ndarray
    saturations: int
    solver_failures: int | None = None
    backend: str = ""
    nonfinite_events: int = 0
    states: np.ndarray | None = None
    build_info: dict | None = None
    #: the time (s) at which the plant state became non-finite (``error`` is then NaN), or None
    diverged_at: float | None = None
    #: mean_k |y_j(kτ) − y_ref,j(kτ)| per flat output j (angles wrapped), the parts of ``error``; None if diverged
    error_by_output: np.ndarray | None = None
    #: for flat outputs of mixed units (a 3D quadrotor's ``(p, ψ)``): mean_k ‖y_U − y_ref,U‖ over the outputs of
    #: each unit U (the position error in m, the heading error in rad); None with one unit, or if diverged
    error_by_unit: dict[str, float] | None = None


def simulate_closed_loop(system: PureFeedbackSystem, true_residual: LowerTriangularResidual | None,
                         controller: Callable[[np.ndarray, object], np.ndarray], step_args: Sequence,
                         reference: Reference, dt: float, x0: np.ndarray, *, meas_noise_std=(),
                         input_noise_std=(), seed: int = 0, plant=None,
                         sensor: Callable[[int, np.ndarray], np.ndarray] | None = None,
                         substeps: int = 1, delay: float = 0.0) -> ClosedLoopRun:
    """Run ``controller(meas, step_args[k])`` at every ``t_k = k dt`` on the true plant (ZOH, RK4; Section 6.2).

    ``step_args[k]`` is what the controller needs besides the measurement at step ``k`` (the
    reference jet, or the reference window of an NMPC), prepared before the loop.  The true plant
    is ``plant`` (a CasADi Function, or an :class:`~flatres.plant.ExternalPlant` that steps itself) or, without it,
    the plant view of ``f̄ + true_residual``.
    ``sensor(k, meas)`` may replace the noisy measurement of step ``k`` (fault injection: dropouts,
    NaN samples).  The controller's ``last_clipped`` and ``nonfinite_events`` attributes, when it
    has them, enter the saturation count and the run's ``nonfinite_events``.  The plant is integrated
    with ``substeps`` RK4 steps per control period (a stiff plant: :func:`flatres.integration.choose_substeps`).
    ``delay`` (s, below ``dt``): the computation delay; the input of step ``k`` reaches the plant at
    ``t_k + delay`` and the previous one is held until then.
    """
    K = int(round(reference.duration / dt))
    if len(step_args) < K:
        raise ValueError(f"{len(step_args)} per-step controller arguments for {K} steps")
    f = plant if plant is not None else system.plant_dynamics(true_residual)
    from ..control.fast import BufferCall

    if not 0.0 <= delay < dt:
        raise ValueError(f"computation delay {delay:g} s: expected 0 ≤ delay < dt = {dt:g} s")
    def held(h: float, S: int):
        """The plant's step over ``h`` with the input held, as ``(x, u) ↦ [x⁺]``."""
        if is_external(f):
            return lambda x, u: [f.advance(x, u, h)]
        return BufferCall(rk4_step(f, h, S))

    if delay > 0:
        first = held(delay, max(1, int(np.ceil(substeps * delay / dt))))
        rest = held(dt - delay, max(1, int(np.ceil(substeps * (dt - delay) / dt))))

        def step(x, u, held=[None]):  # noqa: B006 (the input still held during the delay)
            x = first(x, held[0] if held[0] is not None else u)[0].copy()
            held[0] = u.copy()
            return rest(x, u)
    else:
        step = held(dt, substeps)
    n_x = plant_sizes(f)[0]
    lo, hi = system.plant_input_bounds
    rng = np.random.default_rng(seed)
    sx = np.asarray(meas_noise_std, float) if len(meas_noise_std) else np.zeros(n_x)
    su = np.asarray(input_noise_std, float) if len(input_noise_std) else np.zeros(lo.size)
    if sx.shape != (n_x,) or su.shape != lo.shape:
        raise ValueError(f"noise std shapes {sx.shape}/{su.shape}, expected ({n_x},)/({lo.size},)")
    X = np.empty((K + 1, n_x))
    U = np.empty((K, lo.size))
    T = np.empty(K, dtype=np.int64)
    X[0] = x0
    x = np.asarray(x0, float).copy()
    clock = time.perf_counter_ns
    sats = 0
    for k in range(K):
        meas = x + sx * rng.standard_normal(n_x)
        if sensor is not None:
            meas = np.asarray(sensor(k, meas), float)
        arg = step_args[k]
        t0 = clock()
        try:
            u = controller(meas, arg)
        except NonFiniteError as e:
            raise NonFiniteError(f"closed loop on {reference.name}, step {k} (t = {k * dt:.4f} s): {e}") from None
        T[k] = clock() - t0
        if not np.all(np.isfinite(u)):
            raise NonFiniteError(f"closed loop on {reference.name}, step {k} (t = {k * dt:.4f} s): the controller "
                                 f"returned a non-finite input {u}; it is never clipped to a limit")
        u_noisy = u + su * rng.standard_normal(lo.size)
        u = np.clip(u_noisy, lo, hi)
        sats += bool(getattr(controller, "last_clipped", False) or np.any(u != u_noisy))
        U[k] = u
        x = step(x, u)[0].copy()
        X[k + 1] = x
        if not np.all(np.isfinite(x)):
            # what was simulated up to the last finite state, for the experiment to report beside the others
            Yp = np.asarray(system.observe().map(k + 1)(X[: k + 1].T, U[: k + 1].T)).T[:, : system.m]
            part = ClosedLoopRun(float("nan"), Yp, U[: k + 1].copy(), T[: k + 1].copy(), sats,
                                 nonfinite_events=int(getattr(controller, "nonfinite_events", 0)),
                                 states=X[: k + 1].copy(), diverged_at=(k + 1) * dt)
            raise DivergedError(f"closed loop on {reference.name} diverged at step {k} (t = {(k + 1) * dt:.4f} s): "
                                "non-finite plant state", t=(k + 1) * dt, run=part)
    obs = system.observe().map(K + 1)
    Y = np.asarray(obs(X.T, np.vstack([U, U[-1:]]).T)).T[:, : system.m]
    Yref = reference.jet(dt * np.arange(K + 1), 0)
    periods = system.periods(list(system.substate_names[0]))
    dev = wrap(Y[1:] - Yref[1:], periods)
    err = float(np.mean(np.linalg.norm(dev, axis=1)))
    return ClosedLoopRun(err, Y, U, T, sats, nonfinite_events=int(getattr(controller, "nonfinite_events", 0)),
                         states=X, error_by_output=np.mean(np.abs(dev), axis=0),
                         error_by_unit=error_by_unit(system, dev))


def error_by_unit(system: PureFeedbackSystem, dev: np.ndarray) -> dict[str, float] | None:
    """``mean_k ‖dev_{k,U}‖`` over the flat outputs of each unit ``U`` (``dev``: the deviations ``y − y_ref`` per
    step, angles wrapped), when the flat outputs have more than one unit: e of Section 6.2 split into the parts
    that share a unit, each a norm in that unit (for a 3D quadrotor the position error in m, as the field reports
    it, beside the heading error in rad); ``None`` when every flat output has the same unit."""
    units = [system.units.get(n, "") for n in system.substate_names[0]]
    if len(set(units)) < 2:
        return None
    return {u: float(np.mean(np.linalg.norm(dev[:, [j for j, v in enumerate(units) if v == u]], axis=1)))
            for u in dict.fromkeys(units)}


def fault_sensor(system: PureFeedbackSystem, cl: ClosedLoopConfig):
    """The ``sensor(k, meas)`` hook of :func:`simulate_closed_loop` that injects ``cl.sensor_faults`` (or ``None``)."""
    if not cl.sensor_faults:
        return None
    names = system.plant_state_names
    faults: dict[int, list[tuple[int, float]]] = {}
    for f in cl.sensor_faults:
        if f.state not in names:
            raise ValueError(f"sensor fault on {f.state!r}: plant states of {system.name} are {names}")
        faults.setdefault(f.step, []).append((names.index(f.state), float(f.value)))

    def sensor(k, meas):
        for j, v in faults.get(k, ()):
            meas[j] = v
        return meas

    return sensor


def flat_design(system: PureFeedbackSystem, cl: ClosedLoopConfig, dt: float | None = None, *,
                kind: str | None = None, residual=None, references: Sequence = (), flat_map=None,
                warn=None) -> ChainDesign:
    """The chain design of a closed-loop configuration for eq. ``flat-controller-gain``: ``kind`` (default
    ``cl.design``) ``"paper"`` — the configured gains or poles and a Luenberger observer measuring what the plant
    gives — or ``"lqg"`` — :func:`flatres.control.design.lqg_design` for the model ``residual`` (its flat map
    ``flat_map`` when composed already) along ``references``.

    Refused up front (:class:`~flatres.errors.UsageError`) when the design is not well defined in float64 at the
    period: gains ``K`` with ``max |K| · ε ≥ 1`` (``ε`` the machine epsilon) feed back the rounding of the flat
    state's last bit as more than one unit of ``y^(r)`` — discrete poles given per step of another period do this
    at a period far shorter (the quadrotor's poles at ``dt = 1e-6`` s: gains of 4e16, and a NaN input)."""
    dt = dt if dt is not None else cl.dt
    kind = kind or cl.design
    if kind not in ("paper", "lqg"):
        raise ValueError(f"unknown flatness controller design {kind!r}; expected 'paper' or 'lqg'")
    if kind == "lqg":
        from ..control.design import lqg_design

        return lqg_design(system, cl, residual, references, flat_map=flat_map, dt=dt, warn=warn)
    d = ChainDesign.build(
        system.m, system.r, dt, gains=cl.gains, continuous_poles=cl.continuous_poles,
        discrete_poles=cl.controller_poles, n_measured=FlatnessController.measured_depth(system),
        observer_poles=cl.observer_poles if cl.flat_state == "observer" else None)
    big = float(np.max(np.abs(d.K))) if d.K.size else 0.0
    if not np.isfinite(d.K).all() or big * np.finfo(float).eps >= 1.0:
        if cl.controller_poles is not None:
            z = np.asarray(cl.controller_poles, float)
            rate = float(np.max(-np.log(np.clip(z, 1e-300, None)) / dt))
            why = (f"closed_loop.controller_poles {list(cl.controller_poles)} are discrete poles per step: at this "
                   f"period they ask for continuous rates up to {rate:.3g} 1/s; give poles for this dt, or "
                   "dt-independent closed_loop.continuous_poles or gains")
        else:
            why = "choose slower poles or smaller gains"
        raise UsageError(f"closed_loop.dt = {dt:g} s: the flatness controller's gains reach {big:.3g}, beyond 1/ε = "
                         f"{1 / np.finfo(float).eps:.3g} (float64 cannot represent the feedback); {why}")
    return d


def run_flat(system, residual, true_residual, reference, cl: ClosedLoopConfig, x0, seed: int,
             backend: str | None = None, plant=None, sensor=None, substeps: int = 1,
             flat_map=None, design: str | ChainDesign | None = None,
             mpc_horizon: int | None = None) -> tuple[ClosedLoopRun, str]:
    """The flatness controller of Section 6 with ``residual`` (None: nominal) on the true plant; ``flat_map``: the
    flat map of ``system`` and ``residual`` when it is already composed (Theorem 3; not composed again);
    ``design``: a :class:`ChainDesign`, or its kind (``"paper"``, ``"lqg"``; default ``cl.design``).  The run's
    ``build_info`` holds the design's choices (:func:`design_record`).  ``mpc_horizon``: ``flat-mpc`` (the LQG design's
    estimate and feed-forward, ``ν`` from the QP over the chain, :mod:`flatres.control.flat_mpc`) with this many
    steps; ``0`` derives it from the bandwidth (:func:`flat_mpc_horizon`)."""
    fm = flat_map if flat_map is not None else compose(system, residual)
    d = design if isinstance(design, ChainDesign) else flat_design(
        system, cl, kind=design, residual=residual, references=[reference], flat_map=fm)
    source = "observer" if d.kind == "lqg" else cl.flat_state
    N = None if mpc_horizon is None else (mpc_horizon or flat_mpc_horizon(d))
    if N and os.environ.get("FLATRES_NMPC_JIT", "1") == "0":
        backend = "buffer"  # as for the NMPC: FLATRES_NMPC_JIT=0 skips the C build of the QP's update (quick tests)
    ctrl = FlatnessController(system, residual, d, source, backend or cl.backend,
                              on_nonfinite=cl.on_nonfinite, flat_map=fm, mpc_horizon=N)
    K = int(round(reference.duration / cl.dt))
    t = cl.dt * np.arange(K) + ctrl.ref_offset
    if N:  # the reference jets of the N hold intervals ahead, one after the other
        tw = t[:, None] + cl.dt * np.arange(N)[None, :]
        jets = reference.jet(tw.ravel(), system.r).reshape(K, -1)
    else:
        jets = reference.jet(t, system.r)
    ctrl.reset(jets[0])
    run = simulate_closed_loop(system, true_residual, ctrl, jets, reference, cl.dt, x0,
                               meas_noise_std=cl.meas_noise_std, input_noise_std=cl.input_noise_std, seed=seed,
                               plant=plant, sensor=sensor or fault_sensor(system, cl), substeps=substeps,
                               delay=cl.delay)
    run.build_info = design_record(d)
    return run, ctrl.backend_used


def run_adaptive(system, controller, reference, cl, x0, seed: int, plant=None, substeps: int = 1, on_step=None):
    """The closed loop of Section 6.2 with an :class:`~flatres.adapt.AdaptiveFlatnessController` (reset on the
    reference first): the run of :func:`~flatres.experiments.closed_loop.simulate_closed_loop`, with the same noise
    and start as the other controllers.  ``on_step(controller)`` is called after every update (θ(t))."""
    K = int(round(reference.duration / cl.dt))
    jets = reference.jet(cl.dt * np.arange(K) + controller.ref_offset, system.r)
    controller.reset(jets[0])

    def step(meas, jet):
        u = controller(meas, jet)
        if on_step is not None:
            on_step(controller)
        return u

    run = simulate_closed_loop(system, None, step, jets, reference, cl.dt, x0, meas_noise_std=cl.meas_noise_std,
                               input_noise_std=cl.input_noise_std, seed=seed, plant=plant,
                               sensor=fault_sensor(system, cl), substeps=substeps, delay=cl.delay)
    run.backend = controller.backend_used
    return run


#: flat-mpc's horizon: this many time constants ``1/ω`` of the LQG design, within :data:`FLAT_MPC_STEPS` steps
FLAT_MPC_TIME_CONSTANTS = 3.0
FLAT_MPC_STEPS = (5, 30)


def flat_mpc_horizon(d: ChainDesign) -> int:
    """``flat-mpc``'s horizon in steps for the LQG design ``d``: :data:`FLAT_MPC_TIME_CONSTANTS` ``/ ω`` seconds."""
    omega = float((d.info or {}).get("bandwidth", 1.0 / d.dt))
    lo, hi = FLAT_MPC_STEPS
    return int(np.clip(np.ceil(FLAT_MPC_TIME_CONSTANTS / (omega * d.dt)), lo, hi))


def design_record(d: ChainDesign) -> dict:
    """What a flatness controller's design chose, for ``closed_loop.json``: its kind and, for the LQG design, the
    bandwidth, the predicted spreads and the closed-loop pole radii (:func:`flatres.control.design.lqg_design`)."""
    rec = {"design": d.kind, "gains": np.asarray(d.K).tolist()}
    if d.info:
        rec.update({k: v for k, v in d.info.items() if k != "scaled"})
    return rec


def run_baseline(system, make, reference, cl: ClosedLoopConfig, x0, seed: int, plant=None,
                 substeps: int = 1) -> ClosedLoopRun:
    """A plugin's own controller (:meth:`~flatres.plugins.SystemPlugin.baseline_controllers`, RotorPy's
    ``SE3Control`` for the 3D quadrotor) in the loop of Section 6.2, with the same plant, noise and start as
    flatres' controllers: ``make(system, reference, dt)`` returns ``(controller, step_args)``, the controller
    ``(measured x_p, step_args[k]) ↦ u_p``."""
    controller, step_args = make(system, reference, cl.dt)
    return simulate_closed_loop(system, None, controller, step_args, reference, cl.dt, x0,
                                meas_noise_std=cl.meas_noise_std, input_noise_std=cl.input_noise_std, seed=seed,
                                plant=plant, sensor=fault_sensor(system, cl), substeps=substeps)


def run_nmpc(system, residual, true_residual, reference, cl: ClosedLoopConfig, x0, u0, seed: int,
             plant=None, sensor=None, substeps: int = 1, flat_map=None) -> ClosedLoopRun:
    """The NMPC baseline of Section 6.2 with ``residual`` on the true plant; the run's ``build_info`` holds the
    solver's build time and choices (:attr:`flatres.control.nmpc.NMPC.build_info`).  ``flat_map``: the flat map
    of the references' model (``residual``, or the nominal one beyond Definition 1), already composed."""
    ctrl = NMPC(system, residual, cl.nmpc, on_nonfinite=cl.on_nonfinite, flat_map=flat_map)
    K = int(round(reference.duration / cl.dt))
    N = cl.nmpc.horizon
    # the reference over each horizon, sampled at the NMPC's prediction step, on the plant's angle branch
    t = np.arange(K)[:, None] * cl.dt + np.arange(N + 1)[None, :] * cl.nmpc.dt
    windows = ctrl.reference_windows(reference, t, start=x0)
    ctrl.reset(x0, u0, windows[0])
    try:
        run = simulate_closed_loop(system, true_residual, ctrl, windows, reference, cl.dt, x0,
                                   meas_noise_std=cl.meas_noise_std, input_noise_std=cl.input_noise_std, seed=seed,
                                   plant=plant, sensor=sensor or fault_sensor(system, cl), substeps=substeps)
    except DivergedError as e:  # the part simulated up to the divergence carries the solver's record too
        if e.run is not None:
            e.run.solver_failures, e.run.backend, e.run.build_info = ctrl.failures, ctrl.backend, dict(ctrl.build_info)
        raise
    run.solver_failures = ctrl.failures
    run.backend = ctrl.backend
    run.build_info = dict(ctrl.build_info)
    return run


class TimingStats(BaseModel):
    """Wall time per control update, seconds."""

    median: float
    p95: float
    mean: float
    std: float

    @staticmethod
    def of(ns: np.ndarray) -> "TimingStats":
        """Median, 95th percentile, mean and standard deviation of update times given in nanoseconds."""
        s = np.asarray(ns, float) * 1e-9
        return TimingStats(median=float(np.median(s)), p95=float(np.percentile(s, 95)), mean=float(s.mean()),
                           std=float(s.std()))


class ClosedLoopRow(BaseModel):
    """One (reference, controller) cell of Table 2."""

    reference: str
    controller: str
    error_mean: Measure
    error_std: Measure
    n_seeds: int
    errors: list[Measure]
    time_per_update_s: TimingStats
    saturations: int
    solver_failures: int | None = None
    backend: str = ""
    nonfinite_events: int = 0
    #: where the reference leaves the learned model's training data (rows with the learned model)
    ood_fraction: float | None = None
    ood_first_t: float | None = None
    ood_where: str | None = None
    #: NMPC: the solver's build time (s; the longest over the seeds' processes, a solver reused within a
    #: process costs nothing) and how it was built (Hessian, jit); a flatness controller: its design (kind, gains,
    #: and for the LQG design the bandwidth and the predicted spreads, :func:`design_record`), of the first seed
    build_time_s: float | None = None
    build: dict | None = None
    #: the seeds whose plant state became non-finite (their ``errors`` are null) and when, in seconds
    diverged: int = 0
    diverged_at_s: list[float] = []
    #: where the error is: mean_k |y_j − y_ref,j| per flat output j (the results' ``flat_output`` order), the mean
    #: over the seeds that did not diverge (None when all did)
    error_by_output: list[float] | None = None
    #: flat outputs of mixed units: the error over the outputs of each unit (``ClosedLoopRun.error_by_unit``), the
    #: mean over the seeds that did not diverge; None with one unit
    error_by_unit: dict[str, float] | None = None


class ClosedLoopResults(BaseModel):
    """Contents of ``closed_loop.json``; ``true_model_rows``: the same controllers with the true residual."""

    system: str
    part: Literal["closed-loop"] = "closed-loop"
    config: ExperimentConfig
    seeds: list[int]
    nmpc_seeds: list[int]
    flat_output: list[str]
    flat_output_units: list[str]
    rows: list[ClosedLoopRow]
    true_model_rows: list[ClosedLoopRow]
    command: str
    flatres_version: str = __version__
    #: settings in which this run differs from its named protocol (then no paper figures are printed)
    protocol_differences: list[str] = []
    #: the true plant's RK4 sub-steps per control period, and the learned models' acceptance (held-out data)
    plant_substeps: int = 1
    acceptance: list[Acceptance] = []
    #: the true plant: "casadi" (f̄ + Δ or the plugin's CasADi plant) or an external plant's description
    plant: str = "casadi"
    #: why there are no ``true_model_rows`` (empty when there are)
    true_rows_absent: str = ""
    #: the rows of the plugin's own controllers (:meth:`~flatres.plugins.SystemPlugin.baseline_controllers`)
    baseline_controllers: list[str] = []


def _seed_job(args):
    system_name, config_json, seed, run_nmpc_too, models_dir, threads = args
    import torch

    torch.set_num_threads(threads)
    config = ExperimentConfig.model_validate_json(config_json)
    plugin = get_system(system_name)
    system = plugin.build(config)
    base_plant = real_plant(plugin, config, "the closed-loop experiment")
    true = true_residual_or_none(plugin, config)  # without it, no rows with the true model
    cl = config.closed_loop
    res, _, _ = trained_model(system_name, config, seed, Path(models_dir) if models_dir else None)
    acc = accept_model(plugin, config, res, seed)
    S = closed_loop_substeps(plugin, config)
    # each model's flat map is composed once and passed on to every controller that uses it (Theorem 3)
    fm = compose(system, res)
    nominal = compose(system, None)
    true_fm = compose(system, true) if true is not None and is_lower_triangular(true) else None
    # every controller starts from the same plant state: the reference's state under the real system (the true
    # model's flat map), or the nominal one's when the true residual is unknown or not lower-triangular
    start_map = true_fm if true_fm is not None else nominal
    true_ref_map = true_fm if true_fm is not None else nominal  # the NMPC's references on the true model
    out = {}
    # each model's controllers are designed once, along all the references (the LQG design linearises along them)
    refs = closed_loop_references(plugin, config)  # started from rest when closed_loop.lead_in says so
    designs = {}

    def design_for(model, model_fm, kind=None):
        key = (id(model_fm), kind or cl.design)
        if key not in designs:
            designs[key] = flat_design(system, cl, kind=kind, residual=model, references=refs, flat_map=model_fm)
        return designs[key]

    def kept(run_fn, *a, **kw):
        """The run, or, when its plant diverged, what was simulated up to then (its row reports the divergence)."""
        try:
            return run_fn(*a, **kw)
        except DivergedError as e:
            if e.run is None:
                raise
            print(f"flatres: warning: seed {seed}: {e}", file=sys.stderr)
            return (e.run, "") if run_fn is run_flat else e.run

    baselines = plugin.baseline_controllers(config)
    for ref, plant in plant_cases(plugin, config, base_plant, seed, references=refs):
        xp0, up0 = system.pf_to_plant()(*start_map.flat(ref.jet(0.0, system.r)[0]))
        x0, u0 = np.asarray(xp0).ravel(), np.asarray(up0).ravel()
        cell = {}
        cell["flat-learned"], backend = kept(run_flat, system, res, true, ref, cl, x0, seed, plant=plant, substeps=S,
                                             flat_map=fm, design=design_for(res, fm))
        cell["flat-nominal"], _ = kept(run_flat, system, None, true, ref, cl, x0, seed, plant=plant, substeps=S,
                                       flat_map=nominal, design=design_for(None, nominal))
        if cl.design == "paper":  # the LQG design beside the paper's
            cell["flat-lqg"], _ = kept(run_flat, system, res, true, ref, cl, x0, seed, plant=plant, substeps=S,
                                       flat_map=fm, design=design_for(res, fm, "lqg"))
        if true_fm is not None and cl.design == "paper":
            cell["true:flat-lqg"], _ = kept(run_flat, system, true, true, ref, cl, x0, seed, plant=plant,
                                            substeps=S, flat_map=true_fm, design=design_for(true, true_fm, "lqg"))
        if run_nmpc_too and cl.flat_mpc:  # the linear MPC on the flat chain, beside the NMPCs
            cell["flat-mpc"], _ = kept(run_flat, system, res, true, ref, cl, x0, seed, plant=plant, substeps=S,
                                       flat_map=fm, design=design_for(res, fm, "lqg"), mpc_horizon=0)
            if true_fm is not None:
                cell["true:flat-mpc"], _ = kept(run_flat, system, true, true, ref, cl, x0, seed, plant=plant,
                                                substeps=S, flat_map=true_fm, design=design_for(true, true_fm, "lqg"),
                                                mpc_horizon=0)
        if config.adaptation is not None and config.adaptation.closed_loop_row:  # flatres.adapt, no drift
            from ..adapt import AdaptiveFlatnessController

            if "adaptive" not in designs:
                designs["adaptive"] = AdaptiveFlatnessController(
                    system, res, design_for(res, fm, "lqg"), config.adaptation.estimator, cl.meas_noise_std,
                    cl.backend, on_nonfinite=cl.on_nonfinite)
            cell["flat-adaptive"] = kept(run_adaptive, system, designs["adaptive"], ref, cl, x0, seed, plant=plant,
                                         substeps=S)
        if run_nmpc_too:
            def strong_for(model, model_fm, ref=ref):  # the strong NMPC, with the sub-steps its model needs
                if cl.nmpc_strong is None:
                    return None
                return cl.model_copy(update={"nmpc": with_model_substeps(system, cl.nmpc_strong, [ref], model,
                                                                         flat_map=model_fm)})

            def paper_for(model, model_fm, ref=ref):  # the configured NMPC; its RK4 sub-steps raised only where the
                # model it predicts with is too stiff for one RK4 step of nmpc.dt (the Panda's learned and true models)
                return cl.model_copy(update={"nmpc": with_model_substeps(system, cl.nmpc, [ref], model,
                                                                         flat_map=model_fm)})

            strong = strong_for(res, fm)
            cell["nmpc-paper"] = kept(run_nmpc, system, res, true, ref, paper_for(res, fm), x0, u0, seed,
                                      plant=plant, substeps=S, flat_map=fm)
            if strong is not None:
                cell["nmpc"] = kept(run_nmpc, system, res, true, ref, strong, x0, u0, seed, plant=plant, substeps=S,
                                    flat_map=fm)
                if cl.fast_nmpc:
                    cell["nmpc-fast"] = kept(run_nmpc, system, res, true, ref, fast_nmpc_config(strong), x0, u0,
                                             seed, plant=plant, substeps=S, flat_map=fm)
            if true is not None:
                cell["true:nmpc-paper"] = kept(run_nmpc, system, true, true, ref, paper_for(true, true_ref_map), x0,
                                               u0, seed, plant=plant, substeps=S, flat_map=true_ref_map)
                strong_true = strong_for(true, true_ref_map)
                if strong_true is not None:
                    cell["true:nmpc"] = kept(run_nmpc, system, true, true, ref, strong_true, x0, u0, seed,
                                             plant=plant, substeps=S, flat_map=true_ref_map)
                    if cl.fast_nmpc:
                        cell["true:nmpc-fast"] = kept(run_nmpc, system, true, true, ref, fast_nmpc_config(strong_true),
                                                      x0, u0, seed, plant=plant, substeps=S, flat_map=true_ref_map)
                if true_fm is not None:  # beyond Definition 1 the true model has no flatness controller
                    cell["true:flat"], _ = kept(run_flat, system, true, true, ref, cl, x0, seed, plant=plant,
                                                substeps=S, flat_map=true_fm, design=design_for(true, true_fm))
        for name, make in baselines.items():  # the plugin's own controllers, on the same plant, noise and start
            cell[name] = kept(run_baseline, system, make, ref, cl, x0, seed, plant=plant, substeps=S)
        out[ref.name] = {k: (v.error, v.path.tolist() if seed == 0 else None, v.times_ns.tolist(), v.saturations,
                             v.solver_failures, v.backend, v.nonfinite_events, v.build_info, v.diverged_at,
                             None if v.error_by_output is None else np.asarray(v.error_by_output).tolist(),
                             v.error_by_unit)
                         for k, v in cell.items()}
        out[ref.name]["backend"] = backend
        out[ref.name]["ood"] = along_reference(res, fm, ref, cl.dt)
    return seed, out, acc


#: the fast NMPC's solver (row ``nmpc-fast``): Fatrop, the structure-exploiting interior-point OCP solver, on the
#: strong NMPC's problem (its accuracy is IPOPT's; the real-time iteration ``sqp-rti`` is faster on quad2d but
#: failed on most updates of a third-party flexible joint whose torques are in mN m, so it is a benchmark row,
#: ``benchmarks/controller_latency.py``, not the default).  A strong NMPC without the exact Hessian (Fatrop needs
#: it) takes the real-time iteration with its Hessian (Gauss-Newton for a limited-memory one).
FAST_NMPC_SOLVER = "fatrop"


def fast_nmpc_config(cl: ClosedLoopConfig) -> ClosedLoopConfig:
    """The closed-loop configuration whose NMPC is ``cl.nmpc`` (the strong one) with :data:`FAST_NMPC_SOLVER`: the
    same problem, the fastest robust solver a careful user would build (row ``nmpc-fast``)."""
    if cl.nmpc.hessian == "exact":
        upd = {"solver": FAST_NMPC_SOLVER}
    else:  # one SQP step per update: no L-BFGS history
        upd = {"solver": "sqp-rti", "hessian": "gauss-newton"}
    return cl.model_copy(update={"nmpc": cl.nmpc.model_copy(update=upd)})


def with_strong_nmpc(system, config: ExperimentConfig, references) -> ExperimentConfig:
    """The configuration with ``closed_loop.nmpc_strong`` filled by :func:`flatres.control.nmpc.strong_config` when
    it is not set (derived once per experiment, from the nominal model: the same for every seed and model)."""
    from ..control.nmpc import strong_config

    cl = config.closed_loop
    if cl is None or cl.nmpc_strong is not None:
        return config
    strong = strong_config(system, cl, references)
    return config.model_copy(update={"closed_loop": cl.model_copy(update={"nmpc_strong": strong})})


def closed_loop_substeps(plugin, config, warn=None, references=None) -> int:
    """The true plant's RK4 sub-steps per control period (``ClosedLoopConfig.plant_substeps``): from its
    stiffness along the references (``references``: these instead, e.g. a plan's;
    :func:`flatres.integration.reference_substeps`)."""
    cl = config.closed_loop
    return reference_substeps(plugin, config, cl.dt, cl.plant_substeps,
                              what=f"{plugin.name} {config.name}: closed loop at dt = {cl.dt:g} s", warn=warn,
                              references=references)


def _row(ref: str, name: str, cells: list, backend: str, ood: list | None = None) -> ClosedLoopRow:
    e = np.array([c[0] for c in cells])
    ns = np.concatenate([np.asarray(c[2]) for c in cells])
    fails = [c[4] for c in cells]
    builds = [c[7] for c in cells if c[7]]
    gone = [float(c[8]) for c in cells if len(c) > 8 and c[8] is not None]
    fresh = [b for b in builds if not b.get("reused")] or builds
    parts = [c[9] for c in cells if len(c) > 9 and c[9] is not None]
    by_unit = [c[10] for c in cells if len(c) > 10 and c[10] is not None]
    return ClosedLoopRow(reference=ref, controller=name, error_mean=float(e.mean()),
                         error_std=float(e.std(ddof=1)) if e.size > 1 else 0.0, n_seeds=int(e.size),
                         errors=e.tolist(), time_per_update_s=TimingStats.of(ns),
                         saturations=int(sum(c[3] for c in cells)),
                         solver_failures=None if fails[0] is None else int(sum(fails)), backend=backend,
                         nonfinite_events=int(sum(c[6] for c in cells)),
                         build_time_s=max((b["build_time_s"] for b in fresh if "build_time_s" in b), default=None),
                         build=fresh[0] if fresh else None, diverged=len(gone), diverged_at_s=gone,
                         error_by_output=np.mean(parts, axis=0).tolist() if parts else None,
                         error_by_unit={u: float(np.mean([b[u] for b in by_unit])) for u in by_unit[0]}
                         if by_unit else None,
                         **aggregate(ood or []))


def run_closed_loop(system_name: str, config: ExperimentConfig, seeds: int, nmpc_seeds: int, out: Path,
                    jobs: int = 1, command: str = "", progress: bool | None = None, allow_infeasible: bool = False,
                    admitted: bool = False, threads: int | None = None, executor=None) -> ClosedLoopResults:
    """Closed-loop experiment over seeds ``0 … seeds−1`` (NMPC on the first ``nmpc_seeds``); writes
    ``closed_loop.json``, ``closed_loop.md`` and ``closed_loop.png`` into ``out``.  The model and the
    references are admitted first (:func:`flatres.admission.admit_experiment`) unless ``admitted``."""
    if config.closed_loop is None:
        raise ValueError(f"configuration {config.name} of {system_name} has no closed_loop settings")
    if seeds < 1:
        raise ValueError(f"--seeds must be at least 1, got {seeds}")
    if not 0 <= nmpc_seeds <= seeds:
        raise ValueError(f"--nmpc-seeds must be between 0 and --seeds = {seeds}, got {nmpc_seeds}")
    plugin = get_system(system_name)
    if not admitted:
        admit_experiment(plugin, config, allow_infeasible=allow_infeasible,
                         warn=lambda msg: print(msg, file=sys.stderr))
    system = plugin.build(config)
    if config.closed_loop.design == "paper":  # gains not defined at closed_loop.dt are refused before any training
        flat_design(system, config.closed_loop)
    refs = closed_loop_references(plugin, config)
    differences = protocol_differences(config, named_protocol(plugin, config.name))
    config = with_strong_nmpc(system, config, refs)
    models_dir = out / "models"
    jobs = max(1, min(jobs, seeds))
    threads = job_threads(threads)  # torch threads per job (--threads; default 1)
    args = [(system_name, config.model_dump_json(), s, s < nmpc_seeds, str(models_dir), threads)
            for s in range(seeds)]
    results = run_seed_jobs(_seed_job, args, jobs, f"{system_name} {config.name}: closed loop", progress,
                            executor=executor)
    rows, true_rows, paths = [], [], {}
    cases = [ref for ref, _ in plant_cases(plugin, config, real_plant(plugin, config, "the closed-loop experiment"),
                                           references=refs)]
    extra = list(plugin.baseline_controllers(config))
    for ref in cases:
        backend = results[0][1][ref.name]["backend"]
        for name in list(CONTROLLERS) + [b for b in extra if b not in CONTROLLERS]:
            cells = [r[1][ref.name][name] for r in results if name in r[1][ref.name]]
            if cells:
                learned = name != "flat-nominal"  # the rows that use the learned model
                ood = [r[1][ref.name].get("ood") for r in results if name in r[1][ref.name]] if learned else None
                rows.append(_row(ref.name, name, cells, cells[0][5] if name.startswith("nmpc") else backend, ood))
                if cells[0][1] is not None:
                    paths[(ref.name, name)] = np.asarray(cells[0][1])
        for name, ctrl_name in TRUE_CONTROLLERS.items():
            cells = [r[1][ref.name][name] for r in results if name in r[1][ref.name]]
            if cells:
                true_rows.append(_row(ref.name, ctrl_name, cells, cells[0][5] if "nmpc" in name else backend))
        K = int(round(ref.duration / config.closed_loop.dt))
        paths[(ref.name, "reference")] = ref.jet(config.closed_loop.dt * np.arange(K + 1), 0)
    res = ClosedLoopResults(
        system=system_name, config=config, seeds=list(range(seeds)), nmpc_seeds=list(range(nmpc_seeds)),
        flat_output=list(system.substate_names[0]),
        flat_output_units=[system.units.get(n, "") for n in system.substate_names[0]],
        rows=rows, true_model_rows=true_rows, command=command,
        protocol_differences=differences,
        plant_substeps=closed_loop_substeps(plugin, config), acceptance=[r[2] for r in results],
        plant=describe_plant(real_plant(plugin, config, "the closed-loop experiment")),
        true_rows_absent=true_rows_absent(plugin, config), baseline_controllers=extra)
    for a in res.acceptance:
        if not a.accepted:
            print(f"flatres: warning: {a.message}", file=sys.stderr)
    from .report import closed_loop_figure, closed_loop_markdown

    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "closed_loop.json", json.dumps(res.model_dump(mode="json"), indent=2))
    write_atomic(out / "closed_loop.md", closed_loop_markdown(res))
    closed_loop_figure(res, paths, out / "closed_loop.png")
    return res
