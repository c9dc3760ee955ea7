"""Reference trajectories of the flat output as CasADi expressions of ``t`` (Section 6 of the paper).

The jet ``y_ref, ẏ_ref, …, y_ref^(k)`` is obtained by repeated symbolic
differentiation with respect to ``t``; no derivative is written by hand.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

Expr = Any


@dataclass(frozen=True)
class Reference:
    """A flat-output reference ``y_ref(t)``, ``t ∈ [0, T]``; ``expr(t)`` returns an ``m``-vector SX expression."""

    name: str
    m: int
    duration: float
    expr: Callable[[Expr], Expr] = field(compare=False)
    description: str = ""
    _jets: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        if not (self.duration > 0 and math.isfinite(self.duration)):
            raise ValueError(f"reference {self.name}: duration must be positive and finite, got {self.duration}")
        t = ca.SX.sym("t")
        y = self.expr(t)
        if y.shape != (self.m, 1):
            raise ValueError(f"reference {self.name}: expression has shape {y.shape}, expected ({self.m}, 1)")

    def jet_function(self, order: int) -> ca.Function:
        """``t ↦ [y_ref; ẏ_ref; …; y_ref^(order)]`` by symbolic differentiation in ``t``."""
        if order not in self._jets:  # cached on this object: equality ignores the expression
            self._jets[order] = _jet_function(self, order)
        return self._jets[order]

    def jet(self, t: np.ndarray | float, order: int) -> np.ndarray:
        """The jet at times ``t``: shape ``(len(t), (order+1) m)``."""
        t = np.atleast_1d(np.asarray(t, float))
        f = self.jet_function(order)
        return np.asarray(f.map(t.size)(t.reshape(1, -1))).T

    def from_rest(self, lead_in: float | None) -> Reference:
        """This reference started from rest: ``y_ref(σ(t))`` with a time warp ``σ`` that accelerates from standing
        still to the reference's own pace over ``lead_in`` s.  ``σ̇(t) = S(t / T)`` with ``S`` the degree-9
        smoothstep (``S(0) = 0``, ``S(1) = 1``, its first four derivatives zero at both ends), so that
        ``σ`` is ``C^5``, every derivative of the flat output up to the fifth vanishes at ``t = 0`` (a rest
        state of Assumption 1's chain: a hover for a quadrotor), and ``σ(t) = t − T/2`` after the lead-in.  The
        duration grows by ``T/2``, so that the whole path of ``[0, duration]`` is flown.  ``None`` or ``0``: the
        reference itself.  Its jets come from CasADi's differentiation through the warp, as every reference's."""
        if lead_in is None or lead_in == 0:
            return self
        T = float(lead_in)
        if not (T > 0 and math.isfinite(T)):
            raise ValueError(f"reference {self.name}: lead_in = {lead_in!r} s, expected a positive finite time")
        outer = self.expr

        def expr(t):
            s = t / T
            # T ∫_0^s S, S(s) = 126 s⁵ − 420 s⁶ + 540 s⁷ − 315 s⁸ + 70 s⁹
            ramp = T * s**6 * (21 - 60 * s + 67.5 * s**2 - 35 * s**3 + 7 * s**4)
            return outer(ca.if_else(t < T, ramp, t - T / 2))

        desc = f"{self.description}, " if self.description else ""
        return Reference(self.name, self.m, self.duration + T / 2, expr, f"{desc}started from rest over {T:g} s")


def _jet_function(ref: Reference, order: int) -> ca.Function:
    if order < 0:
        raise ValueError(f"jet order must be non-negative, got {order}")
    t = ca.SX.sym("t")
    ders = [ref.expr(t)]
    for _ in range(order):
        ders.append(ca.jacobian(ders[-1], t))
    ident = re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9]", "_", ref.name)).strip("_") or "ref"
    ident = ident if ident[0].isalpha() else "ref_" + ident
    return ca.Function(f"{ident}_jet{order}", [t], [ca.vertcat(*ders)], ["t"], ["jet"])


def _turned(expr, rotation: float):
    """``R(rotation) y(t)``: a planar reference turned about the origin (its heading shifts by ``rotation``)."""
    if rotation == 0.0:
        return expr
    c, s = math.cos(rotation), math.sin(rotation)
    R = ca.DM([[c, -s], [s, c]])
    return lambda t: ca.mtimes(R, expr(t))


def circle(period: float = 14.0, radius: float = 1.0, duration: float | None = None,
           rotation: float = 0.0) -> Reference:
    """Circle ``p_circ(t) = R (cos ωt, sin ωt)``, ``ω = 2π/T`` (the paper's Section 6), turned by ``rotation`` rad."""
    w = 2 * math.pi / period
    turn = f", turned by {rotation:.6g} rad" if rotation else ""
    return Reference(
        "circle", 2, duration if duration is not None else period,
        _turned(lambda t: radius * ca.vertcat(ca.cos(w * t), ca.sin(w * t)), rotation),
        f"circle of radius {radius} m, period {period} s{turn}",
    )


def lemniscate(period: float = 14.0, a: float = 1.0, b: float = 0.6, duration: float | None = None,
               rotation: float = 0.0) -> Reference:
    """Lemniscate ``(a cos ωt / (1 + sin² ωt), b sin ωt cos ωt / (1 + sin² ωt))``, ``ω = 2π/T`` (Section 6), turned
    by ``rotation`` rad."""
    w = 2 * math.pi / period

    def expr(t):
        s, c = ca.sin(w * t), ca.cos(w * t)
        return ca.vertcat(a * c / (1 + s**2), b * s * c / (1 + s**2))

    turn = f", turned by {rotation:.6g} rad" if rotation else ""
    return Reference("lemniscate", 2, duration if duration is not None else period, _turned(expr, rotation),
                     f"lemniscate a={a} m, b={b} m, period {period} s{turn}")


def polynomial(m: int, duration: float, coefficients: dict[str, float], name: str = "polynomial") -> Reference:
    """``y_j(t) = Σ_k c_{j,k} t^k`` for ``j = 1 … m``: a flat-output reference given by its coefficients,
    named ``"c{j}_{k}"`` (axis ``j`` from 1, power ``k`` from 0), e.g. ``{"c2_4": -1.5}`` for ``y_2 = −1.5 t⁴``.

    Useful to state a manoeuvre exactly (and to probe the reference admission: a drop that needs the
    quadrotor's thrust to pass through zero)."""
    terms: dict[int, dict[int, float]] = {}
    for key, c in coefficients.items():
        try:
            axis, power = (int(v) for v in key.removeprefix("c").split("_"))
        except ValueError:
            raise ValueError(f"polynomial reference: coefficient name {key!r} is not c<axis>_<power> "
                             "(for example c2_4)") from None
        if not 1 <= axis <= m or power < 0:
            raise ValueError(f"polynomial reference: {key!r} needs axis 1 … {m} and power >= 0")
        terms.setdefault(axis, {})[power] = float(c)

    def expr(t):
        return ca.vertcat(*[sum((c * t**k for k, c in terms.get(j, {}).items()), 0 * t) for j in range(1, m + 1)])

    desc = " + ".join(f"{c:g} t^{k} e_{j}" for j, d in sorted(terms.items()) for k, c in sorted(d.items())) or "0"
    return Reference(name, m, duration, expr, f"polynomial {desc}")
