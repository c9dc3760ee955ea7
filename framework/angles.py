"""Periodic coordinates (angles): wrapping, unwrapping and a smooth periodic squared error.

An ``h_k`` written with ``atan2`` returns the principal branch while a plant integrates a
continuous angle, so the flat map ``Φ̂`` of Theorem 3 and the plant agree only modulo the
period.  A system declares its angles in ``PureFeedbackSystem.periodic``; everything that
compares angles goes through these functions.  ``periods`` arrays hold one entry per
coordinate, ``0`` for a coordinate that is not periodic.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np


def wrap(d: np.ndarray, periods: np.ndarray) -> np.ndarray:
    """``d`` with each periodic column reduced to ``[−P/2, P/2)``: the difference of two angles."""
    d = np.array(d, float, copy=True)
    P = np.broadcast_to(np.asarray(periods, float), d.shape[-1:])
    cols = np.flatnonzero(P > 0)
    if cols.size:
        p = P[cols]
        d[..., cols] = d[..., cols] - p * np.floor(d[..., cols] / p + 0.5)
    return d


def unwrap(X: np.ndarray, periods: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """Make each periodic column of ``X`` (rows along time) continuous, and, with ``start`` (a row of
    the plant's values), shift it by a whole number of periods so that it starts on the plant's branch."""
    X = np.array(X, float, copy=True)
    P = np.asarray(periods, float)
    for c in np.flatnonzero(P > 0):
        X[:, c] = np.unwrap(X[:, c], period=P[c])
        if start is not None:
            X[:, c] += P[c] * np.round((start[c] - X[0, c]) / P[c])
    return X


def ca_wrap(d, period: float):
    """``d − P ⌊d/P + 1/2⌋`` as a CasADi expression: the angle difference in ``[−P/2, P/2)``."""
    return d - period * ca.floor(d / period + 0.5)


def periodic_square(d, period: float):
    """``(P²/2π²) (1 − cos(2π d/P))``: equal to ``d²`` to fourth order at ``d = 0``, periodic and smooth
    everywhere, so an NMPC cost on an angle error has neither a 2π spike nor a kink (CasADi or numpy)."""
    k = 2 * math.pi / period
    cos = ca.cos if isinstance(d, (ca.SX, ca.MX, ca.DM)) else np.cos
    return (2.0 / k**2) * (1 - cos(k * d))
