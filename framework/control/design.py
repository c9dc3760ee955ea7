"""Gains and state estimate of the flatness controller from the noise model (sampled-data LQG on the flat chain).

The paper's controller (Section 6, eq. ``flat-controller-gain``) places the poles of the Brunovsky chain
``y^(r) = ν`` by hand and feeds a Luenberger observer.  :func:`lqg_design` derives both for any plugin from its
time scales and its configured noise, so that a new system tracks well without tuning:

* **The chain at the control period.**  The chain is discretised exactly under the zero-order hold
  (:func:`flatres.control.linear.chain_flow`); the design runs in time units scaled by the bandwidth ``ω``
  (``τ = ω t``, ``z̄_i = y^(i)/ω^i``, ``ν̄ = ν/ω^r``), where every Riccati equation is well conditioned whatever
  the relative degree and the system's units.
* **LQR gains in time units.**  ``min ∫ ω^{2r} ‖y − y_ref‖² + ‖ν − ν_ref‖² dt`` on the discretised chain: in the
  continuous limit its closed-loop poles are the Butterworth pattern of radius ``ω`` on every axis.
* **Kalman filter from the noise model.**  The measured derivatives ``ζ = (y … y^(q−1))`` of the plant state
  (the forward map of the observable sub-states, :func:`flatres.flatmap.measured_jet`) carry the measurement
  noise through their Jacobian, ``V = J_ζ diag(σ_x²) J_ζᵀ``; the input noise enters the chain through one held
  RK4 step of the model, ``W = J_w diag(σ_u²) J_wᵀ`` (both averaged along the references).  A process-noise
  floor keeps the filter at least :data:`ESTIMATOR_SPEED` times as fast as the controller (what the chain does
  not model: the learned model's error, the hold's second-order terms).  The gain is the steady-state one in
  current-estimate form (:func:`flatres.control.linear.kalman_gain`).
* **The bandwidth and the filter's speed.**  On a geometric grid of ``ω ≤`` :data:`MAX_BANDWIDTH_STEPS` ``/ dt``
  (sampling at ten times the bandwidth, at least; lower when ``closed_loop.bandwidth_max`` says so)
  and the filter speeds :data:`ESTIMATOR_SPEEDS` (or ``closed_loop.estimator_speed`` alone), the pair with the
  smallest predicted spread of the flat output (the closed loop's stationary covariance under the noise model, a
  discrete Lyapunov equation) among those whose predicted spread of every bounded plant input stays within its
  headroom along the references: ``3 σ_u ≤`` :data:`HEADROOM_FRACTION` of the distance to the nearest limit.
  Without noise: the fastest pair.
* **A floor from the references.**  The noise prediction does not contain the model's error, which moves with
  the reference: the loop must be faster than the reference to reject it.  The pick is among the bandwidths of at
  least :data:`REFERENCE_BANDWIDTH_RATIO` times the references' frequency ``ω_ref`` (:func:`reference_frequency`),
  capped at the grid's upper end; if no bandwidth there keeps the headroom, the fastest that does is taken.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Sequence

import casadi as ca
import numpy as np
import scipy.linalg

from ..flatmap import FlatMap, compose, measured_jet
from ..integration import model_substeps
from ..simulate import rk4_step
from ..system import PureFeedbackSystem
from .linear import ChainDesign, chain_flow, kalman_gain, lqr_gain

#: the bandwidth's upper end, in radians per control period: the textbook rule of sampled-data control, a
#: sampling rate at least ten times the closed-loop bandwidth (``ω ≤ 2π / (10 dt)``).  The hold's phase lag
#: ``ω dt / 2`` (up to 18 degrees) is in the exactly discretised chain the LQR is designed on
MAX_BANDWIDTH_STEPS = 2 * np.pi / 10
#: the bandwidth grid: the upper end, then ``GRID_ANCHOR_STEPS / dt · GRID_RATIO^k`` below it, down to
#: ``k = GRID_POINTS − 1``
GRID_ANCHOR_STEPS = 0.3
GRID_RATIO = 0.8
GRID_POINTS = 16
#: the predicted 3σ spread of a bounded input may use this fraction of its distance to the nearest limit
HEADROOM_FRACTION = 0.5
#: the Kalman filter's process-noise floor makes it this many times as fast as the controller, at least: the
#: design tries each and keeps the one with the smallest predicted tracking spread
ESTIMATOR_SPEEDS = (4.0, 2.0, 1.0, 0.5)
#: noise covariances are floored at this fraction of their largest entry (a noise-free configuration)
FLOOR_RELATIVE = 1e-6
#: the bandwidth is at least this many times the references' frequency (:func:`reference_frequency`): a model
#: error moving at ``ω_ref`` is attenuated about ``(ω_ref / ω)^r`` by the loop (once more with integral action)
REFERENCE_BANDWIDTH_RATIO = 10.0
#: reference points per reference at which the Jacobians are averaged
POINTS_PER_REFERENCE = 24


def _points(system: PureFeedbackSystem, fm: FlatMap, references: Sequence) -> np.ndarray:
    """Reference jets ``y … y^(r)`` at which the design's Jacobians are evaluated (the zero jet without references)."""
    s = system
    jets = []
    for ref in references:
        t = np.linspace(0.0, ref.duration, POINTS_PER_REFERENCE, endpoint=False)
        jets.append(ref.jet(t, s.r))
    if not jets:
        return np.zeros((1, (s.r + 1) * s.m))
    return np.vstack(jets)


