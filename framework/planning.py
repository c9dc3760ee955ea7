"""Flat-space trajectory planning with the augmented (learned) model: a plan is a :class:`~flatres.reference.Reference`.

The paper's reason for preserving flatness (Theorem 2) is that the learned model keeps flatness-based
planning: a curve ``y(t)`` in flat-output space *is* a trajectory of ``f̄ + Δ̂``, with state
``x = Φ̂(y, …, y^(r-1))`` and input ``u = Ψ̂(y, …, y^(r))`` (Theorem 3), so no dynamics enter the
optimisation as constraints.  flatres plans

    min_{c, T}  ∫_0^T ‖y^(k)(t)‖² dt + w_T T
    s.t.        y^(j)(0) = y_0^(j),  y^(j)(T) = y_T^(j)               (boundary jets, j = 0 … r)
                y(t_w) = y_w                                          (waypoints, fixed or free t_w)
                u_lb ≤ u_p(Φ̂, Ψ̂)(t_i) ≤ u_ub,  x_lb ≤ x(t_i) ≤ x_ub    (collocation points t_i)
                side of each declared singular set kept with its margin (Assumption 2, e.g. F > 0)

over a clamped B-spline ``y(t) = C b(t / T)`` of degree ``r + 3`` (``C^{r+2}``, so the jet
``y … y^(r+1)`` is exact and the flat map is continuous), with IPOPT through ``casadi.nlpsol`` and
the composed maps inlined.  The boundary jets come from full states through the forward map
(:meth:`flatres.flatmap.FlatMap.jet_of_state`); a coordinate left out of an endpoint is at rest (all
derivatives of the flat output zero, the input of equilibrium).  The solver is built once per
problem structure and model architecture (boundary data, bounds and a learned residual's weights
are parameters), so a second plan costs only the solve.

After solving, the plan is checked on a grid ten times finer than the collocation grid; where a
bound is exceeded between collocation points, the bounds are tightened by the excess and the
problem solved again (up to ``refinements`` times).  A plan that still violates a bound by more than
``tolerance`` (relative) is refused, as is an endpoint or waypoint in a declared singular set or
outside the state bounds.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.interpolate import BSpline, PPoly

from .errors import AdmissionError, UsageError
from .flatmap import FlatMap
from .reference import Reference
from .system import PureFeedbackSystem

_SOLVERS: dict[str, object] = {}

#: the per-point constraints and their Jacobian are compiled with ``-O1`` up to this many SX instructions, and
#: with ``-O0`` above it (the C compiler's time grows much faster than the code's speed at -O1 there)
PLAN_FULL_OPT_MAX = 200_000


# --------------------------------------------------------------------------- the spline
class SplineBasis:
    """The clamped B-spline basis of degree ``degree`` with ``segments`` equal segments on ``s ∈ [0, 1]``."""

    def __init__(self, degree: int, segments: int):
        if degree < 1 or segments < 1:
            raise UsageError(f"a spline needs degree >= 1 and segments >= 1, got {degree}, {segments}")
        self.degree, self.segments = int(degree), int(segments)
        self.knots = np.r_[[0.0] * degree, np.linspace(0.0, 1.0, segments + 1), [1.0] * degree]
        self.n = len(self.knots) - degree - 1
        self._B = BSpline(self.knots, np.eye(self.n), degree, extrapolate=True)
        self._derivs = {0: self._B}
        self._cache: dict = {}

    def design(self, s: np.ndarray, k: int = 0) -> np.ndarray:
        """The ``k``-th ``s``-derivative of every basis function at ``s``: shape ``(len(s), n)``."""
        s = np.atleast_1d(np.asarray(s, float))
        if k > self.degree:
            return np.zeros((s.size, self.n))
        key = (k, s.tobytes()) if s.size <= 4096 else None
        if key is not None and key in self._cache:
            return self._cache[key]
        if k not in self._derivs:
            self._derivs[k] = self._B.derivative(k)
        out = np.atleast_2d(self._derivs[k](s))
        if key is not None:
            self._cache[key] = out
        return out

    def gram(self, k: int) -> np.ndarray:
        """``G_k = ∫_0^1 b^(k)(s) b^(k)(s)ᵀ ds``, exact (Gauss–Legendre with ``degree + 1`` points per segment)."""
        if ("gram", k) in self._cache:
            return self._cache[("gram", k)]
        self._cache[("gram", k)] = G = self._gram(k)
        return G

    def whitening(self, k: int) -> np.ndarray:
        """``W = L^{-T}`` with ``L Lᵀ = G_k + ε G_0`` (Cholesky; ``ε`` makes it definite on the polynomials of degree
        below ``k``, which ``G_k`` does not see): control points ``c = W z`` give the cost ``‖z‖²``."""
        if ("white", k) in self._cache:
            return self._cache[("white", k)]
        G, G0 = self.gram(k), self.gram(0)
        eps = 1e-6 * np.trace(G) / np.trace(G0) if np.trace(G) > 0 else 1.0
        L = np.linalg.cholesky(G + eps * G0)
        self._cache[("white", k)] = W = np.linalg.inv(L.T)
        return W

    def _gram(self, k: int) -> np.ndarray:
        xg, wg = np.polynomial.legendre.leggauss(self.degree + 1)
        edges = np.linspace(0.0, 1.0, self.segments + 1)
        G = np.zeros((self.n, self.n))
        for a, b in zip(edges[:-1], edges[1:]):
            s = 0.5 * (b - a) * xg + 0.5 * (a + b)
            D = self.design(s, k)
            G += (0.5 * (b - a)) * (D.T * wg) @ D
        return G


@dataclass
class Spline:
    """``y(t) = C b(t/T)`` on ``[0, T]`` (beyond it, the end pieces continue): ``coeffs`` ``(m, n)``."""

    basis: SplineBasis
    coeffs: np.ndarray
    T: float

    def jet(self, t: np.ndarray, order: int) -> np.ndarray:
        """``[y; ẏ; …; y^(order)]`` at times ``t``: shape ``(len(t), (order+1) m)`` (exact derivatives)."""
        t = np.atleast_1d(np.asarray(t, float))
        out = [self.coeffs @ self.basis.design(t / self.T, k).T / self.T**k for k in range(order + 1)]
        return np.vstack(out).T

    def pieces(self) -> list[tuple[float, np.ndarray]]:
        """The polynomial pieces in ``t``: ``(t_j, c)`` with ``c`` ``(degree+1, m)``, highest power first."""
        pp = [PPoly.from_spline(BSpline(self.basis.knots * self.T, self.coeffs[a], self.basis.degree))
              for a in range(self.coeffs.shape[0])]
        x = pp[0].x
        keep = [i for i in range(len(x) - 1) if x[i + 1] > x[i]]
        return [(float(x[i]), np.stack([p.c[:, i] for p in pp], axis=1)) for i in keep]

    def reference(self, name: str = "plan", description: str = "") -> Reference:
        """The plan as a :class:`Reference`: a piecewise polynomial CasADi expression of ``t`` whose jet is exact."""
        pieces = self.pieces()
        m = self.coeffs.shape[0]

        def poly(c, t, t0):
            d = t - t0
            out = [c[0, a] for a in range(m)]
            for row in c[1:]:
                out = [out[a] * d + row[a] for a in range(m)]
            return ca.vertcat(*out)

        def expr(t):
            e = poly(pieces[-1][1], t, pieces[-1][0])
            for (t0, c), (t1, _) in zip(reversed(pieces[:-1]), reversed(pieces[1:])):
                e = ca.if_else(t < t1, poly(c, t, t0), e)
            return e

        return Reference(name, m, float(self.T), expr, description or f"planned B-spline, degree "
                         f"{self.basis.degree}, {self.basis.segments} segments, T = {self.T:.6g} s")


_BASES: dict[tuple[int, int], SplineBasis] = {}


def _basis(degree: int, segments: int) -> SplineBasis:
    if (degree, segments) not in _BASES:
        _BASES[(degree, segments)] = SplineBasis(degree, segments)
    return _BASES[(degree, segments)]


# --------------------------------------------------------------------------- requests and results
class Waypoint(BaseModel):
    """A point the plan passes through: flat-output (or any) coordinates by name, at ``t`` (seconds) or free."""

    model_config = ConfigDict(extra="forbid")

    point: dict[str, float]
    t: float | None = Field(None, gt=0, allow_inf_nan=False)


class PlanRequest(BaseModel):
    """What to plan (module docstring): endpoints by coordinate name (others at rest), the duration (or a free
    final time with a time weight), waypoints, the cost's derivative ``k`` (default ``r``: minimum snap for the
    quadrotor), the spline, the collocation density, optional state bounds and the check's tolerance."""

    model_config = ConfigDict(extra="forbid")

    start: dict[str, float] = {}
    goal: dict[str, float] = {}
    duration: float = Field(gt=0, allow_inf_nan=False)
    free_time: bool = False
    #: cost per second of duration with ``free_time`` (positive then: with 0 nothing keeps the duration finite)
    time_weight: float = Field(0.0, ge=0, allow_inf_nan=False)
    via: list[Waypoint] = []
    derivative: int | None = Field(None, ge=1)
    segments: int = Field(6, ge=1, le=64)
    degree: int | None = Field(None, ge=1)
    collocation_per_segment: int = Field(3, ge=1)
    state_bounds: dict[str, tuple[float, float]] = {}
    input_bounds: bool = True
    singular_margin: float = Field(0.0, ge=0)
    tolerance: float = Field(1e-6, gt=0)
    refinements: int = Field(8, ge=0)
    refinement_points: int = Field(6, ge=0)
    max_iter: int = Field(300, gt=0)
    #: IPOPT's Hessian: ``"exact"`` (second derivatives of the whole NLP, expanded to SX and interpreted),
    #: ``"limited-memory"`` (L-BFGS: first derivatives only), or ``"auto"``: exact for a flat map without a learned
    #: (parametric) residual, limited-memory for a learned one, whose exact Hessian over every collocation point
    #: is millions of SX instructions (quad2d: 4.7 million)
    hessian: Literal["auto", "exact", "limited-memory"] = "auto"
    #: with the limited-memory Hessian, compile the per-point constraint function ``(jet, θ) ↦ g`` and its
    #: Jacobian to C (cached on disk by content) and call them at every point, instead of expanding the NLP
    compiled: bool = True

    @model_validator(mode="after")
    def _free_time_needs_a_weight(self) -> "PlanRequest":
        if self.free_time and not self.time_weight > 0:
            raise ValueError("time_weight: a free final time needs a positive cost per second of duration (with 0 "
                             "the smoothness cost ∫‖y^(k)‖² dt falls as the duration grows and nothing keeps it "
                             "finite); for example 1")
        return self


