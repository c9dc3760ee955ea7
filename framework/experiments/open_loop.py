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
    """Error ``e`` (flat-output units), the path ``y(kτ)``, the reference, and how many inputs were clipped."""

    error: float
    path: np.ndarray
    reference: np.ndarray
    saturations: int
    n_inputs: int


def evaluate_open_loop(system: PureFeedbackSystem, flat_map: FlatMap, true_residual: LowerTriangularResidual | None,
                       reference: Reference, dt: float = 0.01, plant=None) -> OpenLoopResult:
    """Roll out ``Ψ̂(jet_ref(t))`` on the true plant from ``Φ̂(jet_ref(0))`` (Section 6.1) and measure ``e``.

    The true plant is ``plant`` (a CasADi Function ``(x_p, u_p) ↦ ẋ_p``) or, without it, the plant
    view of ``f̄ + true_residual``.
    """
    if reference.m != system.m:
        raise ValueError(f"reference {reference.name} has m={reference.m}, system {system.name} has m={system.m}")
    K = int(round(reference.duration / dt))
    if K < 1 or abs(K * dt - reference.duration) > 1e-9 * reference.duration:
        raise ValueError(f"reference duration {reference.duration} s is not a whole number of steps of {dt} s")
    _r, m = system.r, system.m
    ts = (dt * np.arange(K)[:, None] + np.array([0.0, dt / 2, dt])[None, :]).ravel()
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
    X = rollout_staged(f, dt, xp[0], clipped.reshape(K, 3, -1))
    obs = system.observe().map(K)
    Y = np.asarray(obs(X[1:].T, clipped[::3].T)).T[:, :m]
    Yref = reference.jet(dt * np.arange(1, K + 1), 0)
    err = np.linalg.norm(wrap(Y - Yref, system.periods(list(system.substate_names[0]))), axis=1)
    y0 = np.asarray(system.observe()(X[0], clipped[0])).ravel()[None, :m]
    return OpenLoopResult(float(np.mean(err)), np.vstack([y0, Y]), np.vstack([reference.jet(0.0, 0), Yref]),
                          saturations, int(ts.size))