def reference_frequency(jets: np.ndarray, m: int, r: int) -> float:
    """The references' frequency ``ω_ref`` (rad/s) from their jets ``(y, ẏ, …, y^(r))`` (rows of :func:`_points`):
    ``max_j (rms y_j^(r) / rms(y_j − ȳ_j))^(1/r)`` over the flat outputs that move, which is ``2π/T`` for a sine of
    period ``T``; ``0`` for references at rest (the zero jet)."""
    y = jets[:, :m] - np.mean(jets[:, :m], axis=0)
    yr = jets[:, r * m:(r + 1) * m]
    ry, rr = np.sqrt(np.mean(y ** 2, axis=0)), np.sqrt(np.mean(yr ** 2, axis=0))
    moving = ry > 1e-12 * max(1.0, float(np.max(np.abs(jets[:, :m]), initial=0.0)))
    if not np.any(moving):
        return 0.0
    return float(np.max((rr[moving] / ry[moving]) ** (1.0 / r)))


def _jacobians(system: PureFeedbackSystem, residual, fm: FlatMap, jets: np.ndarray, dt: float):
    """Along the reference: ``J_ζ`` (measured jet by plant state), ``J_w`` (chain state after one held step by input
    noise), ``J_uz``, ``J_uν`` (plant input by flat state and ``ν``), the plant inputs, the plant Jacobian's modes."""
    s = system
    m, r = s.m, s.r
    q = min(s.observable_depth, r)
    to_plant = s.pf_to_plant()
    n_xp = s.plant.n_x if s.plant else s.n
    sym = ca.SX
    xp = sym.sym("xp", n_xp)
    up = sym.sym("up", len(s.plant_input_bounds[0]))
    w = sym.sym("w", up.numel())
    zeta = measured_jet(s, residual, s.observable_depth)(s.observe()(xp, up))[: q * m]
    J_zeta = ca.Function("J_zeta", [xp, up], [ca.jacobian(zeta, xp)])
    # one held step of the model with a perturbed input, in as many RK4 sub-steps as its stiffness along the
    # references needs (one RK4 step of a mode much faster than dt amplifies instead of decaying, and the input
    # noise would be predicted blown up by it); the controller's own states (the extension) stay
    f = s.plant_dynamics(residual)
    x_all, u_all = fm.flat.map(jets.shape[0])(jets.T)
    pts = [tuple(np.asarray(v, float).ravel() for v in to_plant(xc, uc))
           for xc, uc in zip(np.asarray(x_all).T, np.asarray(u_all).T)
           if np.all(np.isfinite(xc)) and np.all(np.isfinite(uc))]
    substeps = model_substeps(f, dt, np.array([a for a, _ in pts]), np.array([b for _, b in pts])) if pts else 1
    xp_next = rk4_step(f, dt, substeps)(xp, up + w)
    x_pf = sym.sym("x_pf", s.n)
    if s.plant is not None:
        entries = [x_pf[j] for j in range(s.n)]
        for a, j in enumerate(s.plant.state_index):
            entries[j] = xp_next[a]
        x_next = ca.vertcat(*entries)
    else:
        x_next = xp_next
    z_next = fm.forward(x_next)
    J_w = ca.Function("J_w", [xp, up, x_pf, w], [ca.jacobian(z_next, w)])
    jet = sym.sym("jet", (r + 1) * m)
    xc, uc = fm.flat(jet)
    _, u_plant = to_plant(xc, uc)
    J_u = ca.Function("J_u", [jet], [ca.jacobian(u_plant, jet)])
    A_p = ca.Function("A_p", [xp, up], [ca.jacobian(f(xp, up), xp)])
    X, U = np.asarray(x_all).T, np.asarray(u_all).T
    rows = []
    for jt, x, u in zip(jets, X, U):
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
            continue
        xpv, upv = (np.asarray(v, float).ravel() for v in to_plant(x, u))
        Ju = np.asarray(J_u(jt))
        modes = np.linalg.eigvals(np.asarray(A_p(xpv, upv)))
        rows.append((np.asarray(J_zeta(xpv, upv)), np.asarray(J_w(xpv, upv, x, np.zeros(upv.size))),
                     Ju[:, : r * m], Ju[:, r * m:], upv, float(np.max(np.abs(modes))) if modes.size else 0.0))
    return rows


