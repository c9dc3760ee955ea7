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

from .angles import wrap
from .system import PureFeedbackSystem


class BlockRegularity(BaseModel):
    """Assumption 2 for one block ``i``: ``D_{x_{i+1}} f̄_i`` (``x_{r+1} = u``) over the points;
    ``singular_set``: the conditions that describe where this block is singular."""

    block: int
    wrt: str
    min_abs_det: float
    max_cond: float
    n_points: int
    n_singular: int
    singular_set: list[str] = []


class MapConsistency(BaseModel):
    """Assumption 3 for one map ``h_k``: ``max ‖h_k(x_1 … x_k, f̄_k(…)) − x_{k+1}‖`` over the points
    (angle coordinates compared modulo their period); ``failed_where``: where it fails."""

    k: int
    max_error: float
    worst_point: list[float]
    n_points: int
    n_failed: int
    failed_where: list[str] = []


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
                  include_corners: bool = True, n_special: int = 4) -> np.ndarray:
    """``n`` points uniform in a box over the named coordinates ``[x; u]``; every coordinate needs a range.

    With ``include_corners``, ``n_special`` further points put each coordinate on each face of the box
    (at its lower and at its upper bound, the others uniform) and, where its range contains 0 inside,
    at 0, and ``n_special`` points sit on each declared singular set
    (``PureFeedbackSystem.singular_sets``) that meets the box: singularities often sit on faces, at a
    zero, or on both sides of one, where uniform sampling never lands.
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
    bad = [names[i] for i in np.flatnonzero(~(lo <= hi))]
    if bad:
        raise ValueError(f"region: lower bound above upper bound (or not a number) for {bad}")
    if n < 0:
        raise ValueError(f"number of points must be >= 0, got {n}")
    rng = np.random.default_rng(seed)
    P = rng.uniform(lo, hi, size=(n, lo.size))
    if include_corners:
        extra = []
        for j in range(lo.size):
            special = [lo[j], hi[j]] + ([0.0] if lo[j] < 0 < hi[j] else [])
            for b in special:
                for _ in range(n_special):
                    p = rng.uniform(lo, hi)
                    p[j] = b
                    extra.append(p)
        for sset in system.singular_sets:
            if all(lo[names.index(c)] <= v <= hi[names.index(c)] for c, v in sset.where.items()):
                for _ in range(n_special):
                    p = rng.uniform(lo, hi)
                    for c, v in sset.where.items():
                        p[names.index(c)] = v
                    extra.append(p)
        if extra:
            P = np.vstack([P, np.array(extra)])
    return P


_BLOCK_FUNCTIONS: dict[int, tuple] = {}


def _block_functions(system: PureFeedbackSystem):
    hit = _BLOCK_FUNCTIONS.get(id(system))
    if hit is not None and hit[0] is system:
        return hit[1]
    out = _make_block_functions(system)
    if len(_BLOCK_FUNCTIONS) >= 64:  # a small cache: the systems of the last few builds
        _BLOCK_FUNCTIONS.pop(next(iter(_BLOCK_FUNCTIONS)))
    _BLOCK_FUNCTIONS[id(system)] = (system, out)
    return out


def _make_block_functions(system: PureFeedbackSystem):
    xs, xu = system.symbols()
    jac, cons = [], []
    for i in range(1, system.r + 1):
        fi = system.f_bar[i - 1](xs[: i + 1])
        jac.append(ca.Function(f"D{i}", [xu], [ca.jacobian(fi, xs[i])]))
        hk = system.h[i - 1](xs[:i], fi)
        cons.append(ca.Function(f"c{i}", [xu], [hk - xs[i]]))
    return jac, cons


def pointwise(system: PureFeedbackSystem, points: np.ndarray, det_tol: float = 1e-9, cond_tol: float = 1e9,
              cons_tol: float = 1e-8) -> list[dict[str, np.ndarray]]:
    """Assumptions 2 and 3 at every point (rows ``[x; u]``), per block ``i = 1 … r``.

    Each entry holds ``det``, ``cond`` of ``D_{x_{i+1}} f̄_i``, ``singular`` (``|det| ≤ det_tol``,
    ``cond ≥ cond_tol`` or not finite), the consistency error ``error`` of ``h_i`` (angle
    coordinates modulo their period) and ``inconsistent`` (``error > cons_tol (1 + ‖x_{i+1}‖)``).
    """
    P = np.atleast_2d(np.asarray(points, float))
    n_tot = system.n + system.m
    if P.shape[1] != n_tot:
        raise ValueError(f"points have {P.shape[1]} coordinates, expected n + m = {n_tot} ({system.coordinate_names})")
    N, m = P.shape[0], system.m
    jac, cons = _block_functions(system)
    periods = system.periods(system.coordinate_names)
    out = []
    for i in range(1, system.r + 1):
        J = np.asarray(jac[i - 1].map(N)(P.T)).reshape(m, N, m).transpose(1, 0, 2)
        finite = np.all(np.isfinite(J), axis=(1, 2))
        det = np.full(N, np.nan)
        cond = np.full(N, np.inf)
        det[finite] = np.linalg.det(J[finite])
        with np.errstate(all="ignore"):
            cond[finite] = np.linalg.cond(J[finite])
        sing = ~finite | (np.abs(det) <= det_tol) | ~(cond < cond_tol)
        E = np.asarray(cons[i - 1].map(N)(P.T)).T
        E = wrap(E, periods[i * m : (i + 1) * m])  # an angle is consistent modulo its period
        target = P[:, i * m : (i + 1) * m]
        err = np.linalg.norm(E, axis=1)
        err[~np.isfinite(err)] = np.inf
        bad = err > cons_tol * (1 + np.linalg.norm(target, axis=1))
        out.append({"det": det, "cond": cond, "singular": sing, "finite": finite, "error": err, "inconsistent": bad})
    return out


def check_model(system: PureFeedbackSystem, points: np.ndarray, det_tol: float = 1e-9, cond_tol: float = 1e9,
                cons_tol: float = 1e-8, n_examples: int = 5) -> CheckReport:
    """Check Assumptions 2 and 3 of ``system`` on ``points`` (rows ``[x; u]``) and summarise the singular set.

    A point fails regularity where ``|det| ≤ det_tol``, ``cond ≥ cond_tol`` or the Jacobian is
    not finite, and fails consistency where the error exceeds ``cons_tol (1 + ‖x_{k+1}‖)``
    (see :func:`pointwise`); each block reports where it fails (:func:`describe_failures`).
    """
    P = np.atleast_2d(np.asarray(points, float))
    names = system.coordinate_names
    blocks = pointwise(system, P, det_tol, cond_tol, cons_tol)
    N = P.shape[0]
    fail = np.zeros(N, bool)
    reg, con = [], []
    for i, b in enumerate(blocks, start=1):
        det, finite, sing, err, bad = b["det"], b["finite"], b["singular"], b["error"], b["inconsistent"]
        fail |= sing | bad
        reg.append(BlockRegularity(
            block=i, wrt=f"x_{i + 1}" if i < system.r else "u",
            min_abs_det=float(np.nanmin(np.abs(det))) if finite.any() else float("nan"),
            max_cond=float(np.max(b["cond"])), n_points=N, n_singular=int(sing.sum()),
            singular_set=describe_failures(P, sing, names)))
        w = int(np.argmax(err))
        con.append(MapConsistency(k=i, max_error=float(err[w]), worst_point=P[w].tolist(), n_points=N,
                                  n_failed=int(bad.sum()), failed_where=describe_failures(P, bad, names)))
    return CheckReport(system=system.name, n_points=N, coordinates=names, regularity=reg, consistency=con,
                       n_failed=int(fail.sum()), failing_examples=P[fail][:n_examples].tolist(),
                       singular_set=describe_failures(P, fail, names))


def describe_failures(P: np.ndarray, fail: np.ndarray, names: list[str], max_conditions: int = 6) -> list[str]:
    """The singular set as a union of conditions on single coordinates that no passing point meets.

    Each condition is one of ``name <= a``, ``name >= a`` (one-sided), ``|name| <= a`` (a band
    around 0 with passing points on both sides, for example ``v = 0`` inside ``v ∈ [−1, 1]``) or
    ``|name| >= a`` (two-sided, for example ``|φ| ≥ π/2``); conditions are added greedily, each
    explaining the most failing points not yet explained, so that a set with several parts (``v = 0``
    or ``|φ| = π/2``) is reported part by part.
    """
    fail = np.asarray(fail, bool)
    if not fail.any():
        return []
    if fail.all():
        return ["every point checked fails"]
    out = []
    remaining = fail.copy()
    passing = P[~fail]
    while remaining.any() and len(out) < max_conditions:
        best = None
        for j, name in enumerate(names):
            x, p = P[:, j], passing[:, j]
            cands = []
            S = remaining & (x < p.min())
            if S.any():
                a = x[S].max()
                cands.append((S, f"{name} <= {a:.6g}  (all passing points have {name} >= {p.min():.6g})"))
            S = remaining & (x > p.max())
            if S.any():
                a = x[S].min()
                cands.append((S, f"{name} >= {a:.6g}  (all passing points have {name} <= {p.max():.6g})"))
            ax, ap = np.abs(x), np.abs(p)
            if p.min() < 0 < p.max():
                S = remaining & (ax < ap.min())
                if S.any():
                    a = ax[S].max()
                    head = f"{name} = 0" if a == 0 else f"|{name}| <= {a:.6g}"
                    cands.append((S, f"{head}  (all passing points have |{name}| >= {ap.min():.6g})"))
            S = remaining & (ax > ap.max())
            if S.any() and x[S].min() < 0 < x[S].max():
                a = ax[S].min()
                cands.append((S, f"|{name}| >= {a:.6g}  (all passing points have |{name}| <= {ap.max():.6g})"))
            for S, text in cands:
                if best is None or S.sum() > best[0].sum():
                    best = (S, text)
        if best is None:
            out.append("no single coordinate separates the remaining failing points from the passing ones; "
                       "see the failing examples")
            break
        out.append(best[1])
        remaining &= ~best[0]
    return out