class ConstraintMargin(BaseModel):
    """The smallest margin of one constrained quantity over the fine grid (negative: violated)."""

    name: str
    lower: float | None
    upper: float | None
    min: float
    max: float
    margin: float
    relative_violation: float


class PlanResult(BaseModel):
    """A plan: the spline (knots, degree, coefficients), its duration, cost, solve time and constraint margins."""

    system: str
    model: str
    request: PlanRequest
    flat_output: list[str]
    degree: int
    segments: int
    knots: list[float]
    coefficients: list[list[float]]
    duration: float
    cost: float
    solve_time_s: float
    iterations: int
    status: str
    refinements: int
    fine_grid_points: int
    max_relative_violation: float
    margins: list[ConstraintMargin]
    start_jet: list[float]
    goal_jet: list[float]
    waypoint_times: list[float] = []
    #: how the NLP was solved: the Hessian used and whether the per-point constraints ran as compiled C
    backend: str = ""
    #: with a learned model: where the plan leaves the model's training data (:func:`flatres.domain.along_reference`
    #: on the grid of ``open_loop.dt``): the fraction of the samples outside, the first time and what left
    ood_fraction: float | None = None
    ood_first_t: float | None = None
    ood_where: str | None = None

    def spline(self) -> Spline:
        """The plan's spline."""
        return Spline(SplineBasis(self.degree, self.segments), np.asarray(self.coefficients), self.duration)

    def reference(self, name: str = "plan") -> Reference:
        """The plan as a :class:`~flatres.reference.Reference` for the open loop, the flatness controller, the NMPC."""
        return self.spline().reference(name, f"plan of {self.system} with the {self.model} model, "
                                             f"T = {self.duration:.4g} s")