def _scaled(m: int, r: int, q: int, omega: float):
    T = np.kron(np.diag(omega ** -np.arange(r, dtype=float)), np.eye(m))
    return T, T[: q * m, : q * m]


@functools.lru_cache(maxsize=512)
def _axis_lqr(r: int, h: float):
    """One axis of the scaled chain at the step ``h = ω dt``: ``(Ā, B̄, K̄, P̄, Q̄, R̄)`` of the LQR with the weight
    ``h`` on ``ȳ²`` and on ``ν̄²`` (the continuous cost ``∫ ȳ² + ν̄² dτ``)."""
    A1, B1 = chain_flow(r, h)
    Q1 = np.diag(np.r_[1.0, np.zeros(r - 1)]) * h + 1e-12 * np.eye(r)
    R1 = np.eye(1) * h
    K1, P1 = lqr_gain(A1, B1, Q1, R1)
    return A1, B1, K1, P1, Q1, R1


@functools.lru_cache(maxsize=512)
def _axis_lqr_integral(r: int, h: float):
    """One axis with integral action at the step ``h = ω dt``: the chain of ``r + 1`` integrators
    ``(ῑ, ȳ, …, ȳ^(r−1))`` with ``ῑ' = ȳ`` and the weight on ``ῑ²`` (the continuous cost ``∫ ῑ² + ν̄² dτ``):
    ``(K̄_ι, K̄)``, the gain on the integral and on the chain."""
    A1, B1 = chain_flow(r + 1, h)
    Q1 = np.diag(np.r_[1.0, np.zeros(r)]) * h + 1e-12 * np.eye(r + 1)
    K1, _ = lqr_gain(A1, B1, Q1, np.eye(1) * h)
    return K1[:, :1], K1[:, 1:]


def _design_at(m, r, q, dt, omega, V, W, speed):
    """LQR and Kalman gains at bandwidth ``ω`` (scaled design; the returned matrices are in the plant's units)."""
    h = omega * dt
    A1, B1, K1, P1, Q1, R1 = _axis_lqr(r, h)
    I = np.eye(m)
    Ab, Bb = np.kron(A1, I), np.kron(B1, I)
    C = np.eye(r * m)[: q * m]
    # the LQR is the same on every axis (the weights are): one r-state Riccati equation
    Qb, Rb, Kb, Pb = np.kron(Q1, I), np.kron(R1, I), np.kron(K1, I), np.kron(P1, I)
    T, Tq = _scaled(m, r, q, omega)
    Vb, Wb = Tq @ V @ Tq, T @ W @ T
    # the unit of the covariances: the flat output's measurement variance (1 for a noise-free configuration; the
    # gain does not change when both covariances scale together)
    d = np.diag(Vb)[:m]
    v_y = float(np.min(d[d > 0])) if np.any(d > 0) else 1.0
    Vf = Vb / v_y + FLOOR_RELATIVE * np.eye(Vb.shape[0])
    # process-noise floor: a held ν̄ noise that makes the filter ESTIMATOR_SPEED times as fast as the controller
    # on the flat output's measurement (continuous intensities s² h against v_y h: bandwidth (s²/v_y)^(1/2r))
    Wf = Wb / v_y + Bb @ Bb.T * speed ** (2 * r)
    with warnings.catch_warnings():  # an ill-conditioned Riccati solve: the gain is checked by the caller's loop
        warnings.simplefilter("ignore", scipy.linalg.LinAlgWarning)
        Lb, _ = kalman_gain(Ab, C, 0.5 * (Wf + Wf.T), 0.5 * (Vf + Vf.T))
    if not np.all(np.isfinite(Lb)):
        raise np.linalg.LinAlgError("non-finite Kalman gain")
    return Ab, Bb, C, Kb, Pb, Lb, Qb, Rb, T, Tq, Vb, Wb


