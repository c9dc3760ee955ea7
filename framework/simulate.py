"""RK4 rollouts and simulated datasets (the paper's Section 5 data collection and Section 6 open-loop evaluation).

Steps are CasADi expressions (``rk4_step``); batches run through
``Function.map``.  :class:`Dataset` (re-exported from :mod:`flatres.data`, where recorded data
are loaded and validated) holds ``t``, ``x``, ``u`` per trajectory.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .data import Dataset

__all__ = ["Dataset", "holding_input", "plant_step", "rk4_step", "rk4_step_dt", "rk4_step_staged", "rollout_zoh",
           "rollout_staged", "sample_dataset"]


def _rk4(f: ca.Function, x, u, dt):
    """``x + dt/6 (k_1 + 2 k_2 + 2 k_3 + k_4)``: one classical RK4 step, input held; ``dt`` a number or a symbol."""
    k1 = f(x, u)
    k2 = f(x + dt / 2 * k1, u)
    k3 = f(x + dt / 2 * k2, u)
    k4 = f(x + dt * k3, u)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def rk4_step(f: ca.Function, dt: float, substeps: int = 1) -> ca.Function:
    """One classical RK4 step of ``ẋ = f(x, u)`` with a zero-order-hold input: ``(x_k, u_k) ↦ x_{k+1}``;
    with ``substeps = S``, ``S`` RK4 steps of ``dt/S`` with the input held (a stiff plant:
    :func:`flatres.integration.choose_substeps`)."""
    if not (isinstance(substeps, (int, np.integer)) and substeps >= 1):
        raise ValueError(f"substeps must be a whole number >= 1, got {substeps!r}")
    sym = ca.SX if f.is_a("SXFunction") else ca.MX
    x = sym.sym("x", f.size1_in(0))
    u = sym.sym("u", f.size1_in(1))
    h = dt / substeps
    xn = x
    for _ in range(int(substeps)):
        xn = _rk4(f, xn, u, h)
    return ca.Function("rk4", [x, u], [xn], ["x", "u"], ["x_next"])


def plant_step(plant, dt: float, substeps: int = 1):
    """The held step ``(x_p, u_p) ↦ x_p⁺`` over ``dt`` of a CasADi plant (``substeps`` RK4 steps, :func:`rk4_step`)
    or of an external plant (:class:`flatres.plant.ExternalPlant`: its own integrator; ``substeps`` unused)."""
    from .plant import ExternalStep, is_external

    if is_external(plant):
        return ExternalStep(plant, dt)
    if not isinstance(plant, ca.Function):
        raise TypeError(f"a plant is a CasADi Function (x_p, u_p) ↦ ẋ_p or an ExternalPlant, got "
                        f"{type(plant).__name__}")
    return rk4_step(plant, dt, substeps)


def rk4_step_dt(f: ca.Function) -> ca.Function:
    """:func:`rk4_step` with the step as an argument: ``(x_k, u_k, dt_k) ↦ x_{k+1}``, for data whose steps differ."""
    sym = ca.SX if f.is_a("SXFunction") else ca.MX
    x = sym.sym("x", f.size1_in(0))
    u = sym.sym("u", f.size1_in(1))
    dt = sym.sym("dt")
    return ca.Function("rk4_dt", [x, u, dt], [_rk4(f, x, u, dt)], ["x", "u", "dt"], ["x_next"])


def rk4_step_staged(f: ca.Function, dt: float) -> ca.Function:
    """RK4 step with the input evaluated at the stage times ``t_k, t_k + dt/2, t_k + dt``.

    ``(x_k, u(t_k), u(t_k + dt/2), u(t_k + dt)) ↦ x_{k+1}``: the open-loop protocol of Section 6,
    where ``u(t) = Ψ̂(y_ref(t) … y_ref^(r)(t))`` is a known function of time.
    """
    sym = ca.SX if f.is_a("SXFunction") else ca.MX
    x = sym.sym("x", f.size1_in(0))
    u0, um, u1 = (sym.sym(n, f.size1_in(1)) for n in ("u0", "um", "u1"))
    k1 = f(x, u0)
    k2 = f(x + dt / 2 * k1, um)
    k3 = f(x + dt / 2 * k2, um)
    k4 = f(x + dt * k3, u1)
    return ca.Function("rk4_staged", [x, u0, um, u1], [x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])


def rollout_zoh(step: ca.Function, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Batched rollout under zero-order-hold inputs.

    ``x0``: ``(N, n)``; ``U``: ``(N, T, m)``; returns ``X``: ``(N, T+1, n)``.
    """
    x0 = np.atleast_2d(np.asarray(x0, float))
    U = np.asarray(U, float)
    N, T = U.shape[0], U.shape[1]
    if x0.shape[0] != N:
        raise ValueError(f"{x0.shape[0]} initial states for {N} input sequences")
    stepN = step.map(N)
    X = np.empty((N, T + 1, x0.shape[1]))
    X[:, 0] = x0
    xk = x0.T
    for k in range(T):
        xk = np.asarray(stepN(xk, U[:, k].T))
        X[:, k + 1] = xk.T
    return X


