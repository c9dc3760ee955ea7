"""The composer checks of flatres' registry-wide tests, with thresholds relative to the system's own sizes.

Two tests of every registered system show that the composer (Theorem 3) uses the residual: the flat map
of ``f̄ + Δ̂`` reproduces a simulated trajectory of ``f̄ + Δ̂`` (:func:`composer_vs_finite_differences`) and
its feed-forward reproduces the reference on ``f̄ + Δ̂`` (:func:`round_trip_against_nominal`), while the
nominal map does not — so that each test can fail.  Whether "does not" is visible depends on the
system's numbers: a residual of a fixed size (say ``0.05`` in units of ``ẋ``) changes the torque of a
joint with an inertia of ``1e-6`` kg m² by ``5e-8`` N m, far below any absolute threshold.  So here

* the **scale of every coordinate** is the plugin's own ``check_region`` (:func:`coordinate_scales`):
  errors are relative to ``|value| + 0.1 · scale`` instead of ``1 + |value|``;
* the **residual** (:func:`relative_residual`) reads its inputs normalised by the region and gives
  outputs of :data:`RESIDUAL_SIZE` times the size of each block ``f̄_k`` on the region;
* "the residual matters" means that the nominal map misses by at least :data:`MATTERS` times the
  tolerance that the residual's own map must meet.

A system in other units (:func:`flatres.testing.scaling.scaled_system`, a 100 times smaller input, say)
then gives the same verdicts, numbers and all.  Each check returns a :class:`ResidualCheck`; its
:meth:`~ResidualCheck.require` raises :class:`~flatres.testing.properties.Violation` with the numbers.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..angles import wrap
from ..flatmap import compose
from ..residual import NeuralResidual, ResidualStructure, periodic_inputs
from ..simulate import rollout_staged
from ..system import PureFeedbackSystem

Box = Mapping[str, tuple[float, float]]

#: the relative residual's output size, as a fraction of each block's size ``|f̄_k|`` on the region
RESIDUAL_SIZE = 0.005
#: the fraction of a coordinate's region scale below which its size is not resolved (the ``0.1`` above)
FLOOR = 0.1
#: the nominal map must miss by this many times the tolerance of the residual's own map
MATTERS = 10.0
#: tolerances of the finite-difference check: states and inputs, relative
FD_STATE_TOL, FD_INPUT_TOL = 1e-5, 1e-4
#: tolerance of the round trip, relative to the flat output's scale, and the nominal drift it must see
ROUND_TRIP_TOL = 1e-6
ROUND_TRIP_MATTERS = 1e3
#: the round trip's RK4 step: at most this (s), and at most this fraction of the system's fastest time scale
ROUND_TRIP_DT, ROUND_TRIP_FRACTION = 0.01, 0.05


@dataclass(frozen=True)
class ResidualCheck:
    """The outcome of a check: what the residual's flat map leaves (``error``) against its ``tolerance``, what the
    nominal map leaves (``nominal_error``) against ``required``; all relative to the system's sizes."""

    name: str
    error: float
    tolerance: float
    nominal_error: float
    required: float
    detail: str = ""

    @property
    def ok(self) -> bool:
        """The residual's map meets its tolerance and the nominal map misses by at least ``required``."""
        return bool(self.error < self.tolerance and self.nominal_error > self.required)

    def require(self) -> ResidualCheck:
        """``self`` when :attr:`ok`, else raise :class:`~flatres.testing.properties.Violation` with the numbers."""
        from .properties import Violation

        if self.error >= self.tolerance or not np.isfinite(self.error):
            raise Violation(f"{self.name}: the flat map of f̄ + Δ̂ misses by {self.error:.3g} (relative), tolerance "
                            f"{self.tolerance:.3g}{'; ' + self.detail if self.detail else ''}")
        if not self.nominal_error > self.required:
            raise Violation(f"{self.name}: the nominal map misses by only {self.nominal_error:.3g} (relative), "
                            f"not above {self.required:.3g}: the residual does not matter, so the check cannot fail"
                            f"{'; ' + self.detail if self.detail else ''}")
        return self


