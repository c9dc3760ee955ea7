"""Checkers for a plugin's model: regularity (the paper's Assumption 2) and consistency (Assumption 3).

* Regularity: ``det D_{x_{i+1}} f̄_i ≠ 0`` (``i < r``) and ``det D_u f̄_r ≠ 0``; per block the
  smallest ``|det|`` and the largest condition number over a set of points, with
  the points where it fails.
* Consistency: ``h_k(x_1 … x_k, f̄_k(x_1 … x_{k+1})) = x_{k+1}`` (eq. ``defn-of-g``); per map the
  largest error, so that a wrong ``h_k`` is caught before training.

Both take points of the pure-feedback coordinates ``[x; u]`` (``(N, n+m)``), for
example sampled from a named box with :func:`sample_region`.  The *singular
set* is summarised by the coordinates that separate failing from passing
points (for the quadrotor: ``F ≤ 0``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from pydantic import BaseModel

from .system import PureFeedbackSystem


class BlockRegularity(BaseModel):
    """Assumption 2 for one block ``i``: ``D_{x_{i+1}} f̄_i`` (``x_{r+1} = u``) over the points."""

    block: int
    wrt: str
    min_abs_det: float
    max_cond: float
    n_points: int
    n_singular: int


class MapConsistency(BaseModel):
    """Assumption 3 for one map ``h_k``: ``max ‖h_k(x_1 … x_k, f̄_k(…)) − x_{k+1}‖`` over the points."""

    k: int
    max_error: float
    worst_point: list[float]
    n_points: int
    n_failed: int


class CheckReport(BaseModel):
    """Regularity and consistency over a set of points, and a description of where they fail."""

    system: str
    n_points: int
    coordinates: list[str]
    regularity: list[BlockRegularity]
    consistency: list[MapConsistency]
    n_failed: int
    failing_examples: list[list[float]]
    singular_set: list[str]

    @property
    def ok(self) -> bool:
        """True when every point passes Assumptions 2 and 3."""
        return self.n_failed == 0


def sample_region(system: PureFeedbackSystem, box: dict[str, tuple[float, float]], n: int, seed: int = 0,
                  include_corners: bool = True) -> np.ndarray:
    """``n`` points uniform in a box over the named coordinates ``[x; u]``; every coordinate needs a range.

    With ``include_corners`` the box's lower and upper faces of each coordinate
    are also hit (a coordinate at each of its bounds), where singularities often sit.
    """
    names = system.coordinate_names
    missing = [c for c in names if c not in box]
    unknown = [c for c in box if c not in names]
    if unknown:
        raise KeyError(f"unknown coordinates {unknown} for system {system.name}; known: {names}")
    if missing:
        raise KeyError(f"the region of system {system.name} gives no range for {missing}")
    lo = np.array([box[c][0] for c in names], float)
    hi = np.array([box[c][1] for c in names], float)
    bad = [names[i] for i in np.flatnonzero(lo > hi)]
    if bad:
        raise ValueError(f"region: lower bound above upper bound for {bad}")
    rng = np.random.default_rng(seed)
    P = rng.uniform(lo, hi, size=(n, lo.size))
    if include_corners:
        extra = []
        for j in range(lo.size):
            for b in (lo[j], hi[j]):
                p = rng.uniform(lo, hi)
                p[j] = b
                extra.append(p)
        P = np.vstack([P, np.array(extra)])
    return P


def _block_functions(system: PureFeedbackSystem):
    xs, xu = system.symbols()
    jac, cons = [], []
    for i in range(1, system.r + 1):
        fi = system.f_bar[i - 1](xs[: i + 1])
        jac.append(ca.Function(f"D{i}", [xu], [ca.jacobian(fi, xs[i])]))
        hk = system.h[i - 1](xs[:i], fi)
        cons.append(ca.Function(f"c{i}", [xu], [hk - xs[i]]))
    return jac, cons


def check_model(system: PureFeedbackSystem, points: np.ndarray, det_tol: float = 1e-9, cond_tol: float = 1e9,
                cons_tol: float = 1e-8, n_examples: int = 5) -> CheckReport:
    """Check Assumptions 2 and 3 of ``system`` on ``points`` (rows ``[x; u]``) and summarise the singular set.

    A point fails regularity where ``|det| ≤ det_tol``, ``cond ≥ cond_tol`` or the Jacobian is
    not finite, and fails consistency where the error exceeds ``cons_tol (1 + ‖x_{k+1}‖)``.
    """
    P = np.atleast_2d(np.asarray(points, float))
    n_tot = system.n + system.m
    if P.shape[1] != n_tot:
        raise ValueError(f"points have {P.shape[1]} coordinates, expected n + m = {n_tot} ({system.coordinate_names})")
    N, m = P.shape[0], system.m
    jac, cons = _block_functions(system)
    fail = np.zeros(N, bool)
    reg, con = [], []
    names = system.coordinate_names
    for i in range(1, system.r + 1):
        J = np.asarray(jac[i - 1].map(N)(P.T)).reshape(m, N, m).transpose(1, 0, 2)
        finite = np.all(np.isfinite(J), axis=(1, 2))
        det = np.full(N, np.nan)
        cond = np.full(N, np.inf)
        det[finite] = np.linalg.det(J[finite])
        with np.errstate(all="ignore"):
            cond[finite] = np.linalg.cond(J[finite])
        sing = ~finite | (np.abs(det) <= det_tol) | ~(cond < cond_tol)
        fail |= sing
        reg.append(BlockRegularity(
            block=i, wrt=f"x_{i + 1}" if i < system.r else "u",
            min_abs_det=float(np.nanmin(np.abs(det))) if finite.any() else float("nan"),
            max_cond=float(np.max(cond)), n_points=N, n_singular=int(sing.sum())))
        E = np.asarray(cons[i - 1].map(N)(P.T)).T
        target = P[:, i * m : (i + 1) * m]
        err = np.linalg.norm(E, axis=1)
        err[~np.isfinite(err)] = np.inf
        bad = err > cons_tol * (1 + np.linalg.norm(target, axis=1))
        fail |= bad
        w = int(np.argmax(err))
        con.append(MapConsistency(k=i, max_error=float(err[w]), worst_point=P[w].tolist(), n_points=N,
                                  n_failed=int(bad.sum())))
    return CheckReport(system=system.name, n_points=N, coordinates=names, regularity=reg, consistency=con,
                       n_failed=int(fail.sum()), failing_examples=P[fail][:n_examples].tolist(),
                       singular_set=describe_failures(P, fail, names))


def describe_failures(P: np.ndarray, fail: np.ndarray, names: list[str]) -> list[str]:
    """Coordinates that separate failing from passing points, as ``name ≤ value`` / ``name ≥ value`` statements."""
    if not fail.any():
        return []
    if fail.all():
        return ["every point checked fails"]
    out = []
    for j, name in enumerate(names):
        f, p = P[fail, j], P[~fail, j]
        if f.max() < p.min():
            out.append(f"{name} <= {f.max():.6g}  (all passing points have {name} >= {p.min():.6g})")
        elif f.min() > p.max():
            out.append(f"{name} >= {f.min():.6g}  (all passing points have {name} <= {p.max():.6g})")
    if not out:
        out.append("no single coordinate separates failing from passing points; see the failing examples")
    return out