def rollout_staged(f: ca.Function, dt: float, x0: np.ndarray, u_stages: np.ndarray) -> np.ndarray:
    """Rollout of ``ẋ = f(x, u(t))`` with RK4 and inputs given at the stage times.

    ``u_stages``: ``(K, 3, m)`` — ``u(t_k)``, ``u(t_k + dt/2)``, ``u(t_k + dt)`` for ``k < K``;
    returns ``(K+1, n)``.  An external plant (:class:`flatres.plant.ExternalPlant`), which only takes held inputs,
    holds ``u(t_k + dt/2)`` over each step (the midpoint hold: second-order in ``dt``, as RK4's stages weigh the
    midpoint by 2/3).
    """
    from .plant import is_external

    if is_external(f):
        x = np.asarray(x0, float).ravel()
        out = [x]
        for k in range(u_stages.shape[0]):
            x = f.advance(x, u_stages[k, 1], dt)
            out.append(x)
        return np.vstack(out)
    step = rk4_step_staged(f, dt)
    K = u_stages.shape[0]
    acc = step.mapaccum("rollout", K)
    X = acc(np.asarray(x0, float), u_stages[:, 0].T, u_stages[:, 1].T, u_stages[:, 2].T)
    return np.vstack([np.asarray(x0, float).reshape(1, -1), np.asarray(X).T])


