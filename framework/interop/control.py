"""python-control adapter: a composed flat map as a ``control.flatsys.FlatSystem`` (extra ``flatres[control]``).

The augmented model ``f̄ + Δ̂`` stays flat with the flat output ``y = x_1`` (Theorem 2), so python-control's
flat-systems toolbox (``point_to_point``, ``solve_flat_optimal``) runs on a *learned* model once it has the
two maps of Theorem 3:

* ``forward(x, u)`` — the forward map ``z_1 = x_1``, ``z_{k+1} = Σ_j ∂z_k/∂x_j (f̄_j + Δ̂_j)`` (with ``u`` for the
  last entry), returned in python-control's flag layout: one array ``[y_i, ẏ_i, …, y_i^(r)]`` per flat output;
* ``reverse(zflag)`` — ``(Φ̂, Ψ̂)`` of that flag;
* ``updfcn(t, x, u)`` — the augmented dynamics ``f̄(x, u) + Δ̂(x)``, ``outfcn`` the flat output.

States, inputs and outputs carry the system's names.
"""

from __future__ import annotations

import numpy as np

from ..errors import UsageError
from ..flatmap import FlatMap


def _control():
    try:
        import control  # noqa: F401
        import control.flatsys as flatsys
    except ImportError:
        raise UsageError("the python-control adapter needs the optional extra: pip install 'flatres[control]'") \
            from None
    return flatsys


def flag_of_jet(jet: np.ndarray, m: int, r: int) -> list[np.ndarray]:
    """flatres' jet ``[y; ẏ; …; y^(r)]`` (axis-interleaved) as python-control's flag: one array per flat output."""
    J = np.asarray(jet, float).reshape(r + 1, m)
    return [J[:, i].copy() for i in range(m)]


def jet_of_flag(zflag, m: int, r: int) -> np.ndarray:
    """python-control's flag (one array per flat output, ``r + 1`` entries each) as flatres' jet."""
    Z = np.array([np.asarray(z, float).ravel() for z in zflag])
    if Z.shape != (m, r + 1):
        raise ValueError(f"flag has shape {Z.shape}, expected {m} flat outputs with {r + 1} entries each")
    return Z.T.ravel()


def flat_system(flat_map: FlatMap, name: str | None = None):
    """The flat map (Theorem 3) of ``f̄ + Δ̂`` as a ``control.flatsys.FlatSystem`` (module docstring)."""
    flatsys = _control()
    s = flat_map.system
    m, r = s.m, s.r
    dyn = s.dynamics(flat_map.residual)

    def forward(x, u, params=None):
        jet = np.asarray(flat_map.forward_full(np.asarray(x, float), np.asarray(u, float))).ravel()
        return flag_of_jet(jet, m, r)

    def reverse(zflag, params=None):
        x, u = flat_map.flat(jet_of_flag(zflag, m, r))
        return np.asarray(x).ravel(), np.asarray(u).ravel()

    def updfcn(t, x, u, params=None):
        return np.asarray(dyn(np.asarray(x, float), np.asarray(u, float))).ravel()

    def outfcn(t, x, u, params=None):
        return np.asarray(x, float)[:m]

    return flatsys.FlatSystem(forward, reverse, updfcn, outfcn, inputs=list(s.input_names),
                              outputs=list(s.substate_names[0]), states=s.state_names,
                              name=name or f"{s.name}_flat")
