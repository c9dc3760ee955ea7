"""Hypothesis strategies for any system plugin: points of its region, residual structures, neural residuals and
smooth references.

Every strategy takes the system (a :class:`~flatres.system.PureFeedbackSystem`) and the plugin's
``check_region`` box, so a third-party plugin gets the same search as the built-in systems:

* :func:`region_points`: points ``[x; u]`` of the box away from the declared singular sets
  (``PureFeedbackSystem.singular_sets``, Assumption 2), :func:`singular_points`: points on one of them;
* :func:`structures`: lower-triangular residual structures for ``(m, r)`` (Definition 1): which blocks
  ``Δ_i`` exist and which of ``x_1 … x_i`` each reads;
* :func:`neural_residuals`: :class:`~flatres.residual.NeuralResidual` s (Section 5) of random depth, width,
  activation and weights of a chosen output scale, reading the system's angles through ``(cos, sin)``;
* :func:`references`: smooth flat-output references ``y_ref(t)`` (sums of a few sinusoids: oscillations,
  orbits, sweeps) whose ``(Φ̂, Ψ̂)(jet_ref(t))`` (Theorem 3) stays inside the box, with a minimum speed
  where the system is not flat at rest, and admitted by :func:`flatres.admission.check_reference`.

Drawn residuals and references carry a ``description`` (the numbers that rebuild them) for the
counterexamples the properties print.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import casadi as ca
import numpy as np
from hypothesis import assume
from hypothesis import strategies as st

from ..reference import Reference
from ..residual import ACTIVATIONS, NeuralResidual, ResidualStructure, periodic_inputs
from ..system import PureFeedbackSystem

Box = dict[str, tuple[float, float]]


class FlatMapFailsInRegion(AssertionError):
    """Along a reference whose ``(Φ̂, Ψ̂)`` (Theorem 3) stays inside the plugin's ``check_region`` and away from its
    declared singular sets, the reference admission finds a branch jump, a failure of consistency
    (Assumption 3) or of regularity (Assumption 2), or a non-finite value: the model is wrong where it should be
    a diffeomorphism, so the reference is not skipped and the property that drew it fails."""


class RejectionLog(list):
    """Why drawn examples were rejected (one line each), with a short ``repr`` (hypothesis prints arguments)."""

    def __repr__(self) -> str:
        return f"<{len(self)} rejections>"


#: admission conditions that a reference inside the region, off the declared singular sets, must never fail
MODEL_CONDITIONS = {"branch-jump", "consistency", "regularity", "non-finite"}


def periods_of(system: PureFeedbackSystem, names: Sequence[str]) -> np.ndarray:
    """The declared period of each named coordinate (``PureFeedbackSystem.periodic``), 0 where not periodic."""
    periodic = getattr(system, "periodic", {}) or {}
    return np.array([float(periodic.get(n, 0.0)) for n in names])


def fmt(names: Sequence[str], values) -> str:
    """``name=value`` pairs with 6 significant digits."""
    return ", ".join(f"{n}={float(v):.6g}" for n, v in zip(names, np.ravel(values)))


def _floats(lo: float, hi: float):
    if lo == hi:
        return st.just(float(lo))
    return st.floats(float(lo), float(hi), allow_nan=False, allow_infinity=False)


def box_arrays(box: Box, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of ``box`` for ``names``; a clear error names a coordinate without a range."""
    missing = [n for n in names if n not in box]
    if missing:
        raise KeyError(f"the region gives no range for {missing}; every coordinate needs one")
    return (np.array([box[n][0] for n in names], float), np.array([box[n][1] for n in names], float))


def singular_distance(system: PureFeedbackSystem, point: np.ndarray) -> list[tuple[object, float]]:
    """``(singular set, distance)`` for each declared singular set, at a point ``[x; u]``."""
    names = system.coordinate_names
    return [(s, float(s.distance(names, point[None])[0])) for s in getattr(system, "singular_sets", ())]


@st.composite
def region_points(draw, system: PureFeedbackSystem, box: Box, names: Sequence[str] | None = None) -> np.ndarray:
    """A point of ``box`` over ``names`` (default: all coordinates ``[x; u]``), each coordinate uniform in its
    range, kept only when it is farther than the margin from every declared singular set (Assumption 2):
    the points where the model must be regular and consistent."""
    names = list(system.coordinate_names if names is None else names)
    lo, hi = box_arrays(box, names)
    p = np.array([draw(_floats(a, b)) for a, b in zip(lo, hi)])
    if names == system.coordinate_names:
        for sset, d in singular_distance(system, p):
            assume(d > max(sset.margin, 1e-9))
    return p


