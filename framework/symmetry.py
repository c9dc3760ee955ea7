"""Symmetries of the plant, and the data augmentation they allow.

A symmetry is a group ``{g_α}`` acting on the plant view, ``(x_p, u_p) ↦ (g_α·x_p, g_α·u_p)``, that maps every
trajectory of the plant to a trajectory of the plant: ``f_p(g_α x_p, g_α u_p) = D_x(g_α x_p) f_p(x_p, u_p)``
(equivariance of the vector field).  A quadrotor's is the rotation about the world vertical (gravity is vertical,
the aerodynamics act in the body frame); a wheeled robot's the planar translations and rotations.  A residual
``Δ = f − f̄`` inherits it when both the real plant and the nominal model have it.

The learned residual of Section 5 is fitted by least squares over the data, so it is only as symmetric as the
flights are: with a few dozen flights a network picks up a dependence on the heading of the velocity that the
physics does not have, and reproduces it as an oscillation on a circle.  :func:`augment` adds, for every recorded
trajectory, ``TrainConfig.augment`` images ``g_α τ`` under random group elements (the same element for a whole
trajectory, so that its finite differences stay those of a trajectory of the plant).  The loss eq. ``loss-fn`` is
unchanged; it is summed over the images.

Each action is written once, as a CasADi expression (:class:`Symmetry`); the augmentation evaluates it
numerically, and :func:`model_equivariance_error` differentiates it to check the nominal model's vector field.
:func:`plant_equivariance_error` checks the real plant (CasADi or external) over one held step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import casadi as ca
import numpy as np

from .errors import UsageError

__all__ = ["Symmetry", "augment", "model_equivariance_error", "plant_equivariance_error"]


@dataclass(frozen=True)
class Symmetry:
    """A group ``{g_α}`` of the plant view (module docstring): ``state(x_p, α)`` and ``input(u_p, α)`` return
    ``g_α·x_p`` and ``g_α·u_p`` as CasADi expressions of the symbols ``x_p``, ``u_p`` and the scalar ``α``
    (``input=None``: the input is invariant).  ``α`` is drawn uniformly from ``[low, high]``, or from ``values``
    when given (a finite group: a reflection is ``values=(0, 1)`` with ``x ↦ (1 − 2α) x``).  ``reason`` says why
    the real plant has it; the framework checks the nominal model's vector field
    (:func:`model_equivariance_error`) and the real plant's step (:func:`plant_equivariance_error`)."""

    name: str
    state: Callable
    input: Callable | None = None
    low: float = -math.pi
    high: float = math.pi
    values: tuple[float, ...] | None = None
    reason: str = ""

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise ValueError(f"symmetry: expected a name, got {self.name!r}")
        if self.values is not None:
            if len(self.values) < 2 or not all(math.isfinite(float(v)) for v in self.values):
                raise ValueError(f"symmetry {self.name}: values must be at least two finite group parameters, "
                                 f"got {self.values!r}")
        elif not (math.isfinite(self.low) and math.isfinite(self.high) and self.low < self.high):
            raise ValueError(f"symmetry {self.name}: expected finite low < high, got [{self.low}, {self.high}]")

    def functions(self, n_x: int, n_u: int) -> tuple[ca.Function, ca.Function]:
        """``(x_p, α) ↦ g_α x_p`` and ``(u_p, α) ↦ g_α u_p`` as CasADi Functions (SX)."""
        x, u, a = ca.SX.sym("x_p", n_x), ca.SX.sym("u_p", n_u), ca.SX.sym("alpha")
        gx = ca.vertcat(self.state(x, a))
        gu = u if self.input is None else ca.vertcat(self.input(u, a))
        for what, e, n in (("state", gx, n_x), ("input", gu, n_u)):
            if e.shape != (n, 1):
                raise ValueError(f"symmetry {self.name}: its {what} action returns shape {e.shape}, the plant "
                                 f"view's {what} has {n} entries")
        return (ca.Function("symmetry_x", [x, a], [gx], ["x_p", "alpha"], ["gx_p"]),
                ca.Function("symmetry_u", [u, a], [gu], ["u_p", "alpha"], ["gu_p"]))

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` group parameters ``α``: uniform on ``[low, high]``, or drawn from ``values``."""
        if self.values is not None:
            return rng.choice(np.asarray(self.values, float), size=n)
        return rng.uniform(self.low, self.high, size=n)


def _act(fx: ca.Function, fu: ca.Function, x: np.ndarray, u: np.ndarray, a: float) -> tuple[np.ndarray, np.ndarray]:
    """``(g_α x_k, g_α u_k)`` for every row of a trajectory's states ``(T+1, n_x)`` and inputs ``(T, n_u)``."""
    gx = np.asarray(fx.map(x.shape[0])(x.T, a)).T if x.shape[0] else x.copy()
    gu = np.asarray(fu.map(u.shape[0])(u.T, a)).T if u.shape[0] else u.copy()
    return gx, gu


def augment(data, symmetries: Sequence[Symmetry], copies: int, seed: int, system: str = "the system"):
    """The data of Section 5 with ``copies`` images ``g τ`` of every trajectory ``τ`` appended (module docstring):
    ``g`` composes one random element of each symmetry, the same for the whole trajectory; deterministic for a
    given ``seed``.  ``copies = 0`` returns ``data`` itself.  Refuses ``copies > 0`` when ``symmetries`` is empty."""
    from .data import Dataset, Trajectory

    if copies == 0:
        return data
    if not symmetries:
        raise UsageError(f"train.augment = {copies}: {system} declares no symmetry to augment the data with "
                         "(PureFeedbackSystem.symmetries); set train.augment = 0")
    trajs = data.trajectories
    n_x, n_u = trajs[0].x.shape[1], trajs[0].u.shape[1]
    fns = [s.functions(n_x, n_u) for s in symmetries]
    rng = np.random.default_rng([int(seed), 0x5E77])
    out = list(trajs)
    for k in range(copies):
        for tr in trajs:
            x, u = tr.x, tr.u
            for s, (fx, fu) in zip(symmetries, fns):
                x, u = _act(fx, fu, x, u, float(s.sample(rng, 1)[0]))
            out.append(Trajectory(tr.t, x, u, name=f"{tr.name}~{k + 1}"))
    meta = dict(data.meta)
    meta["augmented"] = {"copies": int(copies), "symmetries": [s.name for s in symmetries]}
    return Dataset.from_trajectories(out, meta, state_names=data.state_names, input_names=data.input_names,
                                     units=data.units)


def model_equivariance_error(f_p: ca.Function, symmetry: Symmetry, X: np.ndarray, U: np.ndarray,
                             alphas: np.ndarray) -> float:
    """``max ‖f_p(g_α x, g_α u) − D_x(g_α x) f_p(x, u)‖_∞ / (1 + ‖f_p(x, u)‖_∞)`` over the points ``(X[j], U[j])``
    and group parameters ``alphas[j]``: zero (to rounding) when the vector field ``f_p`` is equivariant
    (module docstring); ``D_x(g_α x)`` by CasADi."""
    n_x, n_u = f_p.size1_in(0), f_p.size1_in(1)
    fx, fu = symmetry.functions(n_x, n_u)
    x, u, a = ca.SX.sym("x", n_x), ca.SX.sym("u", n_u), ca.SX.sym("a")
    gx = fx(x, a)
    f = f_p(x, u)
    gap = f_p(gx, fu(u, a)) - ca.mtimes(ca.jacobian(gx, x), f)
    fn = ca.Function("equivariance", [x, u, a], [ca.norm_inf(gap) / (1 + ca.norm_inf(f))])
    vals = np.asarray(fn.map(X.shape[0])(np.asarray(X, float).T, np.asarray(U, float).T,
                                          np.asarray(alphas, float).reshape(1, -1))).ravel()
    return float(np.max(vals)) if vals.size else 0.0


def plant_equivariance_error(step, symmetry: Symmetry, X: np.ndarray, U: np.ndarray, alphas: np.ndarray,
                             periods: Sequence[float | None] | None = None) -> float:
    """``max ‖step(g_α x, g_α u) − g_α step(x, u)‖_∞ / (1 + ‖step(x, u) − x‖_∞)`` over the points: the real plant's
    held step (a CasADi Function or :class:`flatres.plant.ExternalStep`, ``(x_p, u_p) ↦ x_p⁺``) commutes with the
    symmetry to this relative accuracy (zero to the integrator's accuracy when it has it).  ``periods`` (one per
    state entry, ``None`` for a coordinate that is not an angle) wraps the difference of angles."""
    X, U = np.asarray(X, float), np.asarray(U, float)
    fx, fu = symmetry.functions(X.shape[1], U.shape[1])
    per = np.array([np.nan if p is None else float(p) for p in (periods or [None] * X.shape[1])])
    wrap = np.isfinite(per)
    worst = 0.0
    for x, u, a in zip(X, U, np.asarray(alphas, float)):
        nxt = np.asarray(step(x, u)).ravel()
        g_nxt = np.asarray(fx(nxt, a)).ravel()
        nxt_g = np.asarray(step(np.asarray(fx(x, a)).ravel(), np.asarray(fu(u, a)).ravel())).ravel()
        d = nxt_g - g_nxt
        d[wrap] = (d[wrap] + per[wrap] / 2) % per[wrap] - per[wrap] / 2
        worst = max(worst, float(np.max(np.abs(d)) / (1 + np.max(np.abs(nxt - x)))))
    return worst
