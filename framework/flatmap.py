"""The composer: augmented flat maps ``Φ̂_1 … Φ̂_r``, ``Ψ̂`` (the paper's Theorem 3, eq. ``pert-flat-map-construction``)
and the forward map from a state to the flat jet.

Everything is built symbolically with CasADi from the plugin's nominal inverse
maps ``h_k`` and the residual's blocks ``Δ̂_k``; time derivatives along the jet
are Jacobian-vector products (``casadi.jtimes``), never hand-derived.  The same
code handles SX expressions and MX graphs that call external Functions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from .angles import unwrap
from .errors import NonFiniteError
from .residual import LowerTriangularResidual
from .system import PureFeedbackSystem

Expr = Any


class NotFlatError(ValueError):
    """The composer was given a residual that is not lower-triangular (Definition 1): no flat map exists."""


def is_lower_triangular(residual) -> bool:
    """Whether a residual satisfies Definition 1 (its structure says so; a structure-agnostic model does not)."""
    structure = getattr(residual, "structure", None)
    return bool(getattr(residual, "lower_triangular", True)) and bool(getattr(structure, "lower_triangular", True))


def describe_dependence(residual) -> str:
    """What a non-lower-triangular residual reads, in words."""
    structure = getattr(residual, "structure", None)
    if getattr(residual, "inputs_description", None):
        return residual.inputs_description
    if structure is None:
        return "unknown dependence"
    return "; ".join(f"Δ_{i} reads " + ", ".join(f"x_{j}" if j <= structure.r else "u" for j in deps)
                     for i, deps in sorted(structure.blocks.items()))


def _shift(J: Expr, m: int, r: int, sym) -> Expr:
    """Time derivative of the jet ``[y; ẏ; …; y^(r)]`` as far as it is known: ``[ẏ; …; y^(r); 0]``."""
    return ca.vertcat(J[m:], sym.zeros(m))


@dataclass
class FlatMap:
    """The flatness diffeomorphism ``(Φ̂, Ψ̂)`` of ``f̄ + Δ̂`` and the forward map (Theorem 3).

    * ``phi(jet) -> x`` with ``jet = [y; ẏ; …; y^(r-1)]`` (``r m`` entries), ``x_k = Φ̂_k``;
    * ``psi(jet) -> u`` with ``jet = [y; …; y^(r)]`` (``(r+1) m`` entries), ``u = Ψ̂ = Φ̂_{r+1}``;
    * ``flat(jet) -> (x, u)`` both at once, on the full jet;
    * ``forward(x) -> jet`` with ``z_1 = x_1``, ``z_{k+1} = Σ_j ∂z_k/∂x_j (f̄_j + Δ̂_j)``,
      the jet ``y … y^(r-1)`` of the state under the augmented model;
    * ``forward_full(x, u) -> jet`` including ``y^(r)``.
    """

    system: PureFeedbackSystem
    residual: LowerTriangularResidual | None
    phi: ca.Function
    psi: ca.Function
    flat: ca.Function
    forward: ca.Function
    forward_full: ca.Function
    n_extra: int = 0  #: extra symbolic inputs of every Function (a parametric residual's weights)

    # ------------------------------------------------------------------ numeric entry points
    def jet_names(self, order: int | None = None) -> list[str]:
        """Names of the jet entries ``y, ẏ, …, y^(order)`` (default ``order = r``), e.g. ``py^(2)``."""
        order = self.system.r if order is None else order
        ys = self.system.substate_names[0]
        return [n if k == 0 else f"{n}^({k})" for k in range(order + 1) for n in ys]

    def _checked(self, a: np.ndarray, width: int, what: str, names: list[str]) -> np.ndarray:
        a = np.atleast_2d(np.asarray(a, float))
        if a.ndim != 2 or a.shape[1] != width:
            raise ValueError(f"{what} have {a.shape[-1]} entries per point, expected {width} ({', '.join(names)})")
        bad = ~np.isfinite(a)
        if bad.any():
            i, j = np.argwhere(bad)[0]
            raise NonFiniteError(f"{what}: entry {names[j]} of point {i} is {a[i, j]}; the flat map needs finite "
                                 f"values ({int(bad.sum())} non-finite entries in all)")
        return a

    def state_and_input(self, jets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Evaluate ``(Φ̂, Ψ̂)`` (Theorem 3) on a batch of jets, shape ``(N, (r+1) m)``; returns ``(N, n)`` and
        ``(N, m)``.  Non-finite jet entries are refused with :class:`~flatres.errors.NonFiniteError` naming them."""
        want = (self.system.r + 1) * self.system.m
        jets = self._checked(jets, want, "jets", self.jet_names())
        x, u = self.flat.map(jets.shape[0])(jets.T)
        return np.asarray(x).T, np.asarray(u).T

    def jet_of_state(self, x: np.ndarray) -> np.ndarray:
        """The forward map ``x ↦ (y, …, y^(r-1))`` under ``f̄ + Δ̂`` on a batch of states ``(N, n)``;
        non-finite states are refused, naming the entry."""
        x = self._checked(x, self.system.n, "states", self.system.state_names)
        return np.asarray(self.forward.map(x.shape[0])(x.T)).T

    def along(self, reference, t: np.ndarray, start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(Φ̂, Ψ̂)(jet_ref(t))`` at the times ``t`` with the angle coordinates (``PureFeedbackSystem.periodic``)
        unwrapped along ``t`` and, given ``start`` (a pure-feedback state on the plant's branch), shifted onto
        its branch: the state and input trajectories that the plant follows."""
        s = self.system
        x, u = self.state_and_input(reference.jet(np.asarray(t, float), s.r))
        px, pu = s.periods(s.state_names), s.periods(list(s.input_names))
        if px.any():
            x = unwrap(x, px, start)
        if pu.any():
            u = unwrap(u, pu)
        return x, u


def checked_flat_map(flat_map, system: PureFeedbackSystem, residual, what: str) -> FlatMap:
    """``flat_map`` when it is the flat map ``(Φ̂, Ψ̂)`` (Theorem 3) of ``system`` and ``residual`` themselves (the same
    objects: composed once, passed on), else a one-line :class:`~flatres.errors.UsageError` from ``what``."""
    from .errors import UsageError

    if not isinstance(flat_map, FlatMap):
        raise UsageError(f"{what}: flat_map must be a FlatMap from flatres.flatmap.compose, got "
                         f"{type(flat_map).__name__}")
    if flat_map.system is not system:
        raise UsageError(f"{what}: flat_map is the flat map of another model ({flat_map.system.name}); compose it "
                         f"with the controller's own system {system.name}")
    if flat_map.residual is not residual:
        def name(r):
            return "none (nominal)" if r is None else getattr(r, "name", type(r).__name__)

        raise UsageError(f"{what}: flat_map was composed with another residual ({name(flat_map.residual)}) than the "
                         f"controller's ({name(residual)}); compose it with the same residual object")
    if flat_map.n_extra:
        raise UsageError(f"{what}: flat_map has {flat_map.n_extra} extra symbolic inputs (a parametric flat map); "
                         "give one composed without extra_inputs")
    return flat_map


def flat_rate(flat_map: FlatMap) -> ca.Function:
    """``jet_{r+1} ↦ ([Φ̂; Ψ̂], d/dt [Φ̂; Ψ̂])``: the flat map of Theorem 3 and its time derivative along the
    jet (``DΦ̂ · [ẏ; …; y^(r+1)]`` by ``casadi.jtimes``), used to tell a smooth change between two samples
    from a jump to another branch."""
    s = flat_map.system
    m, r, sym = s.m, s.r, s.symbolic
    J = sym.sym("jet", (r + 2) * m)
    x, u = flat_map.flat(J[: (r + 1) * m])
    xu = ca.vertcat(x, u)
    rate = ca.jtimes(xu, J[: (r + 1) * m], J[m:])
    return ca.Function(f"{s.name}_flat_rate", [J], [xu, rate], ["jet"], ["xu", "rate"])


def compose(system: PureFeedbackSystem, residual: LowerTriangularResidual | None = None,
            extra_inputs: Sequence = ()) -> FlatMap:
    """Build ``Φ̂_k`` recursively (Theorem 3, eq. ``pert-flat-map-construction``):

    ``Φ̂_1(y) = y``,
    ``Φ̂_k = h_{k-1}(Φ̂_1 … Φ̂_{k-1}, DΦ̂_{k-1}·[ẏ; …; y^(k-1)] − Δ̂_{k-1}(Φ̂_1 … Φ̂_{k-1}))``
    for ``k = 2 … r+1``, with ``Ψ̂ = Φ̂_{r+1}``.  With ``residual=None`` this is the
    nominal flat map ``(Φ̄, Ψ̄)`` of Theorem 1.  ``extra_inputs`` are further symbolic inputs of every
    Function (the weights ``θ`` of a parametric residual, so that one expression serves every trained model).
    """
    m, r, sym = system.m, system.r, system.symbolic
    if residual is not None and not is_lower_triangular(residual):
        raise NotFlatError(
            f"residual {getattr(residual, 'name', type(residual).__name__)} of system {system.name} is not "
            f"lower-triangular ({describe_dependence(residual)}): Definition 1 does not hold, so Theorem 2 does not "
            "say that f̄ + Δ is flat and Theorem 3 gives no flat map. It can be simulated (a true plant) and used by "
            "an NMPC, not by the composer, the flatness controller or the planner")
    if residual is not None:
        if residual.m != m or residual.structure.r != r:
            raise ValueError(
                f"residual has m={residual.m}, r={residual.structure.r}; system {system.name} has m={m}, r={r}"
            )
    J = sym.sym("jet", (r + 1) * m)
    Jdot = _shift(J, m, r, sym)
    phis = [J[:m]]
    for k in range(2, r + 2):
        prev = phis[k - 2]
        dprev = ca.jtimes(prev, J, Jdot)
        d = residual.block(k - 1, phis[: k - 1]) if residual is not None else None
        arg = dprev - d if d is not None else dprev
        phis.append(system.h[k - 2](phis[: k - 1], arg))
    x = ca.vertcat(*phis[:r])
    u = phis[r]
    if any(c >= r * m for c in ca.jacobian_sparsity(x, J).get_col()):
        raise RuntimeError(f"system {system.name}: Φ̂_1 … Φ̂_r depend on y^(r); an h_k reads beyond its arguments")
    name = system.name
    Jx = sym.sym("jet", r * m)
    # Φ̂_1 … Φ̂_r do not read y^(r); evaluate them with y^(r) = 0 (inlined for SX)
    ex = list(extra_inputs)
    exn = [f"p{i}" for i in range(len(ex))]
    x_of_jx = ca.Function("phi_full", [J, *ex], [x])(ca.vertcat(Jx, sym.zeros(m)), *ex)
    phi = ca.Function(f"{name}_phi", [Jx, *ex], [x_of_jx], ["jet", *exn], ["x"])
    psi = ca.Function(f"{name}_psi", [J, *ex], [u], ["jet", *exn], ["u"])
    flat = ca.Function(f"{name}_flat", [J, *ex], [x, u], ["jet", *exn], ["x", "u"])

    # forward map: state -> jet under the augmented dynamics
    xs, _ = system.symbols()
    xv = ca.vertcat(*xs[:r])
    uv = xs[r]
    fhat = ca.vertcat(*system.f_hat_blocks(xs, residual))
    zs = [xs[0]]
    for _k in range(1, r + 1):
        zs.append(ca.jtimes(zs[-1], xv, fhat))
    if ca.depends_on(ca.vertcat(*zs[:r]), uv):
        raise RuntimeError(f"system {name}: y … y^(r-1) depend on u; the system is not in pure-feedback form")
    # y … y^(r-1) do not depend on u, but an MX graph can still hold u (a slice of [f̂_1; …; f̂_r]); evaluate at u = 0
    z_of_x = ca.Function("z_full", [xv, uv, *ex], [ca.vertcat(*zs[:r])])(xv, sym.zeros(m), *ex)
    forward = ca.Function(f"{name}_forward", [xv, *ex], [z_of_x], ["x", *exn], ["jet"])
    forward_full = ca.Function(f"{name}_forward_full", [xv, uv, *ex], [ca.vertcat(*zs)], ["x", "u", *exn], ["jet"])
    return FlatMap(system, residual, phi, psi, flat, forward, forward_full, len(ex))


def measured_jet(system: PureFeedbackSystem, residual: LowerTriangularResidual | None, q: int,
                 extra_inputs: Sequence = ()) -> ca.Function:
    """``(x_1 … x_q) ↦ (y, …, y^(q'-1))``, ``q' = min(q, r)``: the part of the forward map that the
    observable sub-states determine (``z_{k+1} = Σ_j ∂z_k/∂x_j (f̄_j + Δ̂_j)`` needs ``x_1 … x_{k+1}``).
    ``extra_inputs``: further symbolic inputs (a parametric residual's ``θ``), as in :func:`compose`."""
    m, r = system.m, system.r
    if not 1 <= q <= r + 1:
        raise ValueError(f"q must be in 1 … r+1 = {r + 1}, got {q}")
    xs, _ = system.symbols()
    xv = ca.vertcat(*xs[:r])
    fhat = ca.vertcat(*system.f_hat_blocks(xs, residual))
    qq = min(q, r)
    zs = [xs[0]]
    for _ in range(1, qq):
        zs.append(ca.jtimes(zs[-1], xv, fhat))
    z = ca.vertcat(*zs)
    known = ca.vertcat(*xs[:q])
    everything = ca.vertcat(xv, xs[r])
    cols = set(ca.jacobian_sparsity(z, everything).get_col())
    if any(c >= q * m for c in cols):
        raise RuntimeError(f"system {system.name}: y … y^({qq - 1}) read sub-states beyond x_{q}")
    rest = everything[q * m :] if q <= r else None
    ex = list(extra_inputs)
    if rest is not None and rest.numel() > 0:
        z = ca.Function("z", [known, rest, *ex], [z])(known, system.symbolic.zeros(rest.numel()), *ex)
    return ca.Function(f"{system.name}_measured_jet", [known, *ex], [z], ["xs", *[f"p{i}" for i in range(len(ex))]],
                       ["jet"])