@st.composite
def singular_points(draw, system: PureFeedbackSystem, box: Box, singular_set) -> np.ndarray:
    """A point ``[x; u]`` exactly on ``singular_set`` (its named coordinates at their values), the other
    coordinates uniform in ``box``: where the regularity check (Assumption 2) must fail."""
    names = system.coordinate_names
    lo, hi = box_arrays(box, names)
    p = np.array([draw(_floats(a, b)) for a, b in zip(lo, hi)])
    for c, v in singular_set.where.items():
        p[names.index(c)] = v
    return p


@st.composite
def structures(draw, r: int) -> ResidualStructure:
    """A random lower-triangular structure (Definition 1) for ``r`` blocks: a non-empty set of blocks ``i``,
    each reading a non-empty subset of ``x_1 … x_i``."""
    blocks = draw(st.lists(st.integers(1, r), min_size=1, max_size=r, unique=True))
    out = {}
    for i in sorted(blocks):
        deps = draw(st.lists(st.integers(1, i), min_size=1, max_size=i, unique=True))
        out[i] = tuple(sorted(deps))
    return ResidualStructure(r=r, blocks=out)


def _nominal_rms(system: PureFeedbackSystem, box: Box, n: int = 64) -> np.ndarray:
    """The rms of each component of the nominal ``ẋ = f̄(x, u)`` at ``n`` points drawn uniformly in ``box``
    (a fixed sample), 1 where it is zero or the box does not give the inputs."""
    try:
        lo, hi = box_arrays(box, system.coordinate_names)
    except KeyError:
        return np.ones(system.n)
    pts = np.random.default_rng(0).uniform(lo, hi, (n, lo.size))
    xdot = np.asarray(system.dynamics().map(n)(pts[:, : system.n].T, pts[:, system.n:].T)).T
    rms = np.sqrt(np.mean(xdot ** 2, axis=0))
    return np.where(np.isfinite(rms) & (rms > 0), rms, 1.0)


