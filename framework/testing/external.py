"""A system whose nominal blocks ``f̄_k`` or inverse maps ``h_k`` are external Functions (``casadi.Callback``).

The composer of Theorem 3 accepts MX graphs that call numeric code with derivatives (a plugin whose
model exists only as a simulator or a C library).  :func:`with_callbacks` rebuilds a system with
chosen ``f̄_k`` / ``h_k`` replaced by :class:`ExternalFunction` nodes that evaluate the original
block numerically and give CasADi its Jacobian as another external Function, so that the composed
``Φ̂`` and ``Ψ̂`` (which differentiate ``h_k`` up to ``r − k`` times along the jet) reach into the
Callback and its derivatives, never into the original expression.  The property
``external_model`` compares the flat map of this MX system with the one of the original system.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import casadi as ca
import numpy as np

from ..system import PureFeedbackSystem


class ExternalFunction(ca.Callback):
    """``f`` (a CasADi Function) evaluated as numeric code: CasADi sees a black box with ``f``'s inputs and
    outputs.  Its Jacobian is again an :class:`ExternalFunction` (of ``f.jacobian()``) ``depth`` times,
    then the symbolic Jacobian, so derivatives of every order exist (the composer needs ``r − k`` of them)."""

    def __init__(self, name: str, f: ca.Function, depth: int = 1):
        ca.Callback.__init__(self)
        self.f = f.expand() if f.is_a("MXFunction") and _expandable(f) else f
        self.depth = depth
        self._keep: list = []  # the Jacobian Callbacks, kept alive as long as this one
        self.construct(name, {"enable_fd": False})

    def get_n_in(self):
        """CasADi Callback API: as many inputs as ``f``."""
        return self.f.n_in()

    def get_n_out(self):
        """CasADi Callback API: as many outputs as ``f``."""
        return self.f.n_out()

    def get_sparsity_in(self, i):
        """CasADi Callback API: input ``i`` dense, of ``f``'s shape."""
        return ca.Sparsity.dense(self.f.size1_in(i), self.f.size2_in(i))

    def get_sparsity_out(self, i):
        """CasADi Callback API: output ``i`` dense, of ``f``'s shape."""
        return ca.Sparsity.dense(self.f.size1_out(i), self.f.size2_out(i))

    def get_name_in(self, i):
        """CasADi Callback API: ``f``'s input names."""
        return self.f.name_in(i)

    def get_name_out(self, i):
        """CasADi Callback API: ``f``'s output names."""
        return self.f.name_out(i)

    def eval(self, arg):
        """The numeric evaluation: ``f`` on the numeric arguments (the block of Assumption 1 or 3)."""
        out = self.f.call([ca.DM(a) for a in arg])
        return [ca.densify(ca.DM(o)) for o in out]

    def has_jacobian(self):
        """CasADi Callback API: a Jacobian is provided (:meth:`get_jacobian`)."""
        return True

    def get_jacobian(self, name, inames, onames, opts):
        """The Jacobian of ``f`` as another external Function (``depth`` levels), then symbolic."""
        J = self.f.jacobian()
        if self.depth > 0:
            inner = ExternalFunction(f"{name}_x", _dense_outputs(J), self.depth - 1)
            self._keep.append(inner)
            call = inner
        else:
            call = _dense_outputs(J)
        ins = [ca.MX.sym(n, call.sparsity_in(i)) for i, n in enumerate(inames)]
        return ca.Function(name, ins, call.call(ins), inames, onames, opts)


def _expandable(f: ca.Function) -> bool:
    try:
        f.expand()
        return True
    except RuntimeError:
        return False


def _dense_outputs(f: ca.Function) -> ca.Function:
    """``f`` with dense outputs (a Callback's outputs are dense)."""
    sym = ca.MX if f.is_a("MXFunction") else ca.SX
    ins = [sym.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    outs = [ca.densify(o) for o in f.call(ins)]
    return ca.Function(f.name() + "_dense", ins, outs, f.name_in(), f.name_out())


def block_function(system: PureFeedbackSystem, kind: str, k: int) -> ca.Function:
    """``f̄_k`` as a Function of ``[x_1; …; x_{k+1}]``, or ``h_k`` as a Function of ``([x_1; …; x_k], ẋ_k)``."""
    m = system.m
    if kind == "f":
        z = system.symbolic.sym("x", (k + 1) * m)
        xs = [z[j * m : (j + 1) * m] for j in range(k + 1)]
        return ca.Function(f"f_bar_{k}", [z], [system.f_bar[k - 1](xs)], ["x"], ["xdot"])
    if kind == "h":
        z = system.symbolic.sym("x", k * m)
        w = system.symbolic.sym("xdot", m)
        xs = [z[j * m : (j + 1) * m] for j in range(k)]
        return ca.Function(f"h_{k}", [z, w], [system.h[k - 1](xs, w)], ["x", "xdot"], ["next"])
    raise ValueError(f"block kind must be 'f' (f̄_k) or 'h' (h_k), got {kind!r}")


def _f_block(cb):
    return lambda xs: cb(ca.vertcat(*xs))


def _h_block(cb):
    return lambda xs, xd: cb(ca.vertcat(*xs), xd)


@dataclasses.dataclass
class ExternalSystem:
    """An MX copy of a system with some blocks behind Callbacks; ``callbacks`` keeps them alive."""

    system: PureFeedbackSystem
    wrapped: tuple[tuple[str, int], ...]
    callbacks: list


def with_callbacks(system: PureFeedbackSystem, blocks: Iterable[tuple[str, int]], depth: int = 1) -> ExternalSystem:
    """``system`` as an MX system (``symbolic = casadi.MX``) in which every ``("f", k)`` of ``blocks`` is ``f̄_k``
    and every ``("h", k)`` is ``h_k`` behind an :class:`ExternalFunction` (Assumptions 1 and 3 unchanged)."""
    blocks = tuple(sorted(set(blocks)))
    for kind, k in blocks:
        if kind not in ("f", "h") or not 1 <= k <= system.r:
            raise ValueError(f"cannot wrap block {(kind, k)}: kinds are 'f' and 'h', k in 1 … r = {system.r}")
    f_bar, h, keep = list(system.f_bar), list(system.h), []
    for kind, k in blocks:
        cb = ExternalFunction(f"ext_{kind}{k}", block_function(system, kind, k), depth)
        keep.append(cb)
        if kind == "f":
            f_bar[k - 1] = _f_block(cb)
        else:
            h[k - 1] = _h_block(cb)
    ext = dataclasses.replace(system, name=f"{system.name}_external", f_bar=tuple(f_bar), h=tuple(h),
                              symbolic=ca.MX)
    return ExternalSystem(ext, blocks, keep)


def max_relative_difference(a, b) -> float:
    """``max |a − b| / (1 + |b|)`` over the entries (numpy or DM)."""
    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    return float(np.max(np.abs(a - b) / (1 + np.abs(b)))) if a.size else 0.0