def coordinate_scales(system: PureFeedbackSystem, box: Box) -> np.ndarray:
    """The size of every coordinate ``[x; u]`` (:attr:`~flatres.system.PureFeedbackSystem.coordinate_names`) on the
    region: ``max(|low|, |high|)`` of its range in ``box`` (a plugin's ``check_region``)."""
    names = system.coordinate_names
    missing = [c for c in names if c not in box]
    if missing:
        raise KeyError(f"the region of {system.name} gives no range for {missing}")
    s = np.array([max(abs(float(box[c][0])), abs(float(box[c][1]))) for c in names])
    if not np.all(np.isfinite(s) & (s > 0)):
        bad = [c for c, v in zip(names, s) if not (np.isfinite(v) and v > 0)]
        raise ValueError(f"the region of {system.name} gives {bad} no finite non-zero size")
    return s


def block_sizes(system: PureFeedbackSystem, box: Box, n: int = 256, seed: int = 0) -> np.ndarray:
    """The size of each entry of ``f̄(x, u)`` on the region (root mean square over ``n`` points of ``box``), with a
    floor of ``1e-3`` of its block's largest entry: the unit of ``ẋ`` that a residual of the system is measured in."""
    from ..regularity import sample_region

    P = sample_region(system, dict(box), n, seed=seed, include_corners=False)
    f = system.dynamics(None)
    n_x = system.n
    F = np.asarray(f.map(P.shape[0])(P[:, :n_x].T, P[:, n_x:].T)).T
    F = F[np.all(np.isfinite(F), axis=1)]
    rms = np.sqrt(np.mean(F**2, axis=0)) if F.size else np.ones(n_x)
    m = system.m
    out = rms.copy()
    for k in range(system.r):
        blk = rms[k * m : (k + 1) * m]
        top = float(blk.max()) if blk.size and blk.max() > 0 else 1.0
        out[k * m : (k + 1) * m] = np.maximum(blk, 1e-3 * top)
    return out


def relative_residual(system: PureFeedbackSystem, box: Box, seed: int = 0, size: float = RESIDUAL_SIZE,
                      hidden=(8,)) -> NeuralResidual:
    """A random full lower-triangular residual (block ``i`` reads ``x_1 … x_i``, Definition 1) whose inputs are
    normalised by ``box`` and whose outputs are ``size`` times the system's own ``|f̄_i|`` on it
    (:func:`block_sizes`), the system's angles through ``(cos, sin)`` features as the trainer builds them."""
    import torch

    structure = ResidualStructure(r=system.r, blocks={i: tuple(range(1, i + 1)) for i in range(1, system.r + 1)})
    torch.manual_seed(seed)
    res = NeuralResidual(structure, system.m, list(hidden), "tanh", periodic_inputs(system, structure))
    res.module.double()
    rng = np.random.default_rng(seed)
    names = system.state_names
    lo = np.array([box[c][0] for c in names], float)
    hi = np.array([box[c][1] for c in names], float)
    centre, half = 0.5 * (lo + hi), np.where(hi > lo, 0.5 * (hi - lo), np.maximum(np.abs(hi), 1.0))
    out_size = size * block_sizes(system, box)
    m = system.m
    for i, deps in structure.blocks.items():
        blk = res.module[str(i)]
        per = getattr(blk, "periodic", {}) or {}
        mean, std = [], []
        for a, col in enumerate((j - 1) * m + c for j in deps for c in range(m)):
            if a in per:  # (cos, sin) features: already of size 1
                mean += [0.0, 0.0]
                std += [1.0, 1.0]
            else:
                mean.append(centre[col] + rng.normal(0, 0.1) * half[col])
                std.append(rng.uniform(0.5, 2.0) * half[col])
        s_out = out_size[(i - 1) * m : i * m]
        blk.set_normalisation(mean, std, rng.normal(0, 1.0, m) * s_out, s_out)
    res.name = f"relative residual (seed {seed}, {size:g} of |f̄| on the region)"
    return res


def fornberg_weights(z: float, x: np.ndarray, order: int) -> np.ndarray:
    """Finite-difference weights for the derivatives ``0 … order`` at ``z`` on the nodes ``x`` (Fornberg's
    recursion): ``W[:, k] @ f(x) ≈ f^(k)(z)``."""
    n = len(x)
    c = np.zeros((n, order + 1))
    c1, c4 = 1.0, x[0] - z
    c[0, 0] = 1.0
    for i in range(1, n):
        mn, c2, c5, c4 = min(i, order), 1.0, c4, x[i] - z
        for j in range(i):
            c3 = x[i] - x[j]
            c2 *= c3
            if j == i - 1:
                for k in range(mn, 0, -1):
                    c[i, k] = c1 * (k * c[i - 1, k - 1] - c5 * c[i - 1, k]) / c2
                c[i, 0] = -c1 * c5 * c[i - 1, 0] / c2
            for k in range(mn, 0, -1):
                c[j, k] = (c4 * c[j, k] - k * c[j, k - 1]) / c3
            c[j, 0] = c4 * c[j, 0] / c3
        c1 = c2
    return c