@st.composite
def neural_residuals(draw, system: PureFeedbackSystem, box: Box, scale: float = 0.05,
                     structure: ResidualStructure | None = None, max_depth: int = 2,
                     max_width: int = 12) -> NeuralResidual:
    """A float64 :class:`~flatres.residual.NeuralResidual` ``Δ̂_Θ`` (Section 5) for ``system``: a random
    structure (:func:`structures`, or ``structure``), 1 … ``max_depth`` hidden layers of 1 … ``max_width``
    units, a random smooth activation, weights ``N(0, g²/fan_in)`` with a random gain ``g`` in [0.5, 2],
    inputs normalised by the box, outputs of size up to ``scale`` (units of ``ẋ_i``: small enough that the
    augmented model stays regular on the region), and up to ``scale`` times the rms of the nominal ``ẋ_i`` over
    the box where that is below 1 (:func:`_nominal_rms`).  The system's angles enter through ``(cos, sin)``
    features (:func:`~flatres.residual.periodic_inputs`), as the trainer builds them."""
    s = structure if structure is not None else draw(structures(system.r))
    depth = draw(st.integers(1, max_depth))
    hidden = [draw(st.integers(1, max_width)) for _ in range(depth)]
    activation = draw(st.sampled_from(sorted(ACTIVATIONS)))
    gain = draw(st.floats(0.5, 2.0))
    out_scale = scale * draw(st.floats(0.1, 1.0))
    seed = draw(st.integers(0, 2**16 - 1))
    periodic = periodic_inputs(system, s)
    res = NeuralResidual(s, system.m, hidden, activation, **({"periodic": periodic} if periodic else {}))
    res.module.double()
    rng = np.random.default_rng(seed)
    lo, hi = box_arrays(box, system.state_names)
    centre, half = 0.5 * (lo + hi), np.where(hi > lo, 0.5 * (hi - lo), 1.0)
    import torch

    m = system.m
    # the outputs in the units of ẋ_i, at most `out_scale` and at most `out_scale` times the rms of the nominal
    # ẋ_i over the box: a system whose ẋ_i is tiny (a torque rate of 1e-3 N m/s) gets a residual of its own size,
    # not one that swamps its nominal dynamics
    size = _nominal_rms(system, box)
    with torch.no_grad():
        for i, deps in s.blocks.items():
            blk = res.module[str(i)]
            for layer in blk.layers:
                fan_in = layer.weight.shape[1]
                layer.weight.copy_(torch.as_tensor(rng.normal(0, gain / math.sqrt(fan_in), layer.weight.shape)))
                layer.bias.copy_(torch.as_tensor(rng.normal(0, 0.1 * gain, layer.bias.shape)))
            cols = [(j - 1) * m + c for j in deps for c in range(m)]
            per = getattr(blk, "periodic", {}) or {}
            mean, std = [], []
            for a, col in enumerate(cols):
                if a in per:  # (cos, sin) features: already of size 1
                    mean += [0.0, 0.0]
                    std += [1.0, 1.0]
                else:
                    mean.append(centre[col])
                    std.append(half[col])
            o = out_scale * np.minimum(1.0, size[(i - 1) * m: i * m])
            blk.set_normalisation(mean, std, rng.normal(0, 0.5, m) * o, o)
    feats = ""
    if periodic:
        names = system.state_names
        feats = "; angles through (cos, sin): " + ", ".join(
            f"Δ_{i}: " + " ".join(names[(s.blocks[i][a // m] - 1) * m + a % m] for a in sorted(d))
            for i, d in sorted(periodic.items()))
    res.description = (f"NeuralResidual structure {dict(sorted(s.blocks.items()))}, hidden {hidden}, {activation}, "
                       f"weight gain {gain:.4g}, output scale {out_scale:.4g}, weight seed {seed}{feats}")
    return res


# --------------------------------------------------------------------------- references
class _Design:
    """A random reference before it is fitted into the region: ``y(t) = c + w ⊙ a·(Σ_k A_k ⊙ sin(ω_k t' + φ_k)
    + v ⊙ (t' − T/2))`` with ``t' = T/2 + s (t − T/2)`` (time scale ``s``, amplitude scale ``a``)."""

    def __init__(self, family: str, duration: float, centre: np.ndarray, half: np.ndarray,
                 terms: list[tuple[np.ndarray, float, np.ndarray]], drift: np.ndarray):
        self.family, self.duration, self.centre, self.half = family, duration, centre, half
        self.terms, self.drift = terms, drift

    def reference(self, time_scale: float = 1.0, amplitude: float = 1.0) -> Reference:
        """The flat-output reference ``y_ref(t)`` (Section 6) at time scale ``s`` and amplitude scale ``a``."""
        T, c, w, terms, v = self.duration, self.centre, self.half, self.terms, self.drift
        s, a = float(time_scale), float(amplitude)

        def expr(t):
            tt = 0.5 * T + s * (t - 0.5 * T)
            rows = []
            for j in range(c.size):
                e = v[j] * (tt - 0.5 * T)
                for A, om, ph in terms:
                    if A[j] != 0.0:
                        e = e + A[j] * ca.sin(om * tt + ph[j])
                rows.append(c[j] + w[j] * a * e)
            return ca.vertcat(*rows)

        return Reference(f"random_{self.family}", c.size, T, expr, self.describe(s, a))

    def describe(self, s: float = 1.0, a: float = 1.0) -> str:
        """Every number of the reference (module docstring of :class:`_Design`)."""
        def vec(x):
            return "(" + ", ".join(f"{float(v):.4g}" for v in x) + ")"
        terms = "; ".join(f"A {vec(A)} ω {om:.4g} φ {vec(ph)}" for A, om, ph in self.terms)
        return (f"{self.family} reference, T = {self.duration:g} s: y = c + w⊙a(Σ A sin(ω t' + φ) + v (t' − T/2)), "
                f"t' = T/2 + s (t − T/2); c {vec(self.centre)}, w {vec(self.half)}, a {a:g}, s {s:g}, "
                f"v {vec(self.drift)}; terms {terms}")


@st.composite
def _designs(draw, m: int, centre: np.ndarray, half: np.ndarray, durations: Sequence[float],
             families: Sequence[str]) -> _Design:
    T = float(draw(st.sampled_from(list(durations))))
    family = draw(st.sampled_from(list(families)))
    c = centre + half * np.array([draw(st.floats(-0.3, 0.3)) for _ in range(m)])
    n_terms = draw(st.integers(1, 3))
    terms: list[tuple[np.ndarray, float, np.ndarray]] = []
    drift = np.zeros(m)

    def phases():
        return np.array([draw(st.floats(0.0, 2 * math.pi)) for _ in range(m)])

    if family == "oscillation":  # a few sinusoids per axis, total amplitude up to 0.6 of the half-width
        A_tot = draw(st.floats(0.1, 0.6))
        amps = np.array([[draw(st.floats(0.0, 1.0)) for _ in range(m)] for _ in range(n_terms)])
        amps = A_tot * amps / np.maximum(amps.sum(0), 1.0)
        for k in range(n_terms):
            cycles = draw(st.floats(0.2, 2.0))
            terms.append((amps[k], 2 * math.pi * cycles / T, phases()))
    else:
        a_ax, b_ax = (0, 1) if m >= 2 else (0, 0)
        if m > 2:
            a_ax = draw(st.integers(0, m - 1))
            b_ax = draw(st.integers(0, m - 2))
            b_ax += b_ax >= a_ax
        if family == "orbit":  # an ellipse in two axes: the speed never falls below 0.7 ω min(ρ) (scaled)
            ra, rb = draw(st.floats(0.25, 0.6)), draw(st.floats(0.25, 0.6))
            turn = draw(st.sampled_from([1.0, -1.0]))
            phi0 = draw(st.floats(0.0, 2 * math.pi))
            om = 2 * math.pi * draw(st.floats(0.6, 1.5)) / T
            A, ph = np.zeros(m), np.zeros(m)
            A[a_ax], ph[a_ax] = ra, phi0 + 0.5 * math.pi
            A[b_ax], ph[b_ax] = turn * rb, phi0
            for j in range(m):
                if j not in (a_ax, b_ax):
                    A[j], ph[j] = draw(st.floats(0.0, 0.3)), draw(st.floats(0.0, 2 * math.pi))
            terms.append((A, om, ph))
            for h in range(2, n_terms + 1):  # harmonics: Σ h |A_h| ≤ 0.3 min(ρ)
                Ah = np.array([draw(st.floats(0.0, 0.15 * min(ra, rb) / h)) for _ in range(m)])
                terms.append((Ah, h * om, phases()))
        else:  # sweep: a line through the region, slightly bent
            psi = draw(st.floats(0.0, 2 * math.pi))
            length = draw(st.floats(0.6, 1.2))
            direction = np.zeros(m)
            if m >= 2:
                direction[a_ax], direction[b_ax] = math.cos(psi), math.sin(psi)
            else:
                direction[0] = 1.0 if math.cos(psi) >= 0 else -1.0
            drift = length * direction / T
            for _ in range(n_terms - 1):
                cycles = draw(st.floats(0.2, 1.5))
                Ah = np.array([draw(st.floats(0.0, 0.05)) for _ in range(m)])
                terms.append((Ah, 2 * math.pi * cycles / T, phases()))
    return _Design(family, T, c, half, terms, drift)


#: the (time scale, amplitude scale) tried in turn to fit a drawn reference into the region
LADDER = ((1.0, 1.0), (0.6, 1.0), (1.6, 1.0), (1.0, 0.5), (0.6, 0.5), (0.35, 1.0), (2.5, 1.0), (0.35, 0.5),
          (1.6, 0.5), (2.5, 0.5))


def outside_region(system: PureFeedbackSystem, box: Box, X: np.ndarray, U: np.ndarray,
                   t: np.ndarray) -> str | None:
    """Why ``(x(t), u(t))`` (rows along ``t``) leaves ``box`` (the first coordinate and time), or ``None``.
    Angle coordinates are compared modulo their period; a range that spans a whole period holds every angle."""
    names = system.coordinate_names
    P = np.hstack([X, U])
    if not np.isfinite(P).all():
        k, j = np.argwhere(~np.isfinite(P))[0]
        return f"{names[j]} is not finite at t = {t[k]:.4g} s"
    lo, hi = box_arrays(box, names)
    per = periods_of(system, names)
    for j, n in enumerate(names):
        v = P[:, j]
        if per[j] > 0:
            if hi[j] - lo[j] >= per[j] * (1 - 1e-9):
                continue
            v = lo[j] + np.mod(v - lo[j], per[j])
        tol = 1e-9 * (1 + abs(hi[j] - lo[j]))
        bad = np.flatnonzero((v < lo[j] - tol) | (v > hi[j] + tol))
        if bad.size:
            k = int(bad[0])
            return f"{n} = {P[k, j]:.4g} outside [{lo[j]:g}, {hi[j]:g}] at t = {t[k]:.4g} s"
    return None


def needs_motion(system: PureFeedbackSystem, flat_map, box: Box) -> bool:
    """Whether the flat output at rest in the middle of the box leaves the region: a system that is not flat at
    rest (a unicycle: ``v = 0`` is singular) needs references with a minimum speed (orbits and sweeps)."""
    lo, hi = box_arrays(box, list(system.substate_names[0]))
    jet = np.zeros((system.r + 1) * system.m)
    jet[: system.m] = 0.5 * (lo + hi)
    try:
        x, u = flat_map.flat(jet)
    except RuntimeError:
        return True
    return outside_region(system, box, np.asarray(x).T, np.asarray(u).T, np.zeros(1)) is not None


@st.composite
def references(draw, system: PureFeedbackSystem, flat_map, box: Box, durations: Sequence[float] = (2.0, 3.0),
               admit: bool = True, n_check: int = 160, families: Sequence[str] | None = None,
               rejections: RejectionLog | None = None, model: str = "under test") -> Reference:
    """A smooth reference ``y_ref(t)``, ``t ∈ [0, T]`` (``T`` from ``durations``), for the flat map ``(Φ̂, Ψ̂)``
    of ``flat_map`` (Theorem 3): a sum of a few sinusoids (``oscillation``), an ellipse with harmonics
    (``orbit``) or a bent line (``sweep``) around a random point of the box of ``y = x_1``.  Systems that are
    not flat at rest (:func:`needs_motion`) get orbits and sweeps only, whose speed is bounded below.

    The drawn reference is fitted by the time and amplitude scales of :data:`LADDER`, and the first scale
    whose ``(Φ̂, Ψ̂)`` stays in ``box`` on ``n_check`` samples (angles modulo their period) and, with
    ``admit``, that :func:`flatres.admission.check_reference` admits (Assumption 2 along the reference,
    declared singular sets, consistency, no branch jump, plant input bounds) is returned; if none fits, the
    example is rejected and the reason appended to ``rejections`` (a :class:`RejectionLog`).  Inside the region,
    a branch jump, a consistency or regularity failure or a non-finite value (:data:`MODEL_CONDITIONS`) is a bug
    of the model (an ``atan2`` heading whose angle is not declared periodic, a wrong ``h_k``), not a reference
    to skip: it raises :class:`FlatMapFailsInRegion`."""
    m = system.m
    ys = list(system.substate_names[0])
    lo, hi = box_arrays(box, ys)
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    if families is None:
        moving = needs_motion(system, flat_map, box)
        families = (("orbit", "sweep") if m >= 2 else ("sweep",)) if moving else \
            (("oscillation", "orbit", "sweep") if m >= 2 else ("oscillation", "sweep"))
    design = draw(_designs(m, centre, half, durations, families))
    t = np.linspace(0.0, design.duration, n_check)
    why = None
    for s, a in LADDER:
        ref = design.reference(s, a)
        jets = ref.jet(t, system.r)
        X, U = (np.asarray(v).T for v in flat_map.flat.map(t.size)(jets.T))
        why = outside_region(system, box, X, U, t)
        if why is not None:
            continue
        if admit:
            from ..admission import check_reference

            rep = check_reference(flat_map, ref, model=model)
            if not rep.ok:
                bugs = [f for f in rep.failures if f.condition in MODEL_CONDITIONS]
                if bugs:
                    hint = " (an angle not declared in PureFeedbackSystem.periodic?)" if any(
                        f.condition == "branch-jump" for f in bugs) else ""
                    raise FlatMapFailsInRegion(
                        f"(Φ̂, Ψ̂) fail along a reference that stays inside check_region: {rep.message()}{hint}; "
                        f"the reference: {ref.description}")
                why = rep.message()
                continue
        return ref
    if rejections is not None:
        rejections.append(f"{design.describe()}: {why}")
    assume(False)
    raise AssertionError("unreachable")  # pragma: no cover