# --------------------------------------------------------------------------- endpoints
def _names(system: PureFeedbackSystem) -> dict[str, tuple[str, int]]:
    out = {n: ("x", i) for i, n in enumerate(system.state_names)}
    out.update({n: ("u", i) for i, n in enumerate(system.input_names) if n not in out})
    if system.plant is not None:
        for a, n in enumerate(system.plant.state_names):
            out.setdefault(n, ("x", system.plant.state_index[a]))
        for a, (kind, j) in enumerate(system.plant.input_source):
            out.setdefault(system.plant.input_names[a], (kind, j))
    return out


def endpoint(flat_map: FlatMap, spec: Mapping[str, float], what: str = "endpoint",
             margin: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The jet ``(y, …, y^(r))`` of an endpoint given by coordinate names (module docstring), with its
    pure-feedback state and input.  Coordinates left out are at rest: the flat output's derivatives are zero and
    the input is the equilibrium's (``Ψ̂`` of the rest jet).  An endpoint in a declared singular set (Assumption 2)
    or where ``h_k`` does not invert ``f̄_k`` is refused with the reason."""
    s = flat_map.system
    m, r = s.m, s.r
    names = _names(s)
    unknown = [k for k in spec if k not in names]
    if unknown:
        raise UsageError(f"{what}: unknown coordinates {unknown}; coordinates of {s.name} are {sorted(names)}")
    bad = {k: v for k, v in spec.items() if not math.isfinite(v)}
    if bad:
        raise UsageError(f"{what}: coordinates must be finite, got {bad}")
    ys = list(s.substate_names[0])
    jet = np.zeros((r + 1) * m)
    for c, n in enumerate(ys):
        jet[c] = float(spec.get(n, 0.0))
    x, u = flat_map.state_and_input(jet)
    x, u = x[0], u[0]
    others = {k: v for k, v in spec.items() if k not in ys}
    if others:
        # a rest state that is not finite (the unicycle at rest: ω = 0/0) is completed with zeros
        x = np.where(np.isfinite(x), x, 0.0)
        u = np.where(np.isfinite(u), u, 0.0)
        for k, v in others.items():
            kind, j = names[k]
            (x if kind == "x" else u)[j] = v
        jet = np.asarray(flat_map.forward_full(x, u)).ravel()
        if not np.all(np.isfinite(jet)):
            raise UsageError(f"{what} {dict(spec)}: the forward map is not finite there")
    _check_point(s, x, u, what, spec, margin)
    return jet, x, u


def _check_point(s: PureFeedbackSystem, x, u, what: str, spec, margin: float) -> None:
    from .regularity import pointwise

    names = s.coordinate_names
    P = np.r_[x, u][None, :]
    for sset in s.singular_sets:
        d = float(sset.distance(names, P)[0])
        if d <= max(sset.margin, margin):
            coords = ", ".join(f"{c} = {P[0, names.index(c)]:.4g}" for c in sset.where)
            raise AdmissionError(
                f"{what} {dict(spec)} lies in the singular set {sset.describe()} ({coords}, within "
                f"{max(sset.margin, margin):g})" + (f": {sset.reason}" if sset.reason else "")
                + "; the system is not flat there (Assumption 2). Give the endpoint a state away from it"
                + (" (for example a speed)" if any(c.startswith("v") for c in sset.where) else ""))
    for i, b in enumerate(pointwise(s, P), start=1):
        if b["singular"][0]:
            raise AdmissionError(f"{what} {dict(spec)}: block {i} is singular there (Assumption 2, |det| = "
                                 f"{abs(b['det'][0]):.3g})")
        if b["inconsistent"][0]:
            raise AdmissionError(f"{what} {dict(spec)}: h_{i} does not invert f̄_{i} there (Assumption 3); the "
                                 "endpoint is on another branch of the flat map")


# --------------------------------------------------------------------------- the constrained quantities
def _quantities(flat_map: FlatMap, request: PlanRequest, side: np.ndarray, theta=None):
    """Per point: ``(jet, θ) ↦ g`` and the names and bounds of ``g`` (plant inputs, bounded states, the kept side
    of each single-coordinate singular set).  ``θ`` are the weights of a parametric residual (``flat_map``
    composed with ``extra_inputs=[θ]``), empty otherwise."""
    s = flat_map.system
    n, m, r = s.n, s.m, s.r
    J = s.symbolic.sym("jet", (r + 1) * m)
    th = theta if theta is not None else s.symbolic.sym("theta", 0)
    x, u = flat_map.flat(J, *([th] if flat_map.n_extra else []))
    g, names, lo, hi = [], [], [], []
    if request.input_bounds and s.plant is not None:
        _, up = s.pf_to_plant()(x, u)
        ulo, uhi = s.plant_input_bounds
        for a, nm in enumerate(s.plant_input_names):
            if math.isfinite(ulo[a]) or math.isfinite(uhi[a]):
                g.append(up[a])
                names.append(nm)
                lo.append(ulo[a])
                hi.append(uhi[a])
    coords = _names(s)
    xu = ca.vertcat(x, u)
    for nm, (a, b) in request.state_bounds.items():
        if nm not in coords:
            raise UsageError(f"state bound on {nm!r}: coordinates of {s.name} are {sorted(coords)}")
        if not a <= b:
            raise UsageError(f"state bound on {nm!r}: lower {a} above upper {b}")
        kind, j = coords[nm]
        g.append(xu[j if kind == "x" else n + j])
        names.append(nm)
        lo.append(a)
        hi.append(b)
    cn = s.coordinate_names
    for sset, sg in zip(s.singular_sets, side):
        if len(sset.where) != 1 or sg == 0:
            continue
        (c, v), = sset.where.items()
        g.append(sg * (xu[cn.index(c)] - v))
        names.append(f"{c} side of {sset.describe()}")
        lo.append(max(sset.margin, request.singular_margin, 1e-9))
        hi.append(math.inf)
    f = ca.Function("plan_g", [J, th], [ca.vertcat(*g) if g else s.symbolic.zeros(0)], ["jet", "theta"], ["g"])
    return f, names, np.array(lo, float), np.array(hi, float)


_QUANTITIES: dict = {}


def _constraint_function(flat_map: FlatMap, req: PlanRequest, side: np.ndarray):
    """:func:`_quantities` of the flat map, cached: a learned residual's weights enter as a parameter ``θ``, so one
    function (and one solver) serves every model of that architecture."""
    s = flat_map.system
    res = flat_map.residual
    parametric = res is not None and hasattr(res, "parametric")
    arch = (type(res).__name__, repr(res.structure), tuple(res.hidden), res.activation, repr(res.periodic)) \
        if parametric else id(flat_map)
    key = (id(s), arch, req.input_bounds, tuple(sorted(req.state_bounds.items())), req.singular_margin,
           tuple(side))
    hit = _QUANTITIES.get(key)
    if hit is not None and hit[0] is s:
        return hit[1]
    if parametric:
        from .flatmap import compose

        theta = s.symbolic.sym("theta", res.parameter_vector().size)
        out = _quantities(compose(s, res.parametric(theta), extra_inputs=[theta]), req, side, theta)
    else:
        out = _quantities(flat_map, req, side)
    if len(_QUANTITIES) >= 64:
        _QUANTITIES.pop(next(iter(_QUANTITIES)))
    _QUANTITIES[key] = (s, out, flat_map)  # the objects stay alive while their ids are keys
    return out


def _sides(flat_map: FlatMap, x0, u0) -> np.ndarray:
    s = flat_map.system
    cn = s.coordinate_names
    p = np.r_[x0, u0]
    out = []
    for sset in s.singular_sets:
        if len(sset.where) != 1:
            out.append(0.0)
            continue
        (c, v), = sset.where.items()
        out.append(float(np.sign(p[cn.index(c)] - v)))
    return np.array(out)


# --------------------------------------------------------------------------- the planner
def plan(flat_map: FlatMap, request: PlanRequest, model: str = "") -> PlanResult:
    """Plan a trajectory of ``f̄ + Δ̂`` (the flat map's model) for ``request`` (module docstring).

    Raises :class:`~flatres.errors.AdmissionError` with the reason for a request that cannot be met (an endpoint
    or waypoint in a singular set or outside the state bounds, IPOPT finding no feasible plan, a plan that
    violates a bound on the fine grid)."""
    s = flat_map.system
    req = request
    k, degree, basis, (jet0, x0, u0), (jetT, xT, uT), side, theta_val, (gfun, gnames, glo, ghi) = \
        _prepare(flat_map, req)
    ys = list(s.substate_names[0])
    hessian = req.hessian if req.hessian != "auto" else ("limited-memory" if theta_val.size else "exact")
    solver, layout = _build(s, req, basis, k, gfun, len(gnames), theta_val.size, hessian)
    return _solve(flat_map, req, model, k, degree, basis, jet0, jetT, theta_val, gnames, glo, ghi, solver, layout, ys)


def check_request(flat_map: FlatMap, request: PlanRequest) -> None:
    """Every check :func:`plan` makes before it solves (its docstring): endpoints, sides of the singular sets,
    bounds at the endpoints, waypoints; raises as :func:`plan` would, and costs no solve — so that a caller can
    refuse a request before it creates anything (``flatres plan --out``)."""
    _prepare(flat_map, request)


def _prepare(flat_map: FlatMap, req: PlanRequest):
    """The checks and the pieces of a plan that come before the solver (see :func:`check_request`)."""
    s = flat_map.system
    r = s.r
    k = req.derivative if req.derivative is not None else r
    degree = req.degree if req.degree is not None else max(r + 3, k + 1)
    if degree < r + 2:
        raise UsageError(f"spline degree {degree} is below r + 2 = {r + 2}: the jet y … y^(r+1) would not be smooth")
    basis = _basis(degree, req.segments)
    jet0, x0, u0 = endpoint(flat_map, req.start, "start", req.singular_margin)
    jetT, xT, uT = endpoint(flat_map, req.goal, "goal", req.singular_margin)
    side = _sides(flat_map, x0, u0)
    side_goal = _sides(flat_map, xT, uT)
    if np.any((side != side_goal) & (side != 0) & (side_goal != 0)):
        raise AdmissionError("the start and the goal lie on different sides of a declared singular set; a flat "
                             "plan cannot cross it (Assumption 2)")
    res = flat_map.residual
    theta_val = res.parameter_vector() if res is not None and hasattr(res, "parametric") else np.zeros(0)
    gfun, gnames, glo, ghi = _constraint_function(flat_map, req, side)
    for what, (xe, ue) in (("start", (x0, u0)), ("goal", (xT, uT))):
        ge = np.asarray(gfun(flat_map.forward_full(xe, ue), theta_val)).ravel() if len(gnames) else np.zeros(0)
        for nm, v, a, b in zip(gnames, ge, glo, ghi):
            if v < a - 1e-9 * (1 + abs(a)) or v > b + 1e-9 * (1 + abs(b)):
                raise AdmissionError(f"the {what} has {nm} = {v:.6g}, outside its bounds [{a:g}, {b:g}]")
    coords = _names(s)
    ys = list(s.substate_names[0])
    for i, w in enumerate(req.via):
        unknown = [c for c in w.point if c not in coords]
        if unknown:
            raise UsageError(f"waypoint {i}: unknown coordinates {unknown}; coordinates are {sorted(coords)}")
        for c, v in w.point.items():
            if c in req.state_bounds:
                a, b = req.state_bounds[c]
                if not a <= v <= b:
                    raise AdmissionError(f"waypoint {i} has {c} = {v:g}, outside the state bounds [{a:g}, {b:g}]")
        if w.t is not None and not w.t < req.duration:
            raise UsageError(f"waypoint {i} at t = {w.t} s is not inside (0, {req.duration}) s")
        if any(c not in ys for c in w.point):
            raise UsageError(f"waypoint {i}: waypoints constrain the flat output {ys}; got {sorted(w.point)}")
    return k, degree, basis, (jet0, x0, u0), (jetT, xT, uT), side, theta_val, (gfun, gnames, glo, ghi)


def _solve(flat_map: FlatMap, req: PlanRequest, model: str, k: int, degree: int, basis: SplineBasis, jet0, jetT,
           theta_val, gnames, glo, ghi, solver, layout, ys) -> PlanResult:
    """Solve the NLP of :func:`plan` (with continuation and refinement, module docstring) and check the plan."""
    s = flat_map.system
    m, r = s.m, s.r
    gfun = layout["gfun"]  # the compiled one when the NLP calls it
    n_c = basis.n
    # initial guess: the unconstrained minimum of the cost with the boundary conditions (a QP, exact)
    C0 = _unconstrained(basis, k, req.duration, jet0, jetT, m, r)
    T0 = req.duration
    w_times = [w.t / req.duration if w.t is not None else (i + 1) / (len(req.via) + 1) for i, w in enumerate(req.via)]
    wvals = np.concatenate([[w.point.get(n, np.nan) for n in ys] for w in req.via]) if req.via else np.zeros(0)
    wmask = np.isfinite(wvals).astype(float)
    wvals = np.nan_to_num(wvals)
    Z0 = np.linalg.solve(basis.whitening(k), C0.T).T  # z = Lᵀ c: c = W z with W = L^{-T}
    w0 = np.r_[Z0.ravel(), [T0] if req.free_time else [], w_times if layout["free_wp"] else []]
    shrink_lo = np.zeros(len(gnames))
    shrink_hi = np.zeros(len(gnames))
    t_start = time.perf_counter()
    iters, status, refine = 0, "", 0
    fine_s = np.linspace(0.0, 1.0, max(layout["n_coll"] * 10 - 9, 1001))  # ≥ 10× the collocation grid
    n_extra = layout["n_extra"]
    # the refinement points start between the collocation points of the middle segments
    sc = np.linspace(0.0, 1.0, layout["n_coll"])
    mids = 0.5 * (sc[:-1] + sc[1:])
    extra = list(mids[np.linspace(0, mids.size - 1, n_extra).round().astype(int)]) if n_extra else []
    p_base = np.r_[jet0, jetT, theta_val, wvals, wmask, [req.duration]]

    def solve(lo, hi, start):
        xs = np.asarray(extra, float)
        Bx = np.vstack([basis.design(xs, j).T for j in range(r + 1)]) if n_extra else np.zeros((0, 0))
        p = np.r_[p_base, Bx.ravel(order="F")]
        lbg, ubg = layout["bounds"](lo, hi)
        sol = solver(x0=start, p=p, lbx=layout["lbx"], ubx=layout["ubx"], lbg=lbg, ubg=ubg)
        st = solver.stats()
        w = np.asarray(sol["x"]).ravel()
        C = w[: m * n_c].reshape(m, n_c) @ basis.whitening(k).T
        T = float(w[m * n_c]) if req.free_time else req.duration
        spline = Spline(basis, C, T)
        ends = np.max(np.abs(np.r_[spline.jet(np.array([0.0]), r)[0] - jet0, spline.jet(np.array([T]), r)[0] - jetT])
                      / (1 + np.abs(np.r_[jet0, jetT])))
        status = st.get("return_status", "unknown")
        # IPOPT may stop at a solution it cannot improve further ("search direction too small"); such a point is
        # accepted only if it meets the boundary jets and the bounds (checked on the fine grid by the caller)
        ok = st.get("success", False) or (
            status in ("Solved_To_Acceptable_Level", "Search_Direction_Becomes_Too_Small") and ends < 1e-8)
        return w, spline, ok, status, int(st.get("iter_count", 0))

    while True:
        lo_eff = glo + shrink_lo
        hi_eff = ghi - shrink_hi
        w, spline, ok, status, it = solve(lo_eff, hi_eff, w0)
        iters += it
        if not ok and refine == 0:
            # continuation: from bounds that the unconstrained plan meets to the requested ones, warm-starting each
            # problem from the previous solution (bounds are call arguments: the solver is not rebuilt)
            _, _, g0 = _fine_check(Spline(basis, C0, T0), gfun, theta_val, gnames, glo, ghi, fine_s, r, values=True)
            lo0 = np.minimum(lo_eff, g0.min(0) - 0.01 * (1 + np.abs(g0.min(0)))) if g0.size else lo_eff
            hi0 = np.maximum(hi_eff, g0.max(0) + 0.01 * (1 + np.abs(g0.max(0)))) if g0.size else hi_eff
            w, ok = w0, True
            fin_lo, fin_hi = np.isfinite(lo0) & np.isfinite(lo_eff), np.isfinite(hi0) & np.isfinite(hi_eff)
            for lam in (0.25, 0.5, 0.75, 1.0):
                lo_l = lo_eff.copy()
                hi_l = hi_eff.copy()
                lo_l[fin_lo] = (1 - lam) * lo0[fin_lo] + lam * lo_eff[fin_lo]
                hi_l[fin_hi] = (1 - lam) * hi0[fin_hi] + lam * hi_eff[fin_hi]
                w, spline, ok, status, it = solve(lo_l, hi_l, w)
                iters += it
                if not ok:
                    break
        T, C = spline.T, spline.coeffs
        margins, viol, worst = _fine_check(spline, gfun, theta_val, gnames, glo, ghi, fine_s, r)
        if not ok:
            limiting = _limiting(margins)
            raise AdmissionError(
                f"no plan of {s.name} from {dict(req.start)} to {dict(req.goal)} in {req.duration:g} s within the "
                f"bounds: IPOPT ended with {status}" + (f"; the limiting constraint: {limiting}" if limiting else "")
                + " (a longer duration, or wider bounds, may be feasible)")
        if viol <= req.tolerance or refine >= req.refinements:
            break
        refine += 1
        if n_extra:
            # put refinement points where the fine grid exceeds a bound most (local maxima of the excess), keeping
            # the earlier points that are still close to active
            vg = _fine_excess(spline, gfun, theta_val, glo, ghi, fine_s, r)
            peaks = [i for i in range(1, vg.size - 1) if vg[i] > req.tolerance and vg[i] >= vg[i - 1] and
                     vg[i] >= vg[i + 1]] + ([0] if vg[0] > req.tolerance else []) + (
                     [vg.size - 1] if vg[-1] > req.tolerance else [])
            new_s = list(fine_s[sorted(peaks, key=lambda i: -vg[i])])
            keep = [x for x in extra if x not in new_s]
            extra = (new_s + keep)[:n_extra]
            extra += [extra[-1]] * (n_extra - len(extra))
        else:
            for j, mg in enumerate(margins):
                scale = 1 + max(abs(mg.lower or 0), abs(mg.upper or 0))
                if mg.lower is not None and mg.min < mg.lower:
                    shrink_lo[j] += (mg.lower - mg.min) + 0.1 * req.tolerance * scale
                if mg.upper is not None and mg.max > mg.upper:
                    shrink_hi[j] += (mg.max - mg.upper) + 0.1 * req.tolerance * scale
        w0 = w
    solve_time = time.perf_counter() - t_start
    n_x = m * n_c + (1 if req.free_time else 0)
    wp_times = [float(x) * T for x in (w[n_x:] if layout["free_wp"] else [wp.t / req.duration for wp in req.via])]
    if viol > req.tolerance:
        raise AdmissionError(f"the plan violates {worst} on the fine grid by {viol:.3g} (relative), above the "
                             f"tolerance {req.tolerance:g}, after {refine} refinements")
    G = basis.gram(k)
    cost = float(T ** (1 - 2 * k) * np.einsum("an,nk,ak->", C, G, C) + req.time_weight * T)
    return PlanResult(
        system=s.name, model=model, request=req, flat_output=ys, degree=degree, segments=req.segments,
        knots=basis.knots.tolist(), coefficients=C.tolist(), duration=T, cost=cost, solve_time_s=solve_time,
        iterations=iters, status=status, refinements=refine, fine_grid_points=int(fine_s.size),
        max_relative_violation=float(viol), margins=margins, start_jet=jet0.tolist(), goal_jet=jetT.tolist(),
        waypoint_times=wp_times, backend=layout["backend"])


def _fine_excess(spline: Spline, gfun, theta_val, glo, ghi, fine_s, r) -> np.ndarray:
    """The largest relative bound excess over the constrained quantities at each fine-grid point."""
    _, _, G = _fine_check(spline, gfun, theta_val, ["g"] * glo.size, glo, ghi, fine_s, r, values=True)
    if G.size == 0:
        return np.zeros(fine_s.size)
    with np.errstate(invalid="ignore"):
        lo = np.where(np.isfinite(glo), (glo - G) / (1 + np.abs(glo)), -np.inf)
        hi = np.where(np.isfinite(ghi), (G - ghi) / (1 + np.abs(ghi)), -np.inf)
    return np.max(np.maximum(lo, hi), axis=1)


def _limiting(margins: Sequence[ConstraintMargin]) -> str:
    if not margins:
        return ""
    w = max(margins, key=lambda g: g.relative_violation)
    if w.relative_violation <= 0:
        w = min(margins, key=lambda g: g.margin)
    return (f"{w.name} reaches [{w.min:.4g}, {w.max:.4g}] against bounds "
            f"[{w.lower if w.lower is not None else '-inf'}, {w.upper if w.upper is not None else 'inf'}]")


def _fine_check(spline: Spline, gfun, theta_val, gnames, glo, ghi, fine_s, r, values: bool = False):
    """Margins of every constrained quantity on the fine grid, the largest relative violation and where (with
    ``values``: the quantities themselves, ``(len(grid), n_g)``)."""
    if not gnames:
        return ([], 0.0, np.zeros((0, 0))) if values else ([], 0.0, "")
    t = fine_s * spline.T
    jets = spline.jet(t, r)
    G = np.asarray(gfun.map(t.size)(jets.T, np.tile(theta_val[:, None], (1, t.size)))).T
    if values:
        return [], 0.0, G
    margins, viol, worst = [], 0.0, ""
    for j, nm in enumerate(gnames):
        a, b = glo[j], ghi[j]
        col = G[:, j]
        lo_v = (a - col.min()) / (1 + abs(a)) if math.isfinite(a) else -np.inf
        hi_v = (col.max() - b) / (1 + abs(b)) if math.isfinite(b) else -np.inf
        v = float(max(lo_v, hi_v, 0.0)) if np.all(np.isfinite(col)) else float("inf")
        mg = min(col.min() - a if math.isfinite(a) else np.inf, b - col.max() if math.isfinite(b) else np.inf)
        margins.append(ConstraintMargin(name=nm, lower=a if math.isfinite(a) else None,
                                        upper=b if math.isfinite(b) else None, min=float(col.min()),
                                        max=float(col.max()), margin=float(mg), relative_violation=v))
        if v > viol:
            k = int(np.argmin(col) if lo_v >= hi_v else np.argmax(col))
            viol, worst = v, f"{nm} (at t = {t[k]:.4f} s)"
    return margins, viol, worst


def _unconstrained(basis: SplineBasis, k: int, T: float, jet0, jetT, m: int, r: int) -> np.ndarray:
    """``argmin cᵀ G_k c`` subject to the boundary jets, per axis, by the null-space method (the Gram matrix of high
    derivatives is far larger than the boundary rows, so the KKT matrix is badly scaled): ``c = c_p + N z`` with
    ``A c_p = b`` and ``A N = 0``, then ``(Nᵀ G N) z = −Nᵀ G c_p``."""
    import scipy.linalg

    G = basis.gram(k)
    A = np.vstack([basis.design(np.array([0.0]), j) / T**j for j in range(r + 1)]
                  + [basis.design(np.array([1.0]), j) / T**j for j in range(r + 1)])
    N = scipy.linalg.null_space(A)
    C = np.zeros((m, basis.n))
    for a in range(m):
        b = np.r_[[jet0[j * m + a] for j in range(r + 1)], [jetT[j * m + a] for j in range(r + 1)]]
        cp = np.linalg.lstsq(A, b, rcond=None)[0]
        if N.shape[1]:
            H = N.T @ G @ N
            z = np.linalg.lstsq(H, -N.T @ G @ cp, rcond=None)[0]
            C[a] = cp + N @ z
        else:
            C[a] = cp
    return C


def _build(s: PureFeedbackSystem, req: PlanRequest, basis: SplineBasis, k: int, gfun, n_g: int, n_theta: int,
           hessian: str):
    """The NLP, cached by its structure (the per-point function's expression, the spline, the options):
    decision variables ``vec(C)``, and ``T`` and the waypoint times when free; boundary jets, waypoints,
    bounds and the residual's weights are parameters.  With the limited-memory Hessian and
    ``PlanRequest.compiled`` the per-point function and its Jacobian are C (:func:`flatres.ccode.with_jacobian`)
    and the NLP, an MX graph, calls them at every point; otherwise the NLP is expanded to SX."""
    m, r = s.m, s.r
    n_coll = req.segments * req.collocation_per_segment + 1
    n_wp = len(req.via)
    free_wp = any(w.t is None for w in req.via)
    fixed_t = tuple(w.t for w in req.via) if not free_wp else ()
    key_src = repr((s.name, m, r, gfun.serialize(), n_theta, basis.degree, basis.segments, k, req.free_time,
                    n_coll, n_wp, free_wp, fixed_t, req.duration if n_wp and not free_wp else 0.0, n_g,
                    req.time_weight, req.max_iter, hessian, req.refinement_points, req.compiled))
    key = hashlib.sha256(key_src.encode()).hexdigest()
    n_c = basis.n
    lbx = np.r_[np.full(m * n_c, -np.inf), [1e-3 * req.duration] if req.free_time else [],
                np.full(n_wp, 1e-3) if free_wp else []]
    ubx = np.r_[np.full(m * n_c, np.inf), [np.inf] if req.free_time else [],
                np.full(n_wp, 1 - 1e-3) if free_wp else []]
    n_bc = 2 * (r + 1) * m
    order_rows = max(n_wp - 1, 0) if free_wp else 0
    n_extra = req.refinement_points if n_g else 0
    n_pts = n_coll + n_extra

    def bounds(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``lbg, ubg`` for per-point bounds ``lo, hi`` (they are call arguments: no rebuild when they change)."""
        return (np.r_[np.zeros(n_bc + n_wp * m), np.tile(lo, n_pts), np.full(order_rows, 1e-3)],
                np.r_[np.zeros(n_bc + n_wp * m), np.tile(hi, n_pts), np.full(order_rows, np.inf)])

    layout = {"lbx": lbx, "ubx": ubx, "bounds": bounds, "n_coll": n_coll, "free_wp": free_wp, "n_extra": n_extra}
    if key in _SOLVERS:
        solver, layout["gfun"], layout["backend"] = _SOLVERS[key]
        return solver, layout
    gcall, backend = gfun, f"IPOPT, {hessian} Hessian, NLP expanded to SX"
    if hessian == "limited-memory" and req.compiled and n_g:
        from .ccode import BuildError, with_jacobian

        # -O1, or -O0 for a large expression (a 64×64 network through quad3d's flat map: 46 thousand SX
        # instructions and 323 thousand in the Jacobian, which -O1 had not built after 20 minutes)
        size = gfun.n_instructions() + gfun.jacobian().n_instructions() if gfun.is_a("SXFunction") else 0
        level = 1 if size <= PLAN_FULL_OPT_MAX else 0
        try:
            gcall, _ = with_jacobian(gfun, level, "plan")
            backend = (f"IPOPT, {hessian} Hessian, per-point constraints and their Jacobian compiled to C"
                       + (f" (-O0: {size} SX instructions)" if level == 0 else ""))
        except BuildError as e:
            backend += f" (per-point constraints interpreted: {e})"
    c = ca.MX.sym("z", m * n_c)
    # the decision variables are whitened control points, z = Lᵀ c with L Lᵀ = G_k + ε G_0: the cost is ‖z‖²
    # (up to the time scaling) and the k-th derivatives, which the inputs are made of, are of order one per unit z
    C = ca.mtimes(ca.reshape(c, n_c, m).T, ca.DM(basis.whitening(k).T))  # (m, n_c) control points
    T = ca.MX.sym("T") if req.free_time else None
    tw = ca.MX.sym("tw", n_wp) if free_wp else None
    jet0 = ca.MX.sym("jet0", (r + 1) * m)
    jetT = ca.MX.sym("jetT", (r + 1) * m)
    theta = ca.MX.sym("theta", n_theta)
    wv = ca.MX.sym("wv", n_wp * m)
    wmask = ca.MX.sym("wmask", n_wp * m)
    Tpar = ca.MX.sym("Tpar")
    # the basis at the refinement points (where the fine check found a bound exceeded): their values b^(j)(s_e) are
    # parameters, computed numerically, so moving the points needs no rebuild and costs no symbolic basis
    se = ca.MX.sym("b_extra", basis.n * n_extra * (r + 1))
    Tv = T if T is not None else Tpar
    bc = []  # boundary jets, order by order, axis-interleaved like the jet
    for sv, jv in ((0.0, jet0), (1.0, jetT)):
        for j in range(r + 1):
            bc.append(ca.mtimes(C, ca.DM(basis.design(np.array([sv]), j).T)) / Tv**j - jv[j * m : (j + 1) * m])
    wp = []  # waypoints on the flat output (free times: the basis as an expression of s)
    for i, w in enumerate(req.via):
        b = _basis_expr(basis, tw[i]) if free_wp else ca.DM(basis.design(np.array([w.t / req.duration]), 0).T)
        wp.append(wmask[i * m : (i + 1) * m] * (ca.mtimes(C, b) - wv[i * m : (i + 1) * m]))
    sc = np.linspace(0.0, 1.0, n_coll)
    jets = ca.vertcat(*[ca.mtimes(C, ca.DM(basis.design(sc, j).T)) / Tv**j for j in range(r + 1)])
    if n_extra:
        B = ca.reshape(se, n_c * (r + 1), n_extra)  # rows: b^(0)(s) … b^(r)(s) stacked, one column per point
        jets_e = ca.vertcat(*[ca.mtimes(C, B[j * n_c : (j + 1) * n_c, :]) / Tv**j for j in range(r + 1)])
        jets = ca.horzcat(jets, jets_e)
    G = ca.vec(gcall.map(n_pts)(jets, ca.repmat(theta, 1, n_pts))) if n_g else ca.MX.zeros(0)
    Gk = ca.DM(basis.gram(k))
    cost = Tv ** (1 - 2 * k) * ca.sum1(ca.sum2(ca.mtimes(C, Gk) * C))
    if req.time_weight:
        cost = cost + req.time_weight * Tv
    order = [tw[i + 1] - tw[i] for i in range(n_wp - 1)] if free_wp else []
    g = ca.vertcat(*bc, *wp, G, *order)
    x = ca.vertcat(c, *([T] if T is not None else []), *([tw] if free_wp else []))
    p = ca.vertcat(jet0, jetT, theta, wv, wmask, Tpar, se)
    opts = {"print_time": False, "expand": gcall is gfun,
            "ipopt": {"print_level": 0, "sb": "yes", "max_iter": req.max_iter, "tol": 1e-9,
                                           "constr_viol_tol": 1e-10, "hessian_approximation": hessian,
                                           "linear_solver": "mumps"}}
    solver = ca.nlpsol("plan", "ipopt", {"x": x, "p": p, "f": cost, "g": g}, opts)
    _SOLVERS[key] = (solver, gcall, backend)
    layout["gfun"], layout["backend"] = gcall, backend
    return solver, layout


def _basis_jet_function(basis: SplineBasis, r: int) -> ca.Function:
    """``s ↦ [b(s); b'(s); …; b^(r)(s)]`` (``s``-derivatives) as a CasADi Function of a symbolic ``s``."""
    sv = ca.SX.sym("s")
    b = _basis_expr(basis, sv)
    ders = [b]
    for _ in range(r):
        ders.append(ca.jacobian(ders[-1], sv))
    return ca.Function("basis_jet", [sv], [ca.vertcat(*ders)])


def _basis_expr(basis: SplineBasis, s):
    """The basis vector ``b(s)`` as a CasADi expression of a symbolic ``s`` (for free waypoint times)."""
    cols = []
    for i in range(basis.n):
        coef = np.zeros(basis.n)
        coef[i] = 1.0
        pp = PPoly.from_spline(BSpline(basis.knots, coef, basis.degree))
        x = pp.x
        keep = [j for j in range(len(x) - 1) if x[j + 1] > x[j]]
        e = None
        for j in reversed(keep):
            d = s - x[j]
            v = pp.c[0, j]
            for row in pp.c[1:, j]:
                v = v * d + row
            e = v if e is None else ca.if_else(s < x[j + 1], v, e)
        cols.append(e)
    return ca.vertcat(*cols)
