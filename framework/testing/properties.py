"""The properties every system plugin must have, checked with hypothesis (:mod:`flatres.testing.strategies`).

Each property is a statement of the paper about the plugin's model or about what flatres builds from
it, checked on random examples: points of the plugin's ``check_region``, random lower-triangular
residuals (Definition 1) and random smooth references.

==================  =====================================================================================
property            statement
==================  =====================================================================================
consistency         ``h_k(x_1 … x_k, f̄_k(x_1 … x_{k+1})) = x_{k+1}`` at points of the region away from the
                    declared singular sets, which are regular (Assumptions 2 and 3)
forward_inverse     the forward map and ``(Φ̂, Ψ̂)`` are inverse to each other: ``(Φ̂, Ψ̂)(F(x, u)) = (x, u)``
                    and ``F(Φ̂(jet)) = jet`` for a random residual (Theorem 3)
flat_rate           ``Ψ̂`` is consistent with the dynamics: ``d/dt Φ̂_k(jet) = f̂_k(Φ̂_1 … Φ̂_{k+1})``,
                    ``Φ̂_{r+1} = Ψ̂``, by ``casadi.jtimes`` along random references (Theorems 2 and 3)
round_trip          simulating ``f̄ + Δ̂`` under ``Ψ̂(jet_ref(t))`` from ``Φ̂(jet_ref(0))`` reproduces
                    ``y_ref(t)`` within ``C_RK4 dt⁴`` (Theorems 2 and 3, the open loop of Section 6.1)
structure           ``D_x Δ̂(x)`` is zero above the block diagonal and outside the declared dependencies, for
                    random structures and for the plugin's true residual, evaluated on the expression itself
                    (Definition 1)
twin                a residual network in PyTorch and its CasADi twin agree to 1e-9 (Section 5)
external_model      the composer gives the same ``Φ̂``, ``Ψ̂`` and forward map when ``f̄_k`` / ``h_k`` are
                    external Functions (``casadi.Callback``) in an MX graph (Theorem 3)
singular_sets       the regularity checker flags every point placed on a declared singular set (Assumption 2)
closed_loop         with the true residual, no noise and a rising control rate, the tracking error of the
                    flatness controller falls (Section 6.2)
==================  =====================================================================================

:func:`run_property` runs one property for one plugin and returns a :class:`PropertyReport`; on a
failure it raises :class:`PropertyFailure` (an ``AssertionError``) carrying the report, with the
shrunk counterexample.  :func:`run_suite` runs them all.  Examples per property follow the active
hypothesis profile: :data:`EXAMPLES` under ``default``, :data:`CI_FACTOR` times as many under ``ci``.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import casadi as ca
import numpy as np
from hypothesis import HealthCheck, Phase, Verbosity, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st
from hypothesis.errors import FlakyStrategyDefinition, HypothesisException, Unsatisfiable
from pydantic import BaseModel

from ..angles import wrap
from ..flatmap import compose
from ..plugins import SystemPlugin
from .strategies import (
    RejectionLog,
    fmt,
    neural_residuals,
    periods_of,
    references,
    region_points,
    singular_points,
)

#: examples per property under the hypothesis profile ``default`` (about 2–3 minutes for the four systems of
#: flatres' own tests on 2 cores)
EXAMPLES: dict[str, int] = {
    "consistency": 300, "forward_inverse": 100, "flat_rate": 40, "round_trip": 50, "structure": 120,
    "twin": 120, "external_model": 30, "singular_sets": 100, "symmetry": 60, "closed_loop": 8,
}
#: the profile ``ci`` runs this many times the examples of :data:`EXAMPLES`
CI_FACTOR = 2
#: ``C`` of the round trip's tolerance ``C dt⁴`` (flat-output units per s⁴ of RK4 step)
C_RK4 = 1e3
#: RK4 step of the round trip, s
ROUND_TRIP_DT = 0.01
#: relative tolerance of the algebraic identities (consistency, inverse, rate, SX = MX)
IDENTITY_TOL = 1e-8
#: the CasADi twin of a network equals it to this (relative to max(1, |output|))
TWIN_TOL = 1e-9
#: the closed-loop error must fall by at least this factor when the control rate doubles
CLOSED_LOOP_FALL = 0.9
#: a property gives up drawing after this many rejected examples per requested example (plus 30)
MAX_REJECTIONS_PER_EXAMPLE = 3


class Violation(AssertionError):
    """A property does not hold for an example (the message says which part and by how much)."""


class PropertyReport(BaseModel):
    """What :func:`run_property` found: how many examples, how many failed, and the shrunk counterexample."""

    property: str
    paper: str
    statement: str
    system: str
    config: str
    status: Literal["passed", "failed", "skipped"]
    examples: int = 0
    requested: int = 0
    failures: int = 0
    rejected: int = 0
    seed: int | None = None
    profile: str = "default"
    counterexample: str | None = None
    error: str | None = None
    reason: str | None = None
    shrunk: bool = False
    seconds: float = 0.0

    def message(self) -> str:
        """A paragraph for a failing property: statement, failures, the counterexample and what failed."""
        if self.status == "skipped":
            return f"{self.system}: property {self.property} skipped: {self.reason}"
        head = (f"{self.system} ({self.config}): property {self.property} ({self.paper}: {self.statement}) "
                f"{self.status}: {self.failures} of {self.examples} examples failed (hypothesis seed {self.seed})")
        if self.status == "passed":
            return head
        what = "shrunk counterexample" if self.shrunk else "counterexample"
        return head + f"\n{what}:\n  " + (self.counterexample or "(none)").replace("\n", "\n  ") + \
            f"\nfailure: {self.error}"


class PropertyFailure(AssertionError):
    """A property failed; ``report`` is its :class:`PropertyReport` (with the shrunk counterexample)."""

    def __init__(self, report: PropertyReport):
        self.report = report
        super().__init__(report.message())


class SuiteReport(BaseModel):
    """Every property of the suite for one system."""

    system: str
    config: str
    profile: str
    seed: int | None = None
    reports: list[PropertyReport]

    @property
    def ok(self) -> bool:
        """No property failed (skipped ones are fine)."""
        return all(r.status != "failed" for r in self.reports)

    def table(self) -> str:
        """The table ``flatres check SYSTEM --properties`` prints, then each failure's counterexample."""
        seed = "" if self.seed is None else f", seed {self.seed}"
        return format_table(self.reports, title=f"flatres property suite: system {self.system}, configuration "
                                                f"{self.config}, hypothesis profile {self.profile}{seed}")


