"""Model and reference admission: the checks every run makes before any work starts.

* **Model admission** (:func:`admit_model`): Assumption 2 (regularity, ``det D_{x_{i+1}} f̄_i ≠ 0``)
  and Assumption 3 (``h_k(x_1 … x_k, f̄_k(x_1 … x_{k+1})) = x_{k+1}``) on the plugin's
  ``check_region``, sampled with its faces, the zero of every coordinate whose range contains it,
  and the declared singular sets.  A failing plugin is refused, naming the block.
* **Reference admission** (:func:`check_reference`): along ``(x, u) = (Φ̂, Ψ̂)(jet_ref(t))``
  (Theorem 3) on a fine grid of the reference's duration,

  - the flat map is finite;
  - every block is regular (Assumption 2) and the reference stays farther than each declared
    singular set's margin from it;
  - every inverse map is consistent (Assumption 3);
  - ``Φ̂`` and ``Ψ̂`` are continuous between neighbouring samples: no jump to another branch of an
    ``h_k`` (the quadrotor's ``θ`` by ``π`` where the thrust passes through 0, a heading by ``π``
    where a wheeled robot stops and reverses); angle coordinates are compared modulo their period;
  - the plant's inputs stay within its bounds.

  The report gives the first time and the condition that failed.  Runs refuse a failing
  reference (:class:`~flatres.errors.AdmissionError`, exit code 3) unless told to allow it.

A jump is told from a steep but smooth change by bisection: between two samples the trapezoid
rule with the exact time derivative of the flat map (:func:`flatres.flatmap.flat_rate`) has an
error that shrinks like ``h³`` when the interval is halved if the map is smooth there, and stays
at the size of the jump if it is not.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Literal

import numpy as np
from pydantic import BaseModel

from .angles import wrap
from .errors import AdmissionError
from .flatmap import FlatMap, flat_rate
from .reference import Reference
from .regularity import CheckReport, check_model, pointwise, sample_region

Condition = Literal["non-finite", "regularity", "singular-set", "consistency", "branch-jump", "input-bounds"]


class ReferenceFailure(BaseModel):
    """The first time a condition fails along a reference, and what was found there."""

    t: float
    condition: Condition
    detail: str


class InputRange(BaseModel):
    """Range of one plant input along a reference, beside its bounds."""

    name: str
    min: float
    max: float
    lower: float
    upper: float


class ReferenceReport(BaseModel):
    """Reference admission: every failing condition with its first time; ``ok`` when none fails."""

    system: str
    reference: str
    model: str
    duration: float
    n_points: int
    dt: float
    ok: bool
    failures: list[ReferenceFailure]
    singular_distance: dict[str, float]
    inputs: list[InputRange]

    @property
    def first(self) -> ReferenceFailure | None:
        """The earliest failure."""
        return min(self.failures, key=lambda f: f.t) if self.failures else None

    def message(self) -> str:
        """One line: the reference, the model, the first failing time and condition, and the others."""
        if self.ok:
            return f"reference {self.reference} ({self.model} model): admitted"
        f = self.first
        others = sorted({g.condition for g in self.failures} - {f.condition})
        more = f"; also {', '.join(others)}" if others else ""
        return (f"reference {self.reference} ({self.model} model) fails at t = {f.t:.4f} s: {f.condition}: "
                f"{f.detail}{more}")


def _grid(reference: Reference, dt: float | None) -> np.ndarray:
    T = reference.duration
    if dt is None:
        dt = min(0.005, T / 400)
    n = max(3, int(math.ceil(T / dt)) + 1)
    return np.linspace(0.0, T, n)


def check_reference(flat_map: FlatMap, reference: Reference, *, model: str = "", dt: float | None = None,
                    det_tol: float = 1e-9, cond_tol: float = 1e9, cons_tol: float = 1e-8,
                    bound_tol: float = 1e-9, jump_tol: float = 1e-6, max_candidates: int = 40) -> ReferenceReport:
    """Admission of ``reference`` for the flat map ``(Φ̂, Ψ̂)`` (Theorem 3) of ``flat_map``: the conditions of
    the module docstring on a grid of step ``dt`` (default ``min(5 ms, T/400)``) over ``[0, T]``.

    ``jump_tol``: relative size (to the coordinate's range along the reference, plus one) of a
    trapezoid-rule mismatch between two samples above which the interval is bisected to tell a
    smooth change from a jump.  Never raises for a failing reference; see :func:`require_admitted`.
    """
    s = flat_map.system
    if reference.m != s.m:
        raise ValueError(f"reference {reference.name} has m={reference.m}, system {s.name} has m={s.m}")
    r, n = s.r, s.n
    t = _grid(reference, dt)
    step = float(t[1] - t[0])
    names = s.coordinate_names
    periods = s.periods(names)
    rate = flat_rate(flat_map)
    jets = reference.jet(t, r + 1)
    XU, D = (np.asarray(a).T for a in rate.map(t.size)(jets.T))
    failures: dict[str, ReferenceFailure] = {}

    def fail(k_or_t, condition: Condition, detail: str) -> None:
        tt = float(k_or_t)
        if condition not in failures or tt < failures[condition].t:
            failures[condition] = ReferenceFailure(t=tt, condition=condition, detail=detail)

    finite = np.isfinite(XU).all(1) & np.isfinite(D).all(1)
    if not finite.all():
        k = int(np.flatnonzero(~finite)[0])
        bad = [names[j] for j in np.flatnonzero(~np.isfinite(XU[k]))] or \
              [names[j] + " (rate)" for j in np.flatnonzero(~np.isfinite(D[k]))]
        fail(t[k], "non-finite", f"{', '.join(bad)} not finite: the reference leaves the region where the system is "
                                 "flat (Assumption 2)")
    ok_pts = np.flatnonzero(finite)
    P = XU[ok_pts]
    # ---- regularity (Assumption 2) and consistency (Assumption 3) at every sample
    if P.size:
        for i, b in enumerate(pointwise(s, P, det_tol, cond_tol, cons_tol), start=1):
            wrt = f"x_{i + 1}" if i < r else "u"
            if b["singular"].any():
                k = int(np.flatnonzero(b["singular"])[0])
                fail(t[ok_pts[k]], "regularity",
                     f"D_{wrt} f̄_{i} is singular (|det| = {abs(b['det'][k]):.3g}, cond = {b['cond'][k]:.3g}) at "
                     + _point(names, P[k]))
            if b["inconsistent"].any():
                k = int(np.flatnonzero(b["inconsistent"])[0])
                fail(t[ok_pts[k]], "consistency",
                     f"h_{i}(x_1 … x_{i}, f̄_{i}(…)) differs from x_{i + 1} by {b['error'][k]:.3g} at "
                     + _point(names, P[k]))
    dist = {}
    for sset in s.singular_sets:
        d = sset.distance(names, P) if P.size else np.array([np.inf])
        dist[sset.describe()] = float(d.min())
        hit = np.flatnonzero(d <= sset.margin)
        if hit.size:
            k = int(hit[0])
            fail(t[ok_pts[k]], "singular-set",
                 f"within {sset.margin:g} of the singular set {sset.describe()}"
                 + (f" ({sset.reason})" if sset.reason else "") + f": {_point(names, P[k], sset.where)}")
    # ---- continuity of Φ̂ and Ψ̂ between neighbouring samples (branch jumps)
    jump = _find_jump(reference, rate, t, XU, D, finite, periods, names, jump_tol, max_candidates, r)
    if jump is not None:
        tj, col, size = jump
        near = _nearest_singular(s, names, XU, t, tj)
        turn = _full_turn_hint(names[col], size, periods[col])
        why = turn or f"Φ̂/Ψ̂ change branch (an h_k passes through a point where it is not invertible){near}"
        unit = s.units.get(names[col], "")
        fail(tj, "branch-jump", f"{names[col]} jumps by {size:.4g} {unit} between samples: {why}".replace("  ", " "))
    # ---- plant input bounds
    lo, hi = s.plant_input_bounds
    inputs = []
    if P.size:
        xp_u = s.pf_to_plant().map(P.shape[0])(P[:, :n].T, P[:, n:].T)
        up = np.asarray(xp_u[1]).T
        tol = bound_tol * (1 + np.abs(np.r_[lo, hi]))
        below = up < lo - tol[: lo.size]
        above = up > hi + tol[lo.size :]
        for j, name in enumerate(s.plant_input_names):
            inputs.append(InputRange(name=name, min=float(up[:, j].min()), max=float(up[:, j].max()),
                                     lower=float(lo[j]), upper=float(hi[j])))
        out = below | above
        if out.any():
            k = int(np.flatnonzero(out.any(1))[0])
            j = int(np.flatnonzero(out[k])[0])
            worst = ", ".join(f"{ir.name} in [{ir.min:.4g}, {ir.max:.4g}] (bounds [{ir.lower:g}, {ir.upper:g}])"
                              for ir, o in zip(inputs, out.any(0)) if o)
            fail(t[ok_pts[k]], "input-bounds",
                 f"plant input {s.plant_input_names[j]} = {up[k, j]:.4g} outside [{lo[j]:g}, {hi[j]:g}] "
                 f"({int(out.any(1).sum())} of {P.shape[0]} samples); along the reference {worst}")
    fl = sorted(failures.values(), key=lambda f: f.t)
    return ReferenceReport(system=s.name, reference=reference.name, model=model, duration=reference.duration,
                           n_points=int(t.size), dt=step, ok=not fl, failures=fl, singular_distance=dist,
                           inputs=inputs)


#: full turns that an angle coordinate computed by ``atan2`` (or in degrees) jumps by at its branch cut
FULL_TURNS = {"2π": 2 * math.pi, "360": 360.0}


def _full_turn_hint(name: str, size: float, period: float) -> str:
    """How to fix a jump of exactly one full turn of a coordinate that is not declared periodic: it is an angle
    (from ``atan2``) whose branch cut the reference crosses, and ``PureFeedbackSystem.periodic`` makes flatres
    unwrap it (Φ̂/Ψ̂ stay continuous modulo the period)."""
    if period > 0:
        return ""
    for label, turn in FULL_TURNS.items():
        if abs(size - turn) <= 1e-4 * turn:
            value = "2 * math.pi" if label == "2π" else "360.0"
            return (f"one full turn ({label}), so {name} is an angle (from atan2) crossing its branch cut that the "
                    f"system does not declare periodic; declare it, PureFeedbackSystem(..., periodic={{{name!r}: "
                    f"{value}}}), and flatres unwraps it along references and wraps its errors")
    return ""


def _point(names, p, only=None) -> str:
    keys = list(only) if only else names
    return ", ".join(f"{k}={p[names.index(k)]:.4g}" for k in keys)


def _nearest_singular(s, names, XU, t, tj) -> str:
    if not s.singular_sets:
        return ""
    k = int(np.argmin(np.abs(t - tj)))
    lo, hi = max(0, k - 2), min(t.size, k + 3)
    best = None
    for sset in s.singular_sets:
        d = float(np.nanmin(sset.distance(names, XU[lo:hi])))
        if best is None or d < best[0]:
            best = (d, sset)
    d, sset = best
    return f"; nearest declared singular set: {sset.describe()} (distance {d:.3g} there)"


def _find_jump(reference, rate, t, XU, D, finite, periods, names, jump_tol, max_candidates, r):
    """``(t, column, size)`` of the first jump of ``[Φ̂; Ψ̂]`` along ``t``, or ``None`` (module docstring)."""
    ok = finite[:-1] & finite[1:]
    h = np.diff(t)[:, None]
    E = np.abs(wrap(XU[1:] - XU[:-1] - 0.5 * h * (D[:-1] + D[1:]), periods))
    fin = XU[finite]
    span = (fin.max(0) - fin.min(0)) if fin.size else np.zeros(XU.shape[1])
    span = np.where(periods > 0, np.minimum(span, periods), span)
    thr = jump_tol * (1 + span)
    cand = np.argwhere((E > thr) & ok[:, None])
    if cand.size == 0:
        return None
    order = np.argsort(cand[:, 0], kind="stable")[:max_candidates]
    jet_fn = reference.jet_function(r + 1)

    def ev(tt):
        xu, d = rate(jet_fn(tt))
        return np.asarray(xu).ravel(), np.asarray(d).ravel()

    for k, c in cand[order]:
        ta, tb = float(t[k]), float(t[k + 1])
        xa, da, xb, db = XU[k], D[k], XU[k + 1], D[k + 1]
        e0 = float(E[k, c])
        e = e0
        jumped = True
        for _ in range(60):
            tm = 0.5 * (ta + tb)
            xm, dm = ev(tm)
            if not (np.isfinite(xm).all() and np.isfinite(dm).all()):
                break  # a non-finite point inside: a jump (and reported as such)
            el = abs(float(wrap((xm - xa - 0.5 * (tm - ta) * (da + dm))[None], periods)[0, c]))
            er = abs(float(wrap((xb - xm - 0.5 * (tb - tm) * (dm + db))[None], periods)[0, c]))
            if el >= er:
                tb, xb, db, e = tm, xm, dm, el
            else:
                ta, xa, da, e = tm, xm, dm, er
            if e < 1e-3 * e0 or e <= thr[c] * 1e-3:
                jumped = False  # the mismatch shrinks with the interval: smooth there
                break
            if tb - ta <= 1e-12 * max(1.0, t[-1]):
                break
        if jumped:
            size = float(wrap((xb - xa)[None], periods)[0, c])
            return 0.5 * (ta + tb), int(c), abs(size)
    return None


def require_admitted(reports: Iterable[ReferenceReport], allow_infeasible: bool = False,
                     warn: Callable[[str], None] | None = None) -> None:
    """Raise :class:`~flatres.errors.AdmissionError` (exit code 3) naming the first failing reference, its
    first failing time and condition; with ``allow_infeasible`` only ``warn`` about each."""
    bad = [r for r in reports if not r.ok]
    if not bad:
        return
    if allow_infeasible:
        for r in bad:
            (warn or (lambda s: None))(f"warning: {r.message()} (allowed by --allow-infeasible)")
        return
    lines = [r.message() for r in bad]
    raise AdmissionError("; ".join(lines) + " (give --allow-infeasible to run it anyway)", report=bad)


def model_region_points(plugin, config, n: int = 2000, seed: int = 0) -> np.ndarray:
    """Points of the plugin's ``check_region`` for the model admission: uniform, on every face, at the zero of
    every coordinate whose range contains 0, and on the declared singular sets that meet the region."""
    system = plugin.build(config)
    return sample_region(system, plugin.check_region(config), n, seed=seed)


def admit_model(plugin, config, n: int = 2000, seed: int = 0) -> CheckReport:
    """Assumptions 2 and 3 of the plugin's nominal model on its ``check_region`` (:func:`model_region_points`).

    Raises :class:`~flatres.errors.AdmissionError` naming each failing block and where it fails; a region
    that contains a declared singular set is expected to fail there, so points on declared singular sets are
    left out of this admission (they are the property suite's business).
    """
    system = plugin.build(config)
    box = plugin.check_region(config)
    P = sample_region(system, box, n, seed=seed)
    names = system.coordinate_names
    keep = np.ones(P.shape[0], bool)
    for sset in system.singular_sets:
        keep &= sset.distance(names, P) > sset.margin
    rep = check_model(system, P[keep])
    if rep.ok:
        return rep
    parts = []
    for b in rep.regularity:
        if b.n_singular:
            parts.append(f"block {b.block}: D_{b.wrt} f̄_{b.block} is singular at {b.n_singular} points "
                         f"(where {'; '.join(b.singular_set)})")
    for c in rep.consistency:
        if c.n_failed:
            parts.append(f"block {c.k}: h_{c.k} does not invert f̄_{c.k} (Assumption 3) at {c.n_failed} points, "
                         f"error up to {c.max_error:.3g} (where {'; '.join(c.failed_where)}); worst at "
                         + _point(names, c.worst_point))
    raise AdmissionError(f"system {system.name}: the model fails its check on check_region "
                         f"({rep.n_points} points): " + " | ".join(parts), report=rep)


def admitted_references(plugin, config) -> list:
    """The references ``y_ref`` that a run checks: the configuration's, and, with ``closed_loop.lead_in``, each also
    started from rest as the closed loops fly it (:meth:`flatres.reference.Reference.from_rest`), named
    ``NAME (from rest)``."""
    refs = list(plugin.references(config))
    lead_in = config.closed_loop.lead_in if config.closed_loop is not None else None
    if lead_in:
        from dataclasses import replace

        refs += [replace(r.from_rest(lead_in), name=f"{r.name} (from rest)", _jets={}) for r in refs]
    return refs


def admit_experiment(plugin, config, *, allow_infeasible: bool = False, warn: Callable[[str], None] | None = None,
                     check_model_region: bool = True) -> list[ReferenceReport]:
    """Everything a run checks before it starts: the model on its region (:func:`admit_model`), then every
    reference of the configuration (and, with ``closed_loop.lead_in``, each started from rest, as the closed loops
    fly it) for the nominal flat map and, when the plugin has one, the true residual's (:func:`check_reference`),
    refusing a failing one unless ``allow_infeasible``."""
    from .flatmap import compose

    if check_model_region:
        admit_model(plugin, config)
    system = plugin.build(config)
    maps = {"nominal": compose(system, None)}
    true = _true_residual_or_none(plugin, config)
    from .flatmap import is_lower_triangular

    if true is not None and is_lower_triangular(true):  # a true residual beyond Definition 1 has no flat map
        maps["true"] = compose(system, true)
    reports = [check_reference(fm, ref, model=label) for ref in admitted_references(plugin, config)
               for label, fm in maps.items()]
    require_admitted(reports, allow_infeasible, warn)
    return reports


def _true_residual_or_none(plugin, config):
    try:
        return plugin.true_residual(config)
    except NotImplementedError:
        return None
