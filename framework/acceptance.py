"""Model acceptance: is the learned residual better than the nominal model on trajectories it never saw?

A residual ``Δ̂_Θ`` fitted by eq. ``loss-fn`` (Section 5) can be worse than no residual at all: too few
epochs, a learning rate that overshoots, data that do not cover what matters.  Before a learned model is
used, flatres compares one-step predictions on **held-out trajectories** — sampled with the configuration's
data protocol (the paper's Appendix) and a seed no training run uses, ``HELD_OUT_SEED + seed``:

    e_model(τ_k) = (RK4_model(x_k, u_k) − x_{k+1}) / dt          (model = f̄ or f̄ + Δ̂_Θ)

on the plant's observable sub-states ``x_1 … x_q``, each coordinate divided by the standard deviation of the
measured rate ``(x_{k+1} − x_k)/dt`` over the held-out data, so that coordinates of different units weigh
alike.  ``ratio = ‖E_learned‖ / ‖E_nominal‖`` (root mean squares over samples and coordinates); the model is
**accepted** when ``ratio < accept_ratio`` (``TrainConfig.accept_ratio``, default 1: strictly better than
nominal).  A model that is not is reported as a *failed fit*: a field in the results' JSON and a warning in
their tables; it is still evaluated, so that the failure can be seen.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel

from .integration import model_substeps
from .residual import LowerTriangularResidual
from .sampling import sample_data
from .simulate import Dataset, rk4_step, rk4_step_dt
from .system import PureFeedbackSystem

#: held-out trajectories are sampled with seed ``HELD_OUT_SEED + seed``: disjoint from every training seed in use
HELD_OUT_SEED = 1_000_003


class Acceptance(BaseModel):
    """One learned model's held-out one-step errors against the nominal model's (module docstring)."""

    seed: int
    accepted: bool
    ratio: float
    nominal_rms: float
    learned_rms: float
    accept_ratio: float
    n_trajectories: int
    n_transitions: int
    message: str = ""


def _transitions(system: PureFeedbackSystem, data: Dataset):
    """Observable sub-states at ``x_k`` and ``x_{k+1}`` of every transition, with its input and step."""
    xk, uk, xk1, dt = data.transitions()
    obs = system.observe().map(xk.shape[0])
    return xk, uk, dt, np.asarray(obs(xk.T, uk.T)).T, np.asarray(obs(xk1.T, uk.T)).T


def one_step_errors(system: PureFeedbackSystem, data: Dataset, residual: LowerTriangularResidual | None,
                    scale: np.ndarray | None = None) -> np.ndarray:
    """``(RK4_model(x_k, u_k) − x_{k+1}) / dt_k`` on the observable sub-states of every transition of ``data``
    (rows; each transition with its own step), divided by ``scale`` per coordinate when given; the model is
    ``f̄ + residual`` through the plant view (eq. ``augment-dynamics-model``)."""
    xk, uk, dt, _, O1 = _transitions(system, data)
    M = xk.shape[0]
    f = system.plant_dynamics(residual)
    if np.all(np.abs(dt - dt[0]) <= 1e-9 * dt[0]):
        S = model_substeps(f, float(dt[0]), xk, uk)  # a mode much faster than 1/dt: sub-steps
        pred = np.asarray(rk4_step(f, float(dt[0]), S).map(M)(xk.T, uk.T)).T
    else:
        pred = np.asarray(rk4_step_dt(f).map(M)(xk.T, uk.T, dt[None, :])).T
    Op = np.asarray(system.observe().map(M)(pred.T, uk.T)).T
    E = (Op - O1) / dt[:, None]
    return E / scale if scale is not None else E


def rate_scale(system: PureFeedbackSystem, data: Dataset) -> np.ndarray:
    """Standard deviation of the measured rates ``(x_{k+1} − x_k)/dt_k`` per observable coordinate (1 where it is 0)."""
    _, _, dt, O0, O1 = _transitions(system, data)
    s = np.std((O1 - O0) / dt[:, None], axis=0)
    return np.where(s > 0, s, 1.0)


def assess(system: PureFeedbackSystem, data: Dataset, residual: LowerTriangularResidual, *, seed: int,
           accept_ratio: float = 1.0) -> Acceptance:
    """Compare the learned model's held-out one-step error with the nominal model's on ``data`` (module docstring)."""
    scale = rate_scale(system, data)
    En = one_step_errors(system, data, None, scale)
    El = one_step_errors(system, data, residual, scale)
    rn, rl = float(np.sqrt(np.mean(En**2))), float(np.sqrt(np.mean(El**2)))
    if not (np.isfinite(rn) and np.isfinite(rl)):
        ratio, ok = float("inf"), False
    else:
        ratio = rl / rn if rn > 0 else (0.0 if rl == 0 else float("inf"))
        ok = ratio < accept_ratio
    msg = "" if ok else (f"seed {seed}: failed fit: the learned model's one-step error on {data.n_trajectories} "
                         f"held-out trajectories is {ratio:.3g} × the nominal model's (accepted below "
                         f"{accept_ratio:g})")
    return Acceptance(seed=seed, accepted=ok, ratio=ratio, nominal_rms=rn, learned_rms=rl, accept_ratio=accept_ratio,
                      n_trajectories=int(data.n_trajectories), n_transitions=int(data.n_transitions), message=msg)


def held_out_data(plugin, config, seed: int) -> Dataset:
    """Held-out trajectories of the configuration's data protocol: ``TrainConfig.held_out_trajectories`` of them
    (default a tenth of the training data's, at least 20), seed ``HELD_OUT_SEED + seed``."""
    n = config.train.held_out_trajectories
    if n is None:
        n = max(20, config.data.n_trajectories // 10)
    cfg = config.model_copy(update={"data": config.data.model_copy(update={"n_trajectories": int(n)})})
    return sample_data(plugin, cfg, HELD_OUT_SEED + seed)


def accept_model(plugin, config, residual: LowerTriangularResidual, seed: int) -> Acceptance:
    """:func:`assess` on :func:`held_out_data` with the configuration's ``train.accept_ratio``."""
    system = plugin.build(config)
    return assess(system, held_out_data(plugin, config, seed), residual, seed=seed,
                  accept_ratio=config.train.accept_ratio)