def _spread(Ab, Bb, C, Kb, Lb, Vb, Wb):
    """Stationary covariances of the LQG loop under the genuine noise (scaled): of ``[e; ê⁻]`` and the outputs."""
    n = Ab.shape[0]
    LC = Lb @ C
    I = np.eye(n)
    # ê = LC e + (I − LC) ê⁻ + L v,  ν = −K ê
    Ge = np.hstack([LC, I - LC])
    F = np.block([[Ab - Bb @ Kb @ LC, -Bb @ Kb @ (I - LC)],
                  [(Ab - Bb @ Kb) @ LC, (Ab - Bb @ Kb) @ (I - LC)]])
    G = np.block([[np.eye(n), -Bb @ Kb @ Lb], [np.zeros((n, n)), (Ab - Bb @ Kb) @ Lb]])
    N = scipy.linalg.block_diag(Wb, Vb)
    if np.max(np.abs(np.linalg.eigvals(F))) >= 1:
        return None
    with warnings.catch_warnings():  # an ill-conditioned Lyapunov solve: the result is checked below
        warnings.simplefilter("ignore", scipy.linalg.LinAlgWarning)
        S = scipy.linalg.solve_discrete_lyapunov(F, G @ N @ G.T)
    if not np.all(np.isfinite(S)):
        return None
    return S, Ge