def sample_dataset(
    plant: ca.Function,
    *,
    n_trajectories: int,
    n_steps: int,
    dt: float,
    x0_low: np.ndarray,
    x0_high: np.ndarray,
    u_low: np.ndarray,
    u_high: np.ndarray,
    seed: int,
    u_clip: tuple[np.ndarray, np.ndarray] | None = None,
    substeps: int = 1,
    u_hold: ca.Function | None = None,
) -> Dataset:
    """The sampling protocol of the paper's Appendix: ``x(0) ~ U[x_lb, x_ub]``, a fresh ``u ~ U[u_lb, u_ub]``
    held over each step, RK4 on the plant ``plant(x, u)`` (``substeps`` RK4 steps per sampling step) or the steps of
    an external plant (:class:`flatres.plant.ExternalPlant`); inputs are clipped to the plant's limits.

    With ``u_hold`` (a Function ``x_p ↦ u_p``, :func:`holding_input`) the box is relative to it: the input of
    step ``k`` is ``u_hold(x_k) + U[u_lb, u_ub]``, the excitation around the input that holds the plant still
    (for an arm: random torques around gravity compensation at the current configuration, as an arm is
    excited for identification), so that the data's accelerations stay those of the box, wherever it is."""
    if n_trajectories < 1 or n_steps < 1:
        raise ValueError(f"need at least one trajectory and one step, got {n_trajectories} and {n_steps}")
    if not dt > 0:
        raise ValueError(f"time step must be positive, got {dt}")
    x0_low, x0_high, u_low, u_high = (np.asarray(a, float) for a in (x0_low, x0_high, u_low, u_high))
    from .plant import plant_sizes

    n_x, n_u = plant_sizes(plant)
    for name, lo, hi, n in (("x0", x0_low, x0_high, n_x), ("u", u_low, u_high, n_u)):
        if lo.shape != (n,) or hi.shape != (n,):
            raise ValueError(f"{name} sampling box has shapes {lo.shape}/{hi.shape}, expected ({n},)")
        if np.any(lo > hi):
            raise ValueError(f"{name} sampling box has lower bound above upper bound: {lo} > {hi}")
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(x0_low, x0_high, size=(n_trajectories, x0_low.size))
    U = rng.uniform(u_low, u_high, size=(n_trajectories, n_steps, u_low.size))
    if u_clip is not None:
        U = np.clip(U, u_clip[0], u_clip[1])
    if u_hold is None:
        X = rollout_zoh(plant_step(plant, dt, substeps), x0, U)
    else:
        X, U = _rollout_around(plant_step(plant, dt, substeps), u_hold, x0, U, u_clip)
    t = dt * np.arange(n_steps + 1)
    meta = {"seed": seed, "dt": dt} if substeps == 1 else {"seed": seed, "dt": dt, "substeps": int(substeps)}
    return Dataset(t, X, U, meta)


def _rollout_around(step: ca.Function, u_hold: ca.Function, x0: np.ndarray, dU: np.ndarray,
                    u_clip: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
    """Batched rollout with the input ``u_k = u_hold(x_k) + dU[:, k]`` (clipped), held over each step; returns the
    states ``(N, T+1, n)`` and the inputs applied ``(N, T, m)``."""
    N, T = dU.shape[:2]
    stepN, holdN = step.map(N), u_hold.map(N)
    X = np.empty((N, T + 1, x0.shape[1]))
    U = np.empty_like(dU)
    X[:, 0] = x0
    xk = x0.T
    for k in range(T):
        uk = np.asarray(holdN(xk)).T + dU[:, k]
        if u_clip is not None:
            uk = np.clip(uk, u_clip[0], u_clip[1])
        U[:, k] = uk
        xk = np.asarray(stepN(xk, uk.T))
        X[:, k + 1] = xk.T
    return X, U


def holding_input(system) -> ca.Function:
    """``x_p ↦ u_p = h_r(x_1 … x_r, 0)``: the nominal input that holds the last sub-state still, ``ẋ_r = 0``
    (Assumption 3's inverse map; for an arm ``h_2(q, q̇, 0) = C(q, q̇) q̇ + g(q)``, gravity compensation).

    Defined for a plant whose state is the whole pure-feedback state and whose inputs are ``u`` (no dynamic
    extension); otherwise a ValueError says why."""
    pv = system.plant
    if pv is not None and (sorted(pv.state_index) != list(range(system.n))
                           or any(k != "u" for k, _ in pv.input_source)):
        raise ValueError(f"system {system.name}: inputs around the holding input need a plant whose state is the "
                         "pure-feedback state and whose inputs are u (this plant view extends them dynamically)")
    n = system.n
    xp = system.symbolic.sym("xp", n)
    order = list(pv.state_index) if pv is not None else list(range(n))
    entries = [None] * n
    for a, j in enumerate(order):
        entries[j] = xp[a]
    u = system.h[system.r - 1](system.split(ca.vertcat(*entries)), system.symbolic.zeros(system.m))
    up = ca.vertcat(*[u[j] for _, j in pv.input_source]) if pv is not None else u
    return ca.Function("u_hold", [xp], [up], ["xp"], ["up"])
