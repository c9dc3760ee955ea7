"""A system in other units: the same physics with every coordinate multiplied by a factor.

A correct plugin of a system whose numbers are far from the built-ins' (a micro robot with inertias of
1e-6 kg m², a ship with forces of 1e6 N) must pass the same tests: every threshold of flatres' own
registry-wide tests is relative to the system's own sizes.  :func:`scaled_system` builds such a system
from any other without writing a plugin: in the new units ``x' = D x`` and ``u' = E u`` (``D``, ``E``
diagonal, one factor per coordinate name), the pure-feedback form (Assumption 1) and the inverse maps
(Assumption 3) are

    f̄'_k(x'_1 … x'_{k+1}) = D_k f̄_k(D_1⁻¹ x'_1, …, D_{k+1}⁻¹ x'_{k+1}),
    h'_k(x'_1 … x'_k, ẋ'_k) = D_{k+1} h_k(D_1⁻¹ x'_1, …, D_k⁻¹ x'_k, D_k⁻¹ ẋ'_k),

with ``D_{r+1} = E``; the plant view's input bounds, the periods of angle coordinates and the declared
singular sets move with their coordinates.  :func:`scaled_reference` and :class:`ScaledResidual` carry a
reference and a residual (Definition 1) over to the new units, so that a flat map composed there
(Theorem 3) is the old one in new units.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import casadi as ca
import numpy as np

from ..reference import Reference
from ..residual import LowerTriangularResidual
from ..system import PlantView, PureFeedbackSystem, SingularSet


def unit_factors(system: PureFeedbackSystem, factors: Mapping[str, float] | float = 1.0) -> np.ndarray:
    """The factor of every pure-feedback coordinate (state, then input; :attr:`PureFeedbackSystem.coordinate_names`)
    from a mapping of coordinate names to factors (others 1) or one factor for all."""
    names = system.coordinate_names
    if not isinstance(factors, Mapping):
        out = np.full(len(names), float(factors))
    else:
        unknown = sorted(set(factors) - set(names))
        if unknown:
            raise ValueError(f"unit factors for unknown coordinates {unknown}; coordinates of {system.name} are "
                             f"{names}")
        out = np.array([float(factors.get(n, 1.0)) for n in names])
    if not (np.all(np.isfinite(out)) and np.all(out > 0)):
        raise ValueError(f"unit factors must be positive and finite, got {out.tolist()}")
    return out


def _blocks(system: PureFeedbackSystem, d: np.ndarray) -> list[np.ndarray]:
    """The factors of ``x_1 … x_r`` and ``u`` (``r + 1`` groups of ``m``)."""
    m = system.m
    return [d[k * m : (k + 1) * m] for k in range(system.r + 1)]


def scaled_system(system: PureFeedbackSystem, factors: Mapping[str, float] | float = 1.0,
                  name: str | None = None, time_factor: float = 1.0) -> PureFeedbackSystem:
    """``system`` in new units ``x' = D x``, ``u' = E u`` (module docstring); ``factors`` as :func:`unit_factors`.
    With ``time_factor`` ``c`` the system also runs ``c`` times faster, ``ẋ' = c f̄'(x', u')`` (``h'_k`` reads
    ``ẋ'_k / c``): the same trajectories on a time axis shrunk by ``c`` (:func:`scaled_reference` with the same
    ``time_factor``).

    The new system is a :class:`~flatres.system.PureFeedbackSystem` like any plugin's: the composer, the
    controllers and the property suite take it as they take the original."""
    c = float(time_factor)
    if not (np.isfinite(c) and c > 0):
        raise ValueError(f"time_factor must be positive and finite, got {time_factor}")
    d = unit_factors(system, factors)
    D = _blocks(system, d)
    by_name = dict(zip(system.coordinate_names, d))

    def scale(v, k):
        return ca.DM(D[k]) * v

    def unscale(v, k):
        return v / ca.DM(D[k])

    def f_block(k, f):
        return lambda xs: c * scale(f([unscale(x, j) for j, x in enumerate(xs)]), k)

    def h_block(k, h):
        return lambda xs, xdot: scale(h([unscale(x, j) for j, x in enumerate(xs)], unscale(xdot, k) / c), k + 1)

    f_bar = tuple(f_block(k, f) for k, f in enumerate(system.f_bar))
    h = tuple(h_block(k, hk) for k, hk in enumerate(system.h))
    plant = system.plant
    if plant is not None:
        n = system.n

        def factor(kind, j):
            return d[j] if kind == "x" else d[n + j]

        fu = [factor(kind, j) for kind, j in plant.input_source]
        plant = PlantView(plant.state_index, plant.input_source, plant.state_names, plant.input_names,
                          tuple(float(lo * f) for lo, f in zip(plant.input_lower, fu)),
                          tuple(float(hi * f) for hi, f in zip(plant.input_upper, fu)))
        for a, nm in enumerate(plant.state_names):
            by_name.setdefault(nm, d[plant.state_index[a]])
        for a, nm in enumerate(plant.input_names):
            by_name.setdefault(nm, fu[a])
    periodic = {k: float(P * by_name.get(k, 1.0)) for k, P in system.periodic.items()}
    sets = []
    for s in system.singular_sets:
        f = [by_name[c] for c in s.where]
        sets.append(SingularSet({c: float(v * by_name[c]) for c, v in s.where.items()}, s.margin * max(f), s.reason))
    return dataclasses.replace(system, name=name or f"{system.name}_scaled", f_bar=f_bar, h=h, plant=plant,
                               periodic=periodic, singular_sets=tuple(sets),
                               description=f"{system.name} in units scaled by {dict(zip(system.coordinate_names, d))}")


def scaled_box(system: PureFeedbackSystem, box: Mapping[str, tuple[float, float]],
               factors: Mapping[str, float] | float) -> dict[str, tuple[float, float]]:
    """A region over the coordinates (a plugin's ``check_region``) in the new units of :func:`scaled_system`."""
    by_name = dict(zip(system.coordinate_names, unit_factors(system, factors)))
    return {c: (float(lo * by_name.get(c, 1.0)), float(hi * by_name.get(c, 1.0))) for c, (lo, hi) in box.items()}


def scaled_reference(reference: Reference, factors: Sequence[float] | float = 1.0,
                     time_factor: float = 1.0) -> Reference:
    """The flat-output reference in new units, ``y'_ref(t) = D_1 y_ref(c t)`` over ``T / c``; ``factors``: the ``m``
    factors of the flat output (the first ``m`` of :func:`unit_factors`), or one for all; ``c``: ``time_factor``."""
    f = np.broadcast_to(np.asarray(factors, float), (reference.m,)).copy()
    c = float(time_factor)
    return Reference(reference.name, reference.m, reference.duration / c,
                     lambda t: ca.DM(f) * reference.expr(c * t),
                     f"{reference.description} (scaled by {f.tolist()}, {c:g} times faster)")


class ScaledResidual(LowerTriangularResidual):
    """A residual carried to new units: ``Δ'_i(x'_1 … x'_i) = D_i Δ_i(D_1⁻¹ x'_1, …, D_i⁻¹ x'_i)`` (Definition 1 is
    kept: block ``i`` reads what it read before)."""

    def __init__(self, residual: LowerTriangularResidual, system: PureFeedbackSystem,
                 factors: Mapping[str, float] | float = 1.0, time_factor: float = 1.0):
        self.residual = residual
        self.structure = residual.structure
        self.m = residual.m
        self.name = f"{getattr(residual, 'name', type(residual).__name__)} (scaled)"
        self._D = _blocks(system, unit_factors(system, factors))
        self._c = float(time_factor)

    def block(self, i, xs):
        """``Δ'_i`` on the sub-states ``xs`` in the new units (times ``c`` for a faster system)."""
        old = [x / ca.DM(self._D[j]) for j, x in enumerate(xs)]
        d = self.residual.block(i, old)
        return None if d is None else self._c * ca.DM(self._D[i - 1]) * d
