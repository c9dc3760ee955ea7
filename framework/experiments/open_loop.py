"""Open-loop evaluation of flat maps (the paper's Section 6.1, Table 1, Figure 2).

For a reference ``y_ref`` and a flat map ``(Φ̂, Ψ̂)`` under test: start the plant at
``Φ̂(jet(0))``, apply ``Ψ̂(y_ref … y_ref^(r))`` evaluated at the RK4 stage times
(mapped to the plant's inputs by its plant view, clipped to its limits), roll
out the true dynamics with step ``τ`` and report
``e = (1/K) Σ_{k=1..K} ‖y(kτ) − y_ref(kτ)‖``, ``K = T/τ`` (angle entries of ``y`` modulo their period).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..angles import wrap
from ..flatmap import FlatMap
from ..reference import Reference
from ..residual import LowerTriangularResidual
from ..simulate import rollout_staged
from ..system import PureFeedbackSystem


@dataclass
class OpenLoopResult:
    """Error ``e`` (flat-output units), the path ``y(kτ)``, the reference, and how many inputs were clipped;
    ``step_errors[k-1] = ‖y(kτ) − y_ref(kτ)‖`` and ``dt = τ``, so that :meth:`error_at` gives ``e`` over any
    shorter horizon."""

    error: float
    path: np.ndarray
    reference: np.ndarray
    saturations: int
    n_inputs: int
    step_errors: np.ndarray | None = None
    dt: float = 0.0

    def error_at(self, horizon: float) -> float:
        """``e`` over ``[0, T]``: ``(1/K_T) Σ_{k=1..K_T} ‖y(kτ) − y_ref(kτ)‖`` with ``K_T = round(T/τ)`` (at least one
        step, at most the whole rollout)."""
        if self.step_errors is None or not self.dt > 0:
            raise ValueError("this result has no per-step errors")
        K = min(self.step_errors.size, max(1, int(round(horizon / self.dt))))
        return float(np.mean(self.step_errors[:K]))


def evaluate_open_loop(system: PureFeedbackSystem, flat_map: FlatMap, true_residual: LowerTriangularResidual | None,
                       reference: Reference, dt: float = 0.01, plant=None, substeps: int = 1) -> OpenLoopResult:
    """Roll out ``Ψ̂(jet_ref(t))`` on the true plant from ``Φ̂(jet_ref(0))`` (Section 6.1) and measure ``e``.

    The true plant is ``plant`` (a CasADi Function ``(x_p, u_p) ↦ ẋ_p``) or, without it, the plant
    view of ``f̄ + true_residual``.  With ``substeps = S`` the plant is integrated with ``S`` RK4 steps of
    ``τ/S`` per step ``τ``, the input evaluated at their stage times (a stiff plant:
    :func:`flatres.integration.choose_substeps`); the error is still sampled every ``τ``.
    """
    if reference.m != system.m:
        raise ValueError(f"reference {reference.name} has m={reference.m}, system {system.name} has m={system.m}")
    K = int(round(reference.duration / dt))
    if K < 1 or abs(K * dt - reference.duration) > 1e-9 * reference.duration:
        raise ValueError(f"reference duration {reference.duration} s is not a whole number of steps of {dt} s")
    if not (isinstance(substeps, (int, np.integer)) and substeps >= 1):
        raise ValueError(f"substeps must be a whole number >= 1, got {substeps!r}")
    _r, m = system.r, system.m
    S = int(substeps)
    h = dt / S
    if S == 1:
        ts = (dt * np.arange(K)[:, None] + np.array([0.0, dt / 2, dt])[None, :]).ravel()
    else:
        ks = np.arange(K * S)
        ts = ((ks // S) * dt + (ks % S) * h)[:, None] + np.array([0.0, h / 2, h])[None, :]
        ts[(ks % S) == S - 1, 2] = dt * (ks[(ks % S) == S - 1] // S + 1)  # the step's end, exactly
        ts = ts.ravel()
    x, u = flat_map.along(reference, ts)  # angles unwrapped: the plant integrates a continuous one
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
        bad = ts[~(np.isfinite(x).all(1) & np.isfinite(u).all(1))]
        raise FloatingPointError(
            f"the flat map is not finite along reference {reference.name} (first at t = {bad[0]:.3f} s): "
            "the reference leaves the region where the system is flat (Assumption 2)"
        )
    xp, up = system.pf_to_plant().map(ts.size)(x.T, u.T)
    xp, up = np.asarray(xp).T, np.asarray(up).T
    lo, hi = system.plant_input_bounds
    clipped = np.clip(up, lo, hi)
    saturations = int(np.count_nonzero(np.any(clipped != up, axis=1)))
    f = plant if plant is not None else system.plant_dynamics(true_residual)
    X = rollout_staged(f, h, xp[0], clipped.reshape(K * S, 3, -1))[::S]
    obs = system.observe().map(K)
    Y = np.asarray(obs(X[1:].T, clipped[::3 * S].T)).T[:, :m]
    Yref = reference.jet(dt * np.arange(1, K + 1), 0)
    err = np.linalg.norm(wrap(Y - Yref, system.periods(list(system.substate_names[0]))), axis=1)
    y0 = np.asarray(system.observe()(X[0], clipped[0])).ravel()[None, :m]
    return OpenLoopResult(float(np.mean(err)), np.vstack([y0, Y]), np.vstack([reference.jet(0.0, 0), Yref]),
                          saturations, int(ts.size), err, float(dt))


def open_loop_reference(reference: Reference, config) -> Reference:
    """The reference as the open loop runs it (Section 6.1): its first ``config.open_loop.duration`` s when that is
    set and shorter than the reference, else the reference itself."""
    d = config.open_loop.duration
    if d is None or d >= reference.duration - 1e-12:
        return reference
    from dataclasses import replace

    return replace(reference, duration=float(d), _jets={})


def flat_output_rows(system: PureFeedbackSystem) -> np.ndarray:
    """Indices of the flat output ``y = x_1`` among the plant state's entries (the plant view's selection)."""
    idx = list(system.plant.state_index) if system.plant is not None else list(range(system.n))
    rows = [idx.index(j) for j in range(system.m) if j in idx]
    if len(rows) != system.m:
        raise ValueError(f"system {system.name}: the flat output x_1 is not part of the plant state")
    return np.asarray(rows)


@dataclass
class GrowthHorizon:
    """The open-loop horizon of a plant without open-loop stability (:func:`growth_horizon`): ``horizon`` (s),
    the amplification ``gain[k] = ‖C D⁻¹ Φ((k+1)τ, 0) D‖₂`` at each step up to the horizon and the ``limit`` it
    was compared with."""

    horizon: float
    gain: np.ndarray
    limit: float
    dt: float

    @property
    def rate(self) -> float:
        """The mean growth rate ``ln(gain)/t`` at the horizon (1/s)."""
        k = min(self.gain.size, max(1, int(round(self.horizon / self.dt))))
        return float(np.log(max(self.gain[k - 1], 1e-300)) / (k * self.dt))


def growth_horizon(system: PureFeedbackSystem, flat_map: FlatMap, reference: Reference, dt: float, plant,
                   scale: np.ndarray, limit: float = 2.0) -> GrowthHorizon:
    """The open-loop protocol's horizon for a plant without open-loop stability (Section 6.1 generalised).

    An open loop applies ``Ψ̂(jet_ref(t))`` without feedback: any initial or model error then grows with the
    true plant's own dynamics, and on an open-loop unstable plant (an arm away from its hanging pose) every
    model's error grows until it says nothing about the model.  The rule: linearise the true plant
    ``A(t) = ∂f_p/∂x_p`` along the exact trajectory ``(Φ̂, Ψ̂)(jet_ref(t))`` of ``flat_map`` (the true model),
    propagate ``Φ((k+1)τ, 0) = exp(A((k + ½)τ) τ) Φ(kτ, 0)``, and stop at the first ``t`` where
    ``‖C D⁻¹ Φ(t, 0) D‖₂ ≥ limit`` — an initial deviation of the state (relative to ``D``, the data box's
    half-widths of the plant state) has grown ``limit``-fold in the flat output ``y = C x_p`` — or at the
    reference's duration.  With the default ``limit = 2`` (the doubling horizon) the plant at most doubles what
    the model's errors put in, so the error up to it measures the model rather than the plant's instability;
    beyond it an unstable arm amplifies any error into a fall, and the errors of different models no longer
    rank them.  A plant whose deviations do not grow keeps the whole duration (the shipped 3-link arm, which
    works below its shoulder, at 8 s).  The rule measures any growth, polynomial included: a chain of
    integrators (a quadrotor, a car) doubles deviations within a few seconds, which is why it is not the
    default of :class:`~flatres.config.OpenLoopConfig` (the paper's protocol scores the whole duration).
    """
    from scipy.linalg import expm

    from ..integration import plant_jacobians

    K = int(round(reference.duration / dt))
    tm = dt * (np.arange(K) + 0.5)
    x, u = flat_map.along(reference, tm)
    xp, up = system.pf_to_plant().map(tm.size)(x.T, u.T)
    A = plant_jacobians(plant, np.asarray(xp).T, np.asarray(up).T)
    D = np.where(np.asarray(scale, float) > 0, np.asarray(scale, float), 1.0)
    Phi = np.eye(A.shape[1])
    ny = flat_output_rows(system)
    gain = np.empty(K)
    hit = None
    for k in range(K):
        Phi = expm(A[k] * dt) @ Phi
        gain[k] = np.linalg.norm((Phi[ny] * D[None, :]) / D[ny, None], 2)
        if gain[k] >= limit:
            hit = k
            break
    horizon = reference.duration if hit is None else (hit + 1) * dt
    return GrowthHorizon(float(horizon), gain[: K if hit is None else hit + 1], float(limit), float(dt))


@dataclass
class OpenLoopProtocol:
    """How the open loop of a configuration is run and scored: the true plant's RK4 ``substeps`` per step, the
    horizon of the headline error per reference (``horizon``, s), further ``horizons`` reported beside it, and
    the ``rule`` that chose them, in words for the tables."""

    substeps: int
    horizon: dict[str, float]
    horizons: dict[str, list[float]]
    rule: str


def open_loop_protocol(plugin, config, warn=None) -> OpenLoopProtocol:
    """The open-loop protocol of ``config.open_loop`` (:class:`~flatres.config.OpenLoopConfig`): sub-steps from
    the true plant's stiffness along the references (:func:`flatres.integration.reference_substeps`), the
    horizon ``"reference"`` (the paper's: the whole duration) or ``"growth"`` (:func:`growth_horizon`)."""
    from ..integration import reference_substeps

    ol = config.open_loop
    S = reference_substeps(plugin, config, ol.dt, ol.plant_substeps,
                           what=f"{plugin.name} {config.name}: open loop at dt = {ol.dt:g} s", warn=warn)
    refs = [open_loop_reference(ref, config) for ref in plugin.references(config)]
    horizon, extra = {}, {}
    if ol.horizon == "growth":
        from ..integration import _true_map
        from ..plugins import real_plant

        system = plugin.build(config)
        fm = _true_map(plugin, config, system)
        plant = real_plant(plugin, config, "the open-loop growth horizon")
        from ..plant import is_external

        if is_external(plant):  # no Jacobian of a plant that steps itself: linearise the nominal model's plant
            plant = system.plant_dynamics()
        # the data's initial-state box is a box of the plant state: its half-widths scale the deviations
        scale = (np.asarray(config.data.x0_high, float) - np.asarray(config.data.x0_low, float)) / 2
        for ref in refs:
            horizon[ref.name] = growth_horizon(system, fm, ref, ol.dt, plant, scale, ol.growth_limit).horizon
        rule = (f"error over the growth horizon: the first t at which the true plant's linearisation along the "
                f"reference amplifies an initial deviation {ol.growth_limit:g}-fold in the flat output (relative to "
                "the data box), at most the reference's duration: "
                + ", ".join(f"{k} {v:.2f} s" for k, v in horizon.items()))
    elif ol.duration is not None:
        horizon = {ref.name: ref.duration for ref in refs}
        rule = (f"error over the first {ol.duration:g} s of each reference (open_loop.duration: the open loop of "
                "this plant leaves the region of its data soon after)")
    else:
        horizon = {ref.name: ref.duration for ref in refs}
        rule = "error over the reference's whole duration (the paper's protocol)"
    for ref in refs:
        extra[ref.name] = [h for h in ol.horizons if h < ref.duration - 1e-9]
    for cond in config.plant_conditions:  # the same references under an external plant's conditions
        for ref in refs:
            horizon[f"{ref.name}+{cond}"] = horizon[ref.name]
            extra[f"{ref.name}+{cond}"] = extra[ref.name]
    if S > 1:
        rule += f"; true plant integrated with {S} RK4 sub-steps per {ol.dt:g} s step (its stiffness)"
    return OpenLoopProtocol(S, horizon, extra, rule)


def path_errors(system: PureFeedbackSystem, path: np.ndarray, reference_path: np.ndarray) -> np.ndarray:
    """``‖y(kτ) − y_ref(kτ)‖`` for ``k = 1 … K`` from a rollout's path and the reference's samples (rows ``k = 0 …
    K``; angle entries modulo their period), as :func:`evaluate_open_loop` scores them."""
    d = np.asarray(path, float)[1:] - np.asarray(reference_path, float)[1:]
    return np.linalg.norm(wrap(d, system.periods(list(system.substate_names[0]))), axis=1)


def mean_to(errors: np.ndarray, horizon: float, dt: float) -> float:
    """Mean of the first ``round(horizon/dt)`` per-step errors (at least one, at most all): ``e`` over ``[0, T]``."""
    K = min(errors.size, max(1, int(round(horizon / dt))))
    return float(np.mean(errors[:K]))