#: the finite-difference stencil's spacing: at most this (s), and at most this fraction of the system's fastest time
#: scale ``1 / max |λ(∂f̂/∂x)|`` along the reference, so that a stiff or fast system (a joint spring at 87 rad/s) is
#: resolved as a slow one is
STENCIL_SPACING, STENCIL_FRACTION = 0.025, 0.15


def reference_rate(reference, order: int, n: int = 201) -> float:
    """How fast the reference moves: ``max_k max_t ‖y^(k+1)‖ / max_t ‖y^(k)‖`` over ``k < order`` (``2π/P`` for a
    sinusoid of period ``P``), from its jet on ``n`` points; derivatives that vanish along it are left out."""
    t = np.linspace(0.0, reference.duration, n)
    m = reference.m
    J = reference.jet(t, order)
    size = [float(np.max(np.linalg.norm(J[:, k * m : (k + 1) * m], axis=1))) for k in range(order + 1)]
    top = max(size) if size else 0.0
    rates = [size[k + 1] / size[k] for k in range(order) if size[k] > 1e-12 * max(top, 1e-300)]
    return float(max(rates)) if rates else 0.0


def fastest_rate(system: PureFeedbackSystem, reference, residual, n: int = 21) -> float:
    """The inverse of the fastest time scale of a check: ``max |λ(∂f̂/∂x)|`` of ``f̄ + Δ̂`` at ``n`` states of the
    reference's flat map (Theorem 3; 0 for a chain of integrators), or how fast the reference itself moves
    (:func:`reference_rate`), whichever is larger."""
    from ..integration import local_stiffness

    fm = compose(system, residual)
    t = np.linspace(0.0, reference.duration, n)
    x, u = fm.state_and_input(reference.jet(t, system.r))
    rho = float(local_stiffness(system.dynamics(residual), x, u).rho)
    return max(rho, reference_rate(reference, system.r))


def stencil_spacing(system: PureFeedbackSystem, reference, residual) -> float:
    """The spacing of :func:`composer_vs_finite_differences`'s stencil: :data:`STENCIL_SPACING`, or
    :data:`STENCIL_FRACTION` of the fastest time scale (:func:`fastest_rate`) if that is shorter."""
    rho = fastest_rate(system, reference, residual)
    return float(min(STENCIL_SPACING, STENCIL_FRACTION / rho)) if rho > 0 else STENCIL_SPACING


def composer_vs_finite_differences(system: PureFeedbackSystem, reference, residual, box: Box) -> ResidualCheck:
    """Simulate ``f̄ + Δ̂`` from ``Φ̂(jet_ref(0))`` under a smooth input ``u(t) = u_0 + a sin 2t + b t`` (``a``, ``b``
    2 % and 1 % of the input's size) with RK4 steps of ``h / 25``; the jet of ``y`` at ``t = 12 h`` from finite
    differences (13 points ``h`` apart, ``h`` = 25 ms or shorter for a fast system: :func:`stencil_spacing`), fed
    to ``Φ̂`` and ``Ψ̂`` (Theorem 3), must give back the simulated state and input, and ``Ψ̄`` of the nominal map
    must not."""
    s = system
    sc = coordinate_scales(s, box)
    sx, su = sc[: s.n], sc[s.n :]
    fm = compose(s, residual)
    x0, u0 = (np.asarray(v, float).ravel() for v in fm.flat(reference.jet(0.0, s.r)[0]))
    f = s.dynamics(residual)
    u_size = np.abs(u0) + FLOOR * su
    a, b = 0.02 * u_size, 0.01 * u_size

    def u_of(t):
        return u0 + a * np.sin(2 * t) + b * t

    h = stencil_spacing(s, reference, residual)
    dt, K = h / 25, 600  # 25 RK4 steps between the stencil's points, the stencil around step 300
    ts = (dt * np.arange(K)[:, None] + np.array([0, dt / 2, dt])[None, :]).ravel()
    U = np.array([u_of(t) for t in ts]).reshape(K, 3, -1)
    X = rollout_staged(f, dt, x0, U)
    m, r = s.m, s.r
    k0, step = 300, 25
    idx = k0 + step * np.arange(-6, 7)
    W = fornberg_weights(0.0, dt * (idx - k0), r)
    jet = np.concatenate([W[:, k] @ X[idx, :m] for k in range(r + 1)])
    x_fd, u_fd = (np.asarray(v, float).ravel() for v in fm.flat(jet))
    u_true = u_of(dt * k0)
    px, pu = s.periods(s.state_names), s.periods(list(s.input_names))  # angles compared modulo their period
    ex = np.abs(wrap((x_fd - X[k0])[None], px)[0]) / (np.abs(X[k0]) + FLOOR * sx)
    eu = np.abs(wrap((u_fd - u_true)[None], pu)[0]) / u_size
    un = np.asarray(compose(s, None).flat(jet)[1], float).ravel()
    en = float(np.max(np.abs(wrap((un - u_true)[None], pu)[0]) / u_size))
    en = en if np.isfinite(en) else float("inf")  # the nominal map fails outright: the residual matters
    # one tolerance for both parts: the state's error is compared in units of its own tolerance
    err = float(max(ex.max() * FD_INPUT_TOL / FD_STATE_TOL, eu.max()))
    j = int(np.argmax(eu))
    detail = (f"state error {ex.max():.3g} (tolerance {FD_STATE_TOL:g}, worst {s.state_names[int(np.argmax(ex))]}), "
              f"input error {eu.max():.3g} (worst {s.input_names[j]}), relative to |value| + {FLOOR:g} × the "
              "check region's size")
    return ResidualCheck("composer against finite differences of a simulated trajectory", err, FD_INPUT_TOL, en,
                         MATTERS * FD_INPUT_TOL, detail)