def format_table(reports: Sequence[PropertyReport], title: str = "") -> str:
    """One row per property: paper reference, examples tried, failures, result, time, and the first line of the
    failure; below, the full shrunk counterexample of each failing property."""
    rows = [("property", "paper", "examples", "failures", "result", "time", "shrunk counterexample / reason")]
    for r in reports:
        what = r.reason if r.status == "skipped" else ((r.error or "").splitlines() or [""])[0] \
            if r.status == "failed" else ""
        rows.append((r.property, r.paper, str(r.examples), str(r.failures), r.status, f"{r.seconds:.1f} s",
                     what if len(what) <= 100 else what[:97] + "..."))
    widths = [max(len(row[j]) for row in rows) for j in range(6)]
    right = {2, 3, 5}
    lines = [title] if title else []
    for k, row in enumerate(rows):
        cells = [c.rjust(widths[j]) if j in right else c.ljust(widths[j]) for j, c in enumerate(row[:6])]
        lines.append("  ".join(cells) + "  " + row[6])
        if k == 0:
            lines.append("  ".join("-" * w for w in widths) + "  " + "-" * len(row[6]))
    bad = [r for r in reports if r.status == "failed"]
    for r in bad:
        lines += ["", r.message()]
    if reports:
        n_fail = len(bad)
        lines += ["", f"{len(reports) - n_fail - sum(r.status == 'skipped' for r in reports)} passed, {n_fail} failed, "
                      f"{sum(r.status == 'skipped' for r in reports)} skipped"]
    return "\n".join(lines)


