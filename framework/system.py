"""Pure-feedback systems (the paper's Assumption 1, eq. ``flat-PFF``) and their plant view.

A :class:`PureFeedbackSystem` holds the nominal blocks ``f̄_i`` and the inverse maps
``h_k`` of Assumption 3 as CasADi-traceable callables.  Every callable receives a
*list of sub-states* so that block ``i`` can, by construction, only see
``x_1 … x_{i+1}`` (``x_{r+1} := u``) and ``h_k`` only ``x_1 … x_k`` and ``ẋ_k``.

A :class:`PlantView` describes the physical system when it differs from the
pure-feedback form (a dynamically extended input, as the quadrotor's thrust):
the plant state and input are selections of pure-feedback coordinates, the
dropped coordinates (for the quadrotor ``Ḟ`` and ``F̈``) are the controller's
own extension states.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np

Expr = Any  # a CasADi SX or MX column vector
FBarBlock = Callable[[Sequence[Expr]], Expr]
InverseMap = Callable[[Sequence[Expr], Expr], Expr]


@dataclass(frozen=True)
class SingularSet:
    """A declared part of the singular set of Assumption 2: the points where every named coordinate
    (pure-feedback state or input) takes its value, for example ``SingularSet({"F": 0.0})`` for the
    quadrotor (``det D_{x_3} f̄_2 = F / m²``).

    ``margin`` (in the coordinates' units): references whose flat map comes closer than this
    (largest distance over the named coordinates) are refused; ``reason`` says why the set is
    singular, in the words of the model.
    """

    where: dict[str, float]
    margin: float = 0.0
    reason: str = ""

    def __post_init__(self) -> None:
        if not self.where:
            raise ValueError("a singular set needs at least one coordinate")
        if not (math.isfinite(self.margin) and self.margin >= 0):
            raise ValueError(f"singular set {self.describe()}: margin must be finite and >= 0, got {self.margin}")

    def describe(self) -> str:
        """``name = value`` for every coordinate, joined by ``and``."""
        return " and ".join(f"{k} = {v:g}" for k, v in self.where.items())

    def distance(self, names: Sequence[str], points: np.ndarray) -> np.ndarray:
        """Distance of each point (rows over ``names``) to the set: ``max_c |x_c − value_c|``."""
        P = np.atleast_2d(points)
        cols = [names.index(c) for c in self.where]
        vals = np.array(list(self.where.values()), float)
        return np.max(np.abs(P[:, cols] - vals), axis=1)


def split_substates(x: Expr, m: int, r: int) -> list[Expr]:
    """Split a stacked state ``x = [x_1; …; x_r]`` (Assumption 1) into its ``r`` sub-states of size ``m``."""
    return [x[i * m : (i + 1) * m] for i in range(r)]


@dataclass(frozen=True)
class PlantView:
    """The physical plant as a selection of pure-feedback coordinates.

    ``state_index`` lists which entries of the pure-feedback state ``x`` form the
    plant state; ``input_source`` lists, for each plant input, where it lives in
    the pure-feedback form: ``("x", j)`` for an extended state entry (the
    quadrotor's thrust ``F = x_3[0]``) or ``("u", j)`` for an entry of ``u``.
    Pure-feedback coordinates in neither list are dynamic-extension states and
    are set to zero when the plant is evaluated; construction of the plant
    dynamics checks that the plant's derivatives do not depend on them.
    """

    state_index: tuple[int, ...]
    input_source: tuple[tuple[str, int], ...]
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    input_lower: tuple[float, ...]
    input_upper: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.state_names) != len(self.state_index):
            raise ValueError(
                f"plant view: {len(self.state_names)} state names for {len(self.state_index)} states"
            )
        n_u = len(self.input_source)
        for what, seq in (("input_names", self.input_names), ("input_lower", self.input_lower),
                          ("input_upper", self.input_upper)):
            if len(seq) != n_u:
                raise ValueError(f"plant view: {what} has {len(seq)} entries, expected {n_u}")
        for kind, _ in self.input_source:
            if kind not in ("x", "u"):
                raise ValueError(f"plant view: input source kind {kind!r}, expected 'x' or 'u'")
        for lo, hi, name in zip(self.input_lower, self.input_upper, self.input_names):
            if not lo <= hi:
                raise ValueError(f"plant view: input {name} has lower bound {lo} above upper bound {hi}")

    @property
    def n_x(self) -> int:
        """Dimension of the plant state."""
        return len(self.state_index)

    @property
    def n_u(self) -> int:
        """Dimension of the plant input."""
        return len(self.input_source)


@dataclass(frozen=True)
class PureFeedbackSystem:
    """A nominal model in MIMO pure-feedback form (Assumption 1, eq. ``flat-PFF``).

    ``f_bar[i-1](xs)`` implements ``f̄_i(x_1 … x_{i+1})`` with ``xs = [x_1, …, x_{i+1}]``
    (``x_{r+1} := u``); ``h[k-1](xs, xdot)`` implements ``h_k(x_1 … x_k, ẋ_k)`` of
    Assumption 3 (eq. ``defn-of-g``), ``h_k(x_1 … x_k, f̄_k(x_1 … x_{k+1})) = x_{k+1}``.
    The dataclass is frozen, and its fields are checked when it is made (a ``ValueError`` names
    the field).

    Parameters
    ----------
    name : str
        The system's name (the plugin's, on the command line).
    m : int
        The number of flat outputs, inputs, and entries of every sub-state ``x_i``; ``m ≥ 1``.
    r : int
        The number of blocks (the relative degree of the flat output ``y = x_1``); ``r ≥ 1``.
    f_bar : tuple of callables
        The ``r`` nominal blocks: ``f_bar[i-1](xs)`` returns ``f̄_i`` (``m`` entries) as a CasADi
        expression of the list ``xs = [x_1, …, x_{i+1}]`` of sub-states, ``x_{r+1} = u``.
    h : tuple of callables
        The ``r`` inverse maps of Assumption 3: ``h[k-1](xs, xdot)`` returns ``x_{k+1}`` from
        ``xs = [x_1, …, x_k]`` and ``xdot = ẋ_k``.
    substate_names : tuple of tuples of str
        ``r`` groups of ``m`` names, one group per sub-state, ``x_1`` first.
    input_names : tuple of str
        The ``m`` names of the input ``u``.
    plant : PlantView or None, default None
        Where the physical plant sits in the pure-feedback coordinates (a dynamic extension,
        the paper's Remark 1), with its input bounds; ``None``: the plant is this model, unbounded.
    symbolic : casadi.SX or casadi.MX, default casadi.SX
        ``casadi.SX`` for expression graphs, ``casadi.MX`` when a block calls external CasADi
        Functions (a Callback around numeric code).
    description : str, default ""
        One line about the model.
    units : dict of str to str, default {}
        The unit of each coordinate, by name (state, input or plant names), for tables and figures.
    periodic : dict of str to float, default {}
        The angle coordinates (pure-feedback state, input or plant names) and their periods, for
        example ``{"theta": 2π}``: the framework unwraps them along references, wraps their errors
        and costs, and lets learned blocks read them through ``(cos, sin)`` features.
    singular_sets : tuple of SingularSet, default ()
        Where Assumption 2 fails (the quadrotor's ``F = 0``), so that references are refused near it
        and the property suite places points on it.
    symmetries : tuple of Symmetry, default ()
        Groups acting on the plant view that map trajectories of the plant to trajectories
        (:class:`flatres.symmetry.Symmetry`: the quadrotor's rotation about the vertical), which
        ``TrainConfig.augment`` uses to augment the data and ``flatres check`` verifies.
    """

    name: str
    m: int
    r: int
    f_bar: tuple[FBarBlock, ...]
    h: tuple[InverseMap, ...]
    substate_names: tuple[tuple[str, ...], ...]
    input_names: tuple[str, ...]
    plant: PlantView | None = None
    symbolic: type = ca.SX
    description: str = ""
    units: dict[str, str] = field(default_factory=dict)
    periodic: dict[str, float] = field(default_factory=dict)
    singular_sets: tuple[SingularSet, ...] = ()
    symmetries: tuple = ()

    def __post_init__(self) -> None:
        if self.m < 1 or self.r < 1:
            raise ValueError(f"system {self.name}: need m >= 1 and r >= 1, got m={self.m}, r={self.r}")
        if len(self.f_bar) != self.r:
            raise ValueError(f"system {self.name}: {len(self.f_bar)} nominal blocks f̄_i given, r = {self.r} expected")
        if len(self.h) != self.r:
            raise ValueError(f"system {self.name}: {len(self.h)} inverse maps h_k given, r = {self.r} expected")
        if len(self.substate_names) != self.r or any(len(s) != self.m for s in self.substate_names):
            raise ValueError(
                f"system {self.name}: substate_names must be {self.r} groups of {self.m} names, "
                f"got {[len(s) for s in self.substate_names]}"
            )
        if len(self.input_names) != self.m:
            raise ValueError(f"system {self.name}: {len(self.input_names)} input names, m = {self.m} expected")
        if self.symbolic not in (ca.SX, ca.MX):
            raise ValueError(f"system {self.name}: symbolic must be casadi.SX or casadi.MX, got {self.symbolic!r}")
        if self.plant is not None:
            bad = [j for j in self.plant.state_index if not 0 <= j < self.n]
            bad += [j for k, j in self.plant.input_source if not 0 <= j < (self.n if k == "x" else self.m)]
            if bad:
                raise ValueError(f"system {self.name}: plant view indexes {bad} are out of range")
        known = set(self.coordinate_names) | set(self.plant_state_names) | set(self.plant_input_names)
        for name, period in self.periodic.items():
            if name not in known:
                raise ValueError(f"system {self.name}: periodic coordinate {name!r} is not a coordinate; "
                                 f"known: {sorted(known)}")
            if not (isinstance(period, (int, float)) and math.isfinite(period) and period > 0):
                raise ValueError(f"system {self.name}: period of {name!r} must be positive and finite, got {period!r}")
        for s in self.singular_sets:
            if not isinstance(s, SingularSet):
                raise TypeError(f"system {self.name}: singular_sets must hold SingularSet objects, got {s!r}")
            unknown = [c for c in s.where if c not in self.coordinate_names]
            if unknown:
                raise ValueError(f"system {self.name}: singular set {s.describe()} names unknown coordinates "
                                 f"{unknown}; coordinates are {self.coordinate_names}")
        from .symmetry import Symmetry

        for s in self.symmetries:
            if not isinstance(s, Symmetry):
                raise TypeError(f"system {self.name}: symmetries must hold flatres.symmetry.Symmetry objects, "
                                f"got {s!r}")
            s.functions(len(self.plant_state_names), len(self.plant_input_names))  # its action has the view's shape

    # ---------------------------------------------------------------- sizes
    @property
    def n(self) -> int:
        """Dimension ``n = r m`` of the pure-feedback state."""
        return self.m * self.r

    @property
    def state_names(self) -> list[str]:
        """Names of the pure-feedback state entries, x_1 first (Assumption 1)."""
        return [name for block in self.substate_names for name in block]

    @property
    def coordinate_names(self) -> list[str]:
        """Names of the pure-feedback state followed by the input (``x``, then ``u``)."""
        return self.state_names + list(self.input_names)

    def split(self, x: Expr) -> list[Expr]:
        """Sub-states ``x_1 … x_r`` of a stacked state (Assumption 1)."""
        return split_substates(x, self.m, self.r)

    # ---------------------------------------------------------------- symbols
    def symbols(self, prefix: str = "x") -> tuple[list[Expr], Expr]:
        """Fresh symbols ``[x_1, …, x_r, u]`` (each ``m``-dimensional) and their stack ``[x; u]``."""
        xs = [self.symbolic.sym(f"{prefix}{i + 1}", self.m) for i in range(self.r)]
        u = self.symbolic.sym("u", self.m)
        return xs + [u], ca.vertcat(*xs, u)

    def f_hat_blocks(self, xs: Sequence[Expr], residual=None) -> list[Expr]:
        """``f̄_i(x_1 … x_{i+1}) + Δ̂_i(x_1 … x_i)`` for ``i = 1 … r`` (eq. ``augment-dynamics-model``)."""
        out = []
        for i in range(1, self.r + 1):
            fi = self.f_bar[i - 1](list(xs[: i + 1]))
            if residual is not None:
                d = residual.block(i, xs)
                if d is not None:
                    fi = fi + d
            out.append(fi)
        return out

    def dynamics(self, residual=None, extra_inputs: Sequence[Expr] = ()) -> ca.Function:
        """``f(x, u) = f̄(x, u) + Δ̂(x)`` as a CasADi Function (eq. ``augment-dynamics-model``)."""
        xs, _ = self.symbols()
        x = ca.vertcat(*xs[: self.r])
        xdot = ca.vertcat(*self.f_hat_blocks(xs, residual))
        return ca.Function(f"{self.name}_f", [x, xs[self.r], *extra_inputs], [xdot])

    # ---------------------------------------------------------------- plant
    @cached_property
    def observable_depth(self) -> int:
        """Largest ``q`` such that ``x_1 … x_q`` are all read off a plant state and input (``x_{r+1} = u``)."""
        if self.plant is None:
            return self.r + 1
        seen = set(self.plant.state_index) | {j for k, j in self.plant.input_source if k == "x"}
        seen_u = {j for k, j in self.plant.input_source if k == "u"}
        q = 0
        for i in range(self.r):
            if all(i * self.m + c in seen for c in range(self.m)):
                q = i + 1
            else:
                return q
        return self.r + 1 if all(c in seen_u for c in range(self.m)) else self.r

    def _assemble_pf(self, xp: Expr, up: Expr) -> tuple[Expr, Expr]:
        """Pure-feedback ``(x, u)`` from a plant ``(x_p, u_p)``; extension coordinates are zero."""
        pv = self.plant
        sym = self.symbolic
        entries_x: list[Expr] = [sym(0)] * self.n
        entries_u: list[Expr] = [sym(0)] * self.m
        for a, j in enumerate(pv.state_index):
            entries_x[j] = xp[a]
        for a, (kind, j) in enumerate(pv.input_source):
            if kind == "x":
                entries_x[j] = up[a]
            else:
                entries_u[j] = up[a]
        return ca.vertcat(*entries_x), ca.vertcat(*entries_u)

    def plant_dynamics(self, residual=None, extra_inputs: Sequence[Expr] = ()) -> ca.Function:
        """Plant vector field ``ẋ_p = f_p(x_p, u_p)``: selected entries of ``f̄ + Δ`` (eq. ``joint-dynamics-perturbed``).

        Without a plant view the plant is the pure-feedback model itself.  ``extra_inputs`` are
        further symbolic inputs of the Function (the weights of a parametric residual).
        Raises if the plant's derivatives depend on a dropped extension coordinate.
        """
        if self.plant is None:
            return self.dynamics(residual, extra_inputs)
        pv = self.plant
        sym = self.symbolic
        xp = sym.sym("xp", pv.n_x)
        up = sym.sym("up", pv.n_u)
        # assemble with symbolic extension coordinates to check they do not matter
        ext_x = sym.sym("ext_x", self.n)
        ext_u = sym.sym("ext_u", self.m)
        x_entries = [ext_x[j] for j in range(self.n)]
        u_entries = [ext_u[j] for j in range(self.m)]
        for a, j in enumerate(pv.state_index):
            x_entries[j] = xp[a]
        for a, (kind, j) in enumerate(pv.input_source):
            (x_entries if kind == "x" else u_entries)[j] = up[a]
        x = ca.vertcat(*x_entries)
        u = ca.vertcat(*u_entries)
        xdot = ca.vertcat(*self.f_hat_blocks(self.split(x) + [u], residual))
        xpdot = ca.vertcat(*[xdot[j] for j in pv.state_index])
        if ca.depends_on(xpdot, ca.vertcat(ext_x, ext_u)):
            raise ValueError(
                f"system {self.name}: the plant's derivatives depend on a dynamic-extension coordinate "
                "that is not in the plant view (check state_index/input_source, or a residual block that "
                "depends on an extension state)"
            )
        xpdot = ca.substitute(xpdot, ca.vertcat(ext_x, ext_u), ca.DM.zeros(self.n + self.m))
        return ca.Function(f"{self.name}_plant", [xp, up, *extra_inputs], [xpdot])

    def observe(self) -> ca.Function:
        """Sub-states ``x_1 … x_q`` (``q = observable_depth``) read off a plant state and held input, stacked."""
        q = self.observable_depth
        if self.plant is None:
            xs, _ = self.symbols()
            x = ca.vertcat(*xs[: self.r])
            return ca.Function("observe", [x, xs[self.r]], [ca.vertcat(*xs[:q])], ["xp", "up"], ["xs"])
        sym = self.symbolic
        xp = sym.sym("xp", self.plant.n_x)
        up = sym.sym("up", self.plant.n_u)
        x, u = self._assemble_pf(xp, up)
        full = ca.vertcat(x, u)
        return ca.Function("observe", [xp, up], [full[: q * self.m]], ["xp", "up"], ["xs"])

    def pf_to_plant(self) -> ca.Function:
        """Plant state and input ``(x_p, u_p)`` from a pure-feedback ``(x, u)`` (the plant view's selection)."""
        xs, xu = self.symbols()
        x = ca.vertcat(*xs[: self.r])
        u = xs[self.r]
        if self.plant is None:
            return ca.Function("pf_to_plant", [x, u], [x, u], ["x", "u"], ["xp", "up"])
        xp = ca.vertcat(*[x[j] for j in self.plant.state_index])
        up = ca.vertcat(*[(x if k == "x" else u)[j] for k, j in self.plant.input_source])
        return ca.Function("pf_to_plant", [x, u], [xp, up], ["x", "u"], ["xp", "up"])

    @property
    def plant_input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper limits of the plant input (±inf without a plant view)."""
        if self.plant is None:
            return np.full(self.m, -np.inf), np.full(self.m, np.inf)
        return np.asarray(self.plant.input_lower, float), np.asarray(self.plant.input_upper, float)

    def periods(self, names: Sequence[str]) -> np.ndarray:
        """The declared period of each named coordinate, 0 where it is not periodic."""
        return np.array([float(self.periodic.get(n, 0.0)) for n in names])

    @property
    def plant_state_names(self) -> list[str]:
        """Names of the plant state entries."""
        return list(self.plant.state_names) if self.plant else self.state_names

    @property
    def plant_input_names(self) -> list[str]:
        """Names of the plant input entries."""
        return list(self.plant.input_names) if self.plant else list(self.input_names)


from . import CallableSystemModule  # noqa: E402 - the package facade forwards flatres.system(...) to the workflow

sys.modules[__name__].__class__ = CallableSystemModule