def round_trip_against_nominal(system: PureFeedbackSystem, reference, residual, box: Box,
                               dt: float | None = None) -> ResidualCheck:
    """From ``Φ̂(jet_ref(0))``, applying ``Ψ̂(jet_ref(t))`` at the RK4 stage times on ``f̄ + Δ̂`` reproduces
    ``y_ref(t)`` (Theorem 3) within :data:`ROUND_TRIP_TOL` of the flat output's scale; the nominal map's
    feed-forward on ``f̄ + Δ̂`` drifts by more than :data:`ROUND_TRIP_MATTERS` times that at the end.  The RK4
    step ``dt`` is 10 ms, or :data:`ROUND_TRIP_FRACTION` of the system's fastest time scale if that is shorter
    (:func:`fastest_rate`), rounded to whole steps of the reference."""
    s = system
    y_scale = float(np.linalg.norm(coordinate_scales(s, box)[: s.m]))
    fm = compose(s, residual)
    if dt is None:
        rho = fastest_rate(s, reference, residual)
        dt = min(ROUND_TRIP_DT, ROUND_TRIP_FRACTION / rho) if rho > 0 else ROUND_TRIP_DT
    K = max(1, int(math.ceil(reference.duration / dt - 1e-9)))
    dt = reference.duration / K
    ts = (dt * np.arange(K)[:, None] + np.array([0, dt / 2, dt])[None, :]).ravel()
    jets = reference.jet(ts, s.r)
    f = s.dynamics(residual)
    x, u = fm.state_and_input(jets)
    X = rollout_staged(f, dt, x[0], u.reshape(K, 3, -1))
    yref = reference.jet(dt * np.arange(1, K + 1), 0)
    err = float(np.max(np.linalg.norm(X[1:, : s.m] - yref, axis=1))) / y_scale
    xn, un = compose(s, None).state_and_input(jets)
    Xn = rollout_staged(f, dt, xn[0], un.reshape(K, 3, -1))
    drift = float(np.linalg.norm(Xn[-1, : s.m] - yref[-1])) / y_scale
    drift = drift if np.isfinite(drift) else float("inf")  # the nominal feed-forward diverges: the residual matters
    return ResidualCheck("round trip of the reference", err, ROUND_TRIP_TOL, drift,
                         ROUND_TRIP_MATTERS * ROUND_TRIP_TOL,
                         f"relative to the flat output's scale {y_scale:.3g} on the check region")


__all__ = ["FLOOR", "MATTERS", "RESIDUAL_SIZE", "ResidualCheck", "block_sizes", "composer_vs_finite_differences",
           "coordinate_scales", "fornberg_weights", "relative_residual", "round_trip_against_nominal",
           "fastest_rate", "reference_rate", "stencil_spacing"]