def lqg_design(system: PureFeedbackSystem, cl, residual=None, references: Sequence = (), *,
               flat_map: FlatMap | None = None, dt: float | None = None, bandwidth: float | None = None,
               warn=None) -> ChainDesign:
    """The sampled-data LQG design of the flatness controller (module docstring) for ``system`` with ``residual``
    (``None``: nominal) and closed-loop configuration ``cl`` (its noise, period, ``delay`` and ``bandwidth``).

    The chain ``y^(r) = ν`` of eq. ``flat-controller-gain``, discretised exactly at ``dt``; the gains ``K`` are the
    LQR's, the observer gain ``L`` the steady-state Kalman filter's, in current-estimate form.  ``bandwidth``
    (rad/s; default ``cl.bandwidth``, else the largest that the inputs' headroom admits) fixes ``ω``.  The choices
    and the predicted spreads are in the design's ``info``."""
    s = system
    m, r = s.m, s.r
    q = min(s.observable_depth, r)
    dt = float(dt if dt is not None else cl.dt)
    delay = float(getattr(cl, "delay", 0.0) or 0.0)
    if not 0.0 <= delay < dt:
        raise ValueError(f"closed_loop.delay = {delay:g} s: the computation delay must be in [0, dt = {dt:g}) s")
    fm = flat_map if flat_map is not None else compose(s, residual)
    jets = _points(s, fm, references)
    rows = [row for row in _jacobians(s, residual, fm, jets, dt)
            if all(np.all(np.isfinite(a)) for a in row[:5])]
    if not rows:
        where = "the zero jet (no references given)" if not references else "every point of the references"
        raise ValueError(f"{s.name}: the flat map or the measured derivatives are not finite at {where}; the LQG "
                         "design linearises along the references: pass references away from the singular set")
    n_xp = rows[0][0].shape[1]
    lo, hi = s.plant_input_bounds
    sx = np.asarray(cl.meas_noise_std, float) if len(cl.meas_noise_std) else np.zeros(n_xp)
    su = np.asarray(cl.input_noise_std, float) if len(cl.input_noise_std) else np.zeros(lo.size)
    if sx.shape != (n_xp,) or su.shape != lo.shape:
        raise ValueError(f"noise std shapes {sx.shape}/{su.shape}, expected ({n_xp},)/({lo.size},)")
    V = np.mean([J @ np.diag(sx ** 2) @ J.T for J, *_ in rows], axis=0)
    W = np.mean([Jw @ np.diag(su ** 2) @ Jw.T for _, Jw, *_ in rows], axis=0)
    # common normalisation (the gains do not change when V and W scale together)
    scale = max(float(np.max(np.diag(V))) if V.size else 0.0, float(np.max(np.diag(W))) if W.size else 0.0)
    scale = scale if scale > 0 else 1.0
    Vn, Wn = 0.5 * (V + V.T) / scale, 0.5 * (W + W.T) / scale
    U = np.array([row[4] for row in rows])
    headroom = np.min(np.minimum(hi - U, U - lo), axis=0)
    bounded = np.isfinite(lo) & np.isfinite(hi)
    headroom = np.where(bounded, np.maximum(headroom, 1e-3 * np.where(bounded, hi - lo, 1.0)), np.inf)
    fastest = max(row[5] for row in rows)
    Juz = np.mean([row[2] for row in rows], axis=0)
    Jun = np.mean([row[3] for row in rows], axis=0)
    omega_max = MAX_BANDWIDTH_STEPS / dt
    cap = getattr(cl, "bandwidth_max", None)
    if cap is not None:
        omega_max = min(omega_max, float(cap))
    fixed = bandwidth if bandwidth is not None else getattr(cl, "bandwidth", None)
    below = [GRID_ANCHOR_STEPS / dt * GRID_RATIO ** k for k in range(-8, GRID_POINTS)]
    grid = [float(fixed)] if fixed is not None else [omega_max] + [w for w in below if w < omega_max * (1 - 1e-9)]
    if fixed is not None and not (0 < fixed < np.pi / dt):
        raise ValueError(f"closed_loop.bandwidth = {fixed:g} rad/s: expected 0 < ω < π/dt = {np.pi / dt:.4g}")
    # the floor from the references' frequency (module docstring), at most the grid's upper end
    omega_ref = reference_frequency(jets, m, r) if references else 0.0
    floor = min(REFERENCE_BANDWIDTH_RATIO * omega_ref, omega_max) * (1 - 1e-9) if fixed is None else 0.0
    best, fastest_ok, fallback = None, None, None
    # the bandwidths at or above the floor first; those below it only when none there keeps the headroom
    above = [w for w in grid if w >= floor]
    passes = (above, [w for w in grid if w < floor])
    fixed_speed = getattr(cl, "estimator_speed", None)
    speeds = (float(fixed_speed),) if fixed_speed is not None else ESTIMATOR_SPEEDS
    for omega, speed in ((w, sp) for part in passes for sp in speeds for w in part):
        if best is not None and omega < floor:
            break
        try:
            Ab, Bb, C, Kb, Pb, Lb, Qb, Rb, T, Tq, Vb, Wb = _design_at(m, r, q, dt, omega, Vn, Wn, speed)
        except (ValueError, np.linalg.LinAlgError):  # a Riccati equation too ill-conditioned at this pair
            continue
        # the genuine noise (not the floors), in the plant's units
        sp = _spread(Ab, Bb, C, Kb, Lb, Tq @ V @ Tq, T @ W @ T)
        if sp is None:
            continue
        S, Ge = sp
        Tinv = np.linalg.inv(T)
        # u − u_ref ≈ J_uz ê + J_uν ν,  ê = T⁻¹ ê̄,  ν = −ω^r K̄ ê̄
        Gu = (Juz @ Tinv - omega ** r * Jun @ Kb) @ Ge
        Hu = (Juz @ Tinv - omega ** r * Jun @ Kb) @ Lb
        Su = Gu @ S @ Gu.T + Hu @ (Tq @ V @ Tq) @ Hu.T
        sigma_u = np.sqrt(np.maximum(np.diag(Su), 0.0))
        sigma_y = float(np.sqrt(max(np.trace(S[:m, :m]), 0.0)))
        use = float(np.max(3 * sigma_u / (HEADROOM_FRACTION * headroom))) if sigma_u.size else 0.0
        cand = (omega, speed, Ab, Bb, C, Kb, Pb, Lb, Qb, Rb, T, Tq, sigma_u, sigma_y, use <= 1.0)
        if use <= 1.0 and omega >= floor and (best is None or sigma_y < best[13] * (1 - 1e-9)):
            best = cand
        if use <= 1.0 and (fastest_ok is None or omega > fastest_ok[0] * (1 + 1e-9)
                           or (omega >= fastest_ok[0] * (1 - 1e-9) and sigma_y < fastest_ok[13] * (1 - 1e-9))):
            fastest_ok = cand
        if fallback is None or use < fallback[0]:
            fallback = (use, cand)
    if best is None and fallback is None:
        raise ValueError(f"{s.name}: no stabilising LQG design on the bandwidth grid below {omega_max:.4g} rad/s")
    chosen = best if best is not None else fastest_ok if fastest_ok is not None else fallback[1]
    omega, speed, Ab, Bb, C, Kb, Pb, Lb, Qb, Rb, T, Tq, sigma_u, sigma_y, ok = chosen
    if not ok and fixed is None:
        msg = (f"{s.name}: the noise leaves no input headroom at any bandwidth down to {omega:.3g} rad/s "
               f"(predicted 3σ of the inputs {np.round(3 * sigma_u, 6).tolist()} against the headroom "
               f"{np.round(headroom, 6).tolist()}); the lowest is used")
        (warn or (lambda t: warnings.warn(t, stacklevel=2)))(msg)
    A, B = np.kron(chain_flow(r, dt)[0], np.eye(m)), np.kron(chain_flow(r, dt)[1], np.eye(m))
    K = omega ** r * Kb @ T
    L = np.linalg.inv(T) @ Lb @ Tq
    info = {"bandwidth": omega, "estimator_speed": speed, "estimator_speed_fixed": fixed_speed is not None,
            "bandwidth_max": omega_max,
            "bandwidth_fixed": fixed is not None, "reference_frequency": omega_ref, "bandwidth_floor": floor,
            "headroom_ok": ok, "predicted_input_std": sigma_u.tolist(), "input_headroom": headroom.tolist(),
            "predicted_output_std": sigma_y, "fastest_plant_mode": fastest,
            "estimator_poles": np.abs(np.linalg.eigvals(Ab - Ab @ Lb @ C)).tolist(),
            "controller_poles": np.abs(np.linalg.eigvals(Ab - Bb @ Kb)).tolist(),
            "scaled": {"T": np.diag(T).tolist(), "omega": omega, "Q": Qb.tolist(), "R": Rb.tolist(),
                       "P": Pb.tolist()}}
    if fastest * dt > 2.0:
        msg = (f"{s.name}: the plant's fastest mode ({fastest:.4g} 1/s) is {fastest * dt:.3g} times the control "
               f"rate; the flat chain covers it, but a model error there is not seen between samples")
        (warn or (lambda t: warnings.warn(t, stacklevel=2)))(msg)
    Ki = None
    if getattr(cl, "integral", False):  # ν̄ = −K̄_ι ῑ − K̄ z̄ with ῑ = ω ι: K_ι = ω^(r+1) K̄_ι, K = ω^r K̄ T
        Kib, Kzb = _axis_lqr_integral(r, omega * dt)
        Ki = np.kron(Kib, np.eye(m)) * omega ** (r + 1)
        K = omega ** r * np.kron(Kzb, np.eye(m)) @ T
        info["integral"] = True
    # the LQR weights in the plant's units (ν = ω^r ν̄, z̄ = T z): the same optimiser, for flat-mpc's QP
    Q = omega ** (2 * r) * T @ Qb @ T
    P = omega ** (2 * r) * T @ Pb @ T
    return ChainDesign(m, r, dt, K, A, B, np.eye(r * m)[: q * m], L, kind="lqg", delay=delay, Q=Q, R=Rb, P=P,
                       info=info, Ki=Ki)