# --------------------------------------------------------------------------- the system under test
class Case:
    """A plugin with one configuration: the nominal model and its region (``check_region`` with the ranges of
    ``box`` replaced), shared by the properties of a suite."""

    def __init__(self, plugin: SystemPlugin, config=None, box: dict[str, tuple[float, float]] | None = None):
        if isinstance(config, str) or config is None:
            config = plugin.config(config)
        self.plugin, self.config = plugin, config
        self.system = plugin.build(config)
        self.box = {**plugin.check_region(config), **(box or {})}
        unknown = sorted(set(self.box) - set(self.system.coordinate_names))
        if unknown:
            raise KeyError(f"the region of {self.system.name} names unknown coordinates {unknown}; coordinates are "
                           f"{self.system.coordinate_names}")
        s = self.system
        self.names = s.coordinate_names
        self.periods = periods_of(s, self.names)
        self.x_periods, self.u_periods = self.periods[: s.n], self.periods[s.n :]
        self.y_periods = self.periods[: s.m]
        self.rejections = RejectionLog()

    @cached_property
    def true_residual(self):
        """The plugin's true residual, or ``None`` when it has none."""
        try:
            return self.plugin.true_residual(self.config)
        except NotImplementedError:
            return None

    def split(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(x, u)`` of a point ``[x; u]``."""
        return p[: self.system.n], p[self.system.n :]


def _note(notes: list[str], label: str, text: str) -> None:
    notes.append(f"{label}: {text}")


def _rel(a, b, periods=None) -> np.ndarray:
    """``|a − b| / (1 + |b|)`` entry by entry, angle entries modulo their period."""
    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    d = a - b
    if periods is not None and np.any(periods > 0):
        d = wrap(d[None], periods)[0]
    return np.abs(d) / (1 + np.abs(b))


def _worst(names: Sequence[str], err: np.ndarray) -> str:
    j = int(np.argmax(err))
    return f"{names[j]} (relative error {err[j]:.3g})"


# --------------------------------------------------------------------------- the properties
def _consistency(case: Case, data, notes: list[str]) -> None:
    from ..regularity import pointwise

    s = case.system
    p = data.draw(region_points(s, case.box), label="point")
    _note(notes, "point [x; u]", fmt(case.names, p))
    for i, b in enumerate(pointwise(s, p[None], cons_tol=IDENTITY_TOL), start=1):
        wrt = f"x_{i + 1}" if i < s.r else "u"
        if b["singular"][0]:
            raise Violation(f"Assumption 2 fails at a point of check_region away from the declared singular sets: "
                            f"D_{wrt} f̄_{i} has |det| = {abs(b['det'][0]):.3g}, cond = {b['cond'][0]:.3g}")
        if b["inconsistent"][0]:
            raise Violation(f"Assumption 3 fails: h_{i}(x_1 … x_{i}, f̄_{i}(x_1 … x_{i + 1})) differs from "
                            f"{wrt} by {b['error'][0]:.3g}")


def _residual(case: Case, data, notes: list[str], label: str = "residual"):
    res = data.draw(neural_residuals(case.system, case.box), label=label)
    _note(notes, label, res.description)
    return res


def _forward_inverse(case: Case, data, notes: list[str]) -> None:
    s = case.system
    res = _residual(case, data, notes)
    fm = compose(s, res)
    p = data.draw(region_points(s, case.box), label="point")
    _note(notes, "point [x; u]", fmt(case.names, p))
    x, u = case.split(p)
    jet = np.asarray(fm.forward_full(x, u)).ravel()
    _note(notes, "jet F(x, u)", fmt(fm.jet_names(), jet))
    xb, ub = (np.asarray(v).ravel() for v in fm.flat(jet))
    ex, eu = _rel(xb, x, case.x_periods), _rel(ub, u, case.u_periods)
    if ex.max() > IDENTITY_TOL:
        raise Violation(f"Φ̂(F(x, u)) ≠ x: worst {_worst(s.state_names, ex)}; Φ̂ gives {fmt(s.state_names, xb)}")
    if eu.max() > IDENTITY_TOL:
        raise Violation(f"Ψ̂(F(x, u)) ≠ u: worst {_worst(list(s.input_names), eu)}; Ψ̂ gives "
                        f"{fmt(s.input_names, ub)}")
    back = np.asarray(fm.forward(xb)).ravel()
    ej = _rel(back, jet[: s.r * s.m])
    if ej.max() > IDENTITY_TOL:
        raise Violation(f"F(Φ̂(jet)) ≠ jet: worst {_worst(fm.jet_names(s.r - 1), ej)}")


def _rate_function(fm) -> ca.Function:
    """``jet ↦ (DΦ̂·[ẏ; …; y^(r)] − f̂(Φ̂, Ψ̂), f̂(Φ̂, Ψ̂))`` (Theorems 2 and 3), by ``casadi.jtimes``."""
    s = fm.system
    m, r, sym = s.m, s.r, s.symbolic
    J = sym.sym("jet", (r + 1) * m)
    x, u = fm.flat(J)
    rate = ca.jtimes(x, J, ca.vertcat(J[m:], sym.zeros(m)))
    fhat = s.dynamics(fm.residual)(x, u)
    return ca.Function("flat_rate_check", [J], [rate - fhat, fhat])


def _reference(case: Case, data, notes: list[str], fm, **kw):
    ref = data.draw(references(case.system, fm, case.box, rejections=case.rejections, **kw), label="reference")
    _note(notes, "reference", ref.description)
    return ref


def _flat_rate(case: Case, data, notes: list[str]) -> None:
    s = case.system
    res = _residual(case, data, notes)
    fm = compose(s, res)
    ref = _reference(case, data, notes, fm)
    t = np.linspace(0.0, ref.duration, 41)
    D, F = (np.asarray(v).T for v in _rate_function(fm).map(t.size)(ref.jet(t, s.r).T))
    m = s.m
    for k in range(1, s.r + 1):
        blk = slice((k - 1) * m, k * m)
        err = np.linalg.norm(D[:, blk], axis=1) / (1 + np.linalg.norm(F[:, blk], axis=1))
        j = int(np.argmax(err))
        if err[j] > IDENTITY_TOL:
            nxt = "Ψ̂" if k == s.r else f"Φ̂_{k + 1}"
            raise Violation(f"d/dt Φ̂_{k}(jet) ≠ f̂_{k}(Φ̂_1 … Φ̂_{k}, {nxt}) at t = {t[j]:.4g} s: relative "
                            f"mismatch {err[j]:.3g}")


def round_trip_error(flat_map, reference, dt: float = ROUND_TRIP_DT) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Simulate ``f̄ + Δ̂`` of ``flat_map`` with RK4 (step ``dt``, inputs ``Ψ̂(jet_ref)`` at the stage times) from
    ``Φ̂(jet_ref(0))`` (Theorem 3; the open loop of Section 6.1 on the model itself).  Returns the times
    ``t_k``, the errors ``‖y(t_k) − y_ref(t_k)‖`` (angle entries of ``y`` modulo their period) and ``y(t_k)``.
    :meth:`FlatMap.along` keeps angles continuous along ``t``, as the plant integrates them."""
    from ..simulate import rollout_staged

    s = flat_map.system
    K = int(round(reference.duration / dt))
    ts = (dt * np.arange(K)[:, None] + np.array([0.0, dt / 2, dt])[None, :]).ravel()
    x, u = flat_map.along(reference, ts)
    X = rollout_staged(s.dynamics(flat_map.residual), dt, x[0], u.reshape(K, 3, -1))
    tk = dt * np.arange(1, K + 1)
    e = wrap(X[1:, : s.m] - reference.jet(tk, 0), periods_of(s, s.substate_names[0]))
    return tk, np.linalg.norm(e, axis=1), X[1:, : s.m]


def _round_trip(case: Case, data, notes: list[str]) -> None:
    s = case.system
    res = _residual(case, data, notes)
    fm = compose(s, res)
    ref = _reference(case, data, notes, fm)
    tk, err, Y = round_trip_error(fm, ref)
    tol = C_RK4 * ROUND_TRIP_DT**4
    k = int(np.argmax(np.nan_to_num(err, nan=np.inf)))
    if not np.isfinite(err).all() or err[k] > tol:
        raise Violation(f"the simulated flat output leaves y_ref by {err[k]:.4g} at t = {tk[k]:.4g} s (tolerance "
                        f"C dt⁴ = {tol:.3g} with dt = {ROUND_TRIP_DT} s); simulated "
                        f"{fmt(s.substate_names[0], Y[k])}, reference {fmt(s.substate_names[0], ref.jet(tk[k], 0)[0])}")


def _jacobian_violations(residual, system, x: np.ndarray) -> list[str]:
    """Blocks ``D_{x_j} Δ_i`` that are not zero at ``x`` although ``j > i`` (Definition 1) or ``j`` is not a
    declared dependency of block ``i``; evaluated on the residual's own expression."""
    m, r = system.m, system.r
    f = residual.function(r, system.symbolic)
    X = system.symbolic.sym("x", system.n)
    J = np.asarray(ca.Function("DDelta", [X], [ca.jacobian(f(X), X)])(x))
    out = []
    for i in range(1, r + 1):
        deps = residual.structure.blocks.get(i, ())
        for j in range(1, r + 1):
            blk = J[(i - 1) * m : i * m, (j - 1) * m : j * m]
            big = float(np.max(np.abs(blk))) if blk.size else 0.0
            if big != 0.0 and (j > i or j not in deps):
                why = "above the block diagonal (Definition 1)" if j > i else "not a declared dependency"
                out.append(f"Δ_{i} depends on x_{j}, {why}: max |D_x{j} Δ_{i}| = {big:.3g}")
    return out


def _structure(case: Case, data, notes: list[str]) -> None:
    s = case.system
    res = _residual(case, data, notes)
    x = data.draw(region_points(s, case.box, names=s.state_names), label="state")
    _note(notes, "state x", fmt(s.state_names, x))
    bad = _jacobian_violations(res, s, x)
    if bad:
        raise Violation("the drawn residual: " + "; ".join(bad))
    true = case.true_residual
    if true is not None:
        bad = _jacobian_violations(true, s, x)
        if bad:
            name = getattr(true, "name", type(true).__name__)
            raise Violation(f"the plugin's true residual {name} (declared structure "
                            f"{dict(sorted(true.structure.blocks.items()))}): " + "; ".join(bad))


def _twin(case: Case, data, notes: list[str]) -> None:
    import torch

    s = case.system
    res = _residual(case, data, notes)
    x = data.draw(region_points(s, case.box, names=s.state_names), label="state")
    stretch = data.draw(st.floats(1.0, 4.0), label="stretch")
    lo = np.array([case.box[n][0] for n in s.state_names])
    hi = np.array([case.box[n][1] for n in s.state_names])
    x = 0.5 * (lo + hi) + stretch * (x - 0.5 * (lo + hi))  # beyond the box too: every regime of the activation
    _note(notes, "state x", fmt(s.state_names, x))
    m = s.m
    xs_sym = s.symbolic.sym("x", s.n)
    xs = [xs_sym[j * m : (j + 1) * m] for j in range(s.r)]
    for i, deps in sorted(res.structure.blocks.items()):
        twin = ca.Function("twin", [xs_sym], [res.block(i, xs)])
        a = np.asarray(twin(x)).ravel()
        z = np.concatenate([x[(j - 1) * m : j * m] for j in deps])
        with torch.no_grad():
            b = res.torch_block(i, torch.as_tensor(z[None], dtype=torch.float64)).numpy().ravel()
        err = np.abs(a - b) / np.maximum(1.0, np.abs(b))
        if err.max() > TWIN_TOL:
            raise Violation(f"block Δ_{i}: the CasADi twin gives {a.tolist()}, PyTorch {b.tolist()} "
                            f"(difference {np.max(np.abs(a - b)):.3g}, tolerance {TWIN_TOL:g})")


def _external_model(case: Case, data, notes: list[str]) -> None:
    from .external import with_callbacks

    s = case.system
    res = _residual(case, data, notes)
    blocks = data.draw(st.lists(st.tuples(st.sampled_from(["f", "h"]), st.integers(1, s.r)), min_size=1,
                                max_size=2 * s.r, unique=True), label="wrapped")
    _note(notes, "behind Callbacks", ", ".join(("f̄" if k == "f" else "h") + f"_{i}" for k, i in sorted(blocks)))
    p = data.draw(region_points(s, case.box), label="point")
    _note(notes, "point [x; u]", fmt(case.names, p))
    x, u = case.split(p)
    ext = with_callbacks(s, blocks)
    a, b = compose(s, res), compose(ext.system, res)
    jet = np.asarray(a.forward_full(x, u)).ravel()
    checks = [("Φ̂", s.state_names, a.flat(jet)[0], b.flat(jet)[0]),
              ("Ψ̂", list(s.input_names), a.flat(jet)[1], b.flat(jet)[1]),
              ("the forward map", a.jet_names(), a.forward_full(x, u), b.forward_full(x, u))]
    for what, names, va, vb in checks:
        err = _rel(vb, va)
        if not np.isfinite(err).all() or err.max() > IDENTITY_TOL:
            raise Violation(f"{what} with external Functions differs from the symbolic one: worst "
                            f"{_worst(names, np.nan_to_num(err, nan=np.inf))}")


def _singular_sets(case: Case, data, notes: list[str]) -> None:
    from ..regularity import pointwise

    s = case.system
    sets = list(getattr(s, "singular_sets", ()))
    sset = data.draw(st.sampled_from(sets), label="singular set")
    p = data.draw(singular_points(s, case.box, sset), label="point")
    _note(notes, "singular set", sset.describe() + (f" ({sset.reason})" if sset.reason else ""))
    _note(notes, "point [x; u]", fmt(case.names, p))
    blocks = pointwise(s, p[None])
    if not any(b["singular"][0] for b in blocks):
        dets = ", ".join(f"|det D f̄_{i}| = {abs(b['det'][0]):.3g} (cond {b['cond'][0]:.3g})"
                         for i, b in enumerate(blocks, start=1))
        raise Violation(f"the regularity check (Assumption 2) does not flag a point on the declared singular set "
                        f"{sset.describe()}: {dets}")


def _skip_undeclared(field: str, what: str) -> Callable[[Case], str | None]:
    """A property's skip rule: the system declares nothing in ``PureFeedbackSystem.<field>``."""
    def skip(case: Case) -> str | None:
        if not getattr(case.system, field, ()):
            return f"system {case.system.name} declares no {what} (PureFeedbackSystem.{field})"
        return None
    return skip


_skip_singular = _skip_undeclared("singular_sets", "singular sets")


#: the largest relative equivariance gap of the nominal vector field under a declared symmetry (rounding)
SYMMETRY_TOL = 1e-9


def _symmetry(case: Case, data, notes: list[str]) -> None:
    from ..symmetry import model_equivariance_error

    s = case.system
    sym = data.draw(st.sampled_from(list(s.symmetries)), label="symmetry")
    p = data.draw(region_points(s, case.box), label="point")
    alpha = data.draw(st.sampled_from([float(v) for v in sym.values]) if sym.values is not None
                      else st.floats(sym.low, sym.high, allow_nan=False), label="alpha")
    _note(notes, "symmetry", sym.name + (f" ({sym.reason})" if sym.reason else ""))
    _note(notes, "point [x; u], α", fmt(case.names, p) + f"; α = {alpha:.6g}")
    xp, up = (np.asarray(a, float).reshape(1, -1) for a in s.pf_to_plant()(p[: s.n], p[s.n:]))
    gap = model_equivariance_error(s.plant_dynamics(), sym, xp, up, np.array([alpha]))
    if not gap <= SYMMETRY_TOL:
        raise Violation(f"the nominal plant vector field is not equivariant under the declared symmetry {sym.name}: "
                        f"‖f_p(g x, g u) − D(g x) f_p(x, u)‖ / (1 + ‖f_p‖) = {gap:.3g} (tolerance {SYMMETRY_TOL:g})")


_skip_symmetry = _skip_undeclared("symmetries", "symmetries")


def _rescale_poles(poles, dt0: float, dt: float):
    """Discrete poles designed at ``dt0`` moved to ``dt`` with the same continuous poles ``ln(z)/dt0``."""
    if poles is None:
        return None
    z = np.asarray(poles, float)
    return np.exp(np.log(z) * dt / dt0).tolist()


def _skip_closed_loop(case: Case) -> str | None:
    if case.true_residual is None:
        return f"system {case.system.name} has no true residual (SystemPlugin.true_residual)"
    cl = case.config.closed_loop
    if cl is None:
        return f"configuration {case.config.name} has no closed_loop settings"
    for what, poles in (("controller_poles", cl.controller_poles), ("observer_poles", cl.observer_poles)):
        if poles is not None and np.any(np.asarray(poles, float) <= 0):
            return f"closed_loop.{what} {poles} has a pole at or below 0, which no other control period can keep"
    return None


def closed_loop_errors(case: Case, reference, periods: Sequence[float]) -> list[tuple[float, float]]:
    """``(dt, e)`` for each control period ``dt``: the flatness controller of Section 6 with the true residual on
    the true plant (:meth:`SystemPlugin.true_plant`), no measurement or input noise, started on the
    reference; discrete poles of the configuration are moved to each ``dt`` with the same continuous poles."""
    from ..experiments.closed_loop import run_flat

    s, cfg = case.system, case.config
    cl0 = cfg.closed_loop
    true = case.true_residual
    fm = compose(s, true)
    xp0, _ = s.pf_to_plant()(*fm.flat(reference.jet(0.0, s.r)[0]))
    x0 = np.asarray(xp0, float).ravel()
    plant = case.plugin.true_plant(cfg)
    out = []
    for dt in periods:
        cl = cl0.model_copy(update={
            "dt": dt, "meas_noise_std": [], "input_noise_std": [], "sensor_faults": [], "on_nonfinite": "raise",
            "controller_poles": _rescale_poles(cl0.controller_poles, cl0.dt, dt),
            "observer_poles": _rescale_poles(cl0.observer_poles, cl0.dt, dt)})
        run, _ = run_flat(s, true, true, reference, cl, x0, 0, backend="buffer", plant=plant)
        out.append((dt, run.error))
    return out


def _closed_loop(case: Case, data, notes: list[str]) -> None:
    dt0 = case.config.closed_loop.dt
    base = 2 * dt0
    durations = sorted({max(1, round(T / base)) * base for T in (1.0, 1.5)})
    ref = _reference(case, data, notes, compose(case.system, case.true_residual), durations=durations,
                     model="true")
    errors = closed_loop_errors(case, ref, (2 * dt0, dt0, dt0 / 2))
    _note(notes, "closed-loop errors", ", ".join(f"{1 / dt:g} Hz: {e:.4g}" for dt, e in errors))
    for (dt_a, ea), (dt_b, eb) in zip(errors[:-1], errors[1:]):
        if not (eb <= CLOSED_LOOP_FALL * ea or ea < 1e-10):
            raise Violation(f"the closed-loop error does not fall when the control rate rises from {1 / dt_a:g} Hz "
                            f"to {1 / dt_b:g} Hz: {ea:.4g} → {eb:.4g} (expected at most {CLOSED_LOOP_FALL} ×)")


@dataclass(frozen=True)
class Property:
    """One property of the suite: its name, the paper's statement it checks, its body and when it is skipped."""

    name: str
    paper: str
    statement: str
    body: Callable
    skip: Callable[[Case], str | None] | None = None


#: the suite, in the order it runs
PROPERTIES: dict[str, Property] = {p.name: p for p in (
    Property("consistency", "Assumptions 2, 3", "h_k(x_1…x_k, f̄_k(x_1…x_{k+1})) = x_{k+1} off the singular sets",
             _consistency),
    Property("forward_inverse", "Theorem 3", "(Φ̂, Ψ̂)(F(x, u)) = (x, u) and F(Φ̂(jet)) = jet", _forward_inverse),
    Property("flat_rate", "Theorems 2, 3", "d/dt Φ̂_k(jet) = f̂_k(Φ̂_1…Φ̂_{k+1}), Φ̂_{r+1} = Ψ̂, along references",
             _flat_rate),
    Property("round_trip", "Theorems 2, 3", "f̄ + Δ̂ under Ψ̂ from Φ̂(jet(0)) reproduces y_ref within C dt⁴",
             _round_trip),
    Property("structure", "Definition 1", "D_{x_j} Δ̂_i = 0 for j > i and for undeclared j", _structure),
    Property("twin", "Section 5", "PyTorch residual = CasADi twin to 1e-9", _twin),
    Property("external_model", "Theorem 3", "Φ̂, Ψ̂, F equal with f̄_k / h_k behind casadi.Callback (MX)",
             _external_model),
    Property("singular_sets", "Assumption 2", "points on declared singular sets are flagged singular",
             _singular_sets, _skip_singular),
    Property("symmetry", "Section 5 (data)", "f_p(g x, g u) = D(g x) f_p(x, u) for every declared symmetry g",
             _symmetry, _skip_symmetry),
    Property("closed_loop", "Section 6.2", "true model, no noise: the tracking error falls as the rate rises",
             _closed_loop, _skip_closed_loop),
)}


def profile_name() -> str:
    """The active hypothesis profile (``default`` unless ``--hypothesis-profile`` or ``load_profile`` chose one)."""
    try:
        return settings.get_current_profile_name()
    except AttributeError:  # older hypothesis
        return getattr(settings, "_current_profile", "default") or "default"


def default_examples(name: str, profile: str | None = None) -> int:
    """Examples of property ``name`` under ``profile``: :data:`EXAMPLES`, × :data:`CI_FACTOR` for ``ci``, and for
    another profile scaled by its ``max_examples`` / 100."""
    profile = profile or profile_name()
    base = EXAMPLES[name]
    if profile == "default":
        return base
    if profile == "ci":
        return CI_FACTOR * base
    return max(1, round(base * settings.get_profile(profile).max_examples / 100))


def _seed_for(name: str, system: str) -> int:
    import hypothesis.core

    forced = getattr(hypothesis.core, "global_force_seed", None)
    if forced is not None:  # pytest --hypothesis-seed=N: reproducible, different per property and system
        return random.Random(f"{forced}:{name}:{system}").getrandbits(32)
    return random.getrandbits(32)


def _settings(n: int, phases) -> settings:
    return settings(max_examples=n, deadline=None, database=None, derandomize=False, phases=phases,
                    suppress_health_check=list(HealthCheck), report_multiple_bugs=False,
                    verbosity=Verbosity.quiet, print_blob=False)


def _describe_failure(notes: list[str], exc: BaseException) -> tuple[str, str]:
    msg = str(exc) if isinstance(exc, AssertionError) else f"{type(exc).__name__}: {' '.join(str(exc).split())}"
    return "\n".join(notes), msg


def run_property(name: str, plugin: SystemPlugin, config=None, *, examples: int | None = None,
                 seed: int | None = None, shrink: bool = True, shrink_seconds: float = 30.0,
                 raise_on_failure: bool = True, case: Case | None = None) -> PropertyReport:
    """Check property ``name`` (:data:`PROPERTIES`) of ``plugin`` with configuration ``config`` (a name, an
    ``ExperimentConfig`` or ``None`` for the default) on ``examples`` random examples (default
    :func:`default_examples`), hypothesis seeded with ``seed`` (default: random, or derived from pytest's
    ``--hypothesis-seed``).

    All examples are run and the failing ones counted; then, if one failed and ``shrink``, hypothesis searches
    for a smaller failing example (at most ``shrink_seconds``).  Returns the :class:`PropertyReport`; raises
    :class:`PropertyFailure` with it when the property fails and ``raise_on_failure``.
    """
    if name not in PROPERTIES:
        raise KeyError(f"no property {name!r}; the suite has {list(PROPERTIES)}")
    prop = PROPERTIES[name]
    t0 = time.perf_counter()
    case = case or Case(plugin, config)
    profile = profile_name()
    base = dict(property=name, paper=prop.paper, statement=prop.statement, system=case.system.name,
                config=case.config.name, profile=profile)
    reason = prop.skip(case) if prop.skip else None
    if reason:
        return PropertyReport(**base, status="skipped", reason=reason, seconds=time.perf_counter() - t0)
    n = examples if examples is not None else default_examples(name, profile)
    if n < 1:
        raise ValueError(f"examples must be at least 1, got {n}")
    seed = _seed_for(name, case.system.name) if seed is None else int(seed)
    stats = {"valid": 0, "failed": 0, "rejected": 0, "first": None}
    case.rejections.clear()
    budget = MAX_REJECTIONS_PER_EXAMPLE * n + 30

    def first_pass(data):
        if stats["rejected"] > budget:  # give up drawing: the remaining calls return at once
            return
        notes: list[str] = []
        try:
            prop.body(case, data, notes)
        except HypothesisException:  # a rejected draw, or hypothesis' own control flow
            stats["rejected"] += 1
            raise
        except Exception as e:  # noqa: BLE001 - a violation, or a crash: both are failing examples
            stats["failed"] += 1
            if stats["first"] is None:
                stats["first"] = _describe_failure(notes, e)
            return
        stats["valid"] += 1

    runner = hypothesis_seed(seed)(_settings(n, (Phase.generate,))(given(data=st.data())(first_pass)))
    try:
        runner()
    except Unsatisfiable:
        pass
    except FlakyStrategyDefinition:
        # past the rejection budget the body returns before it draws, which hypothesis, replaying an earlier
        # draw's prefix, reports as an inconsistent strategy: the draws were given up, as intended
        if stats["rejected"] <= budget:
            raise
    tried = stats["valid"] + stats["failed"]
    if tried == 0:
        last = case.rejections[-1] if case.rejections else "no reason recorded"
        rep = PropertyReport(**base, status="failed", examples=0, requested=n, rejected=stats["rejected"], seed=seed,
                             error=f"no valid example could be drawn ({stats['rejected']} rejected); the last "
                                   f"rejection: {last}", seconds=time.perf_counter() - t0)
        if raise_on_failure:
            raise PropertyFailure(rep)
        return rep
    if stats["failed"] == 0:
        return PropertyReport(**base, status="passed", examples=tried, requested=n, rejected=stats["rejected"],
                              seed=seed, seconds=time.perf_counter() - t0)
    counterexample, error = stats["first"]
    shrunk = False
    if shrink:
        final: dict = {}

        def second_pass(data):
            notes: list[str] = []
            try:
                prop.body(case, data, notes)
            except HypothesisException:
                raise
            except Exception as e:
                final["failure"] = _describe_failure(notes, e)
                raise

        runner = hypothesis_seed(seed)(_settings(n, (Phase.generate, Phase.shrink))(
            given(data=st.data())(second_pass)))
        try:
            import hypothesis.internal.conjecture.engine as engine
        except ImportError:  # pragma: no cover - hypothesis internals moved
            engine = None
        old = getattr(engine, "MAX_SHRINKING_SECONDS", None)
        try:
            if old is not None:
                engine.MAX_SHRINKING_SECONDS = shrink_seconds
            runner()
        except Exception:  # noqa: BLE001 - the failure found again, shrunk
            if "failure" in final:
                counterexample, error = final["failure"]
                shrunk = True
        finally:
            if old is not None:
                engine.MAX_SHRINKING_SECONDS = old
    rep = PropertyReport(**base, status="failed", examples=tried, requested=n, failures=stats["failed"],
                         rejected=stats["rejected"], seed=seed, counterexample=counterexample, error=error,
                         shrunk=shrunk, seconds=time.perf_counter() - t0)
    if raise_on_failure:
        raise PropertyFailure(rep)
    return rep


def run_suite(plugin: SystemPlugin, config=None, *, properties: Sequence[str] | None = None,
              examples: int | None = None, seed: int | None = None, shrink: bool = True,
              box: dict[str, tuple[float, float]] | None = None,
              progress: Callable[[PropertyReport], None] | None = None) -> SuiteReport:
    """Every property of :data:`PROPERTIES` (or the named ones) for ``plugin`` on its ``check_region`` (ranges of
    ``box`` replaced); never raises for a failing property (see :attr:`SuiteReport.ok`).  With ``seed``, property
    ``k`` is seeded with ``(seed · 1000003 + k) mod 2³²``; ``progress`` is called with each report as it is made."""
    names = list(PROPERTIES) if properties is None else list(properties)
    unknown = [p for p in names if p not in PROPERTIES]
    if unknown:
        raise KeyError(f"unknown properties {unknown}; the suite has {list(PROPERTIES)}")
    case = Case(plugin, config, box)
    reports = []
    for k, name in enumerate(names):
        s = None if seed is None else (int(seed) * 1_000_003 + k) % 2**32
        rep = run_property(name, plugin, case.config, examples=examples, seed=s, shrink=shrink,
                           raise_on_failure=False, case=case)
        reports.append(rep)
        if progress is not None:
            progress(rep)
    return SuiteReport(system=case.system.name, config=case.config.name, profile=profile_name(), seed=seed,
                       reports=reports)


__all__ = ["CI_FACTOR", "EXAMPLES", "PROPERTIES", "Case", "Property", "PropertyFailure", "PropertyReport",
           "SuiteReport", "Violation", "default_examples", "format_table", "profile_name", "run_property",
           "run_suite"]
