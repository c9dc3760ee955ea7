"""Linear design on the Brunovsky chain ``y^(r) = ν`` (the paper's Section 6, eq. ``flat-controller-gain``).

Per flat-output axis the chain state is ``(y, ẏ, …, y^(r-1))``; the full flat state
stacks the axes block-wise like the jet, ``z = [y; ẏ; …; y^(r-1)]`` (each block ``m``
entries), so every matrix here is the single-axis one Kronecker-multiplied with ``I_m``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.signal


def chain_continuous(r: int) -> tuple[np.ndarray, np.ndarray]:
    """``(A_c, B_c)`` of one axis of the chain ``y^(r) = ν``: ``A_c`` the shift, ``B_c = e_r``."""
    if r < 1:
        raise ValueError(f"chain length r must be at least 1, got {r}")
    return np.eye(r, k=1), np.eye(r)[:, -1:]


def chain_discrete(r: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation ``expm([[A_c, B_c], [0, 0]] dt)`` of one axis of the chain."""
    if not dt > 0:
        raise ValueError(f"sampling time must be positive, got {dt}")
    return chain_flow(r, dt)


def chain_flow(r: int, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``(A_h, B_h)`` of one axis: the chain's exact flow over a signed time ``h`` with ``ν`` held,
    ``z(t + h) = A_h z(t) + B_h ν`` (``h = 0``: the identity; ``h < 0``: back in time)."""
    A, B = chain_continuous(r)
    M = np.zeros((r + 1, r + 1))
    M[:r, :r], M[:r, r:] = A, B
    E = scipy.linalg.expm(M * h)
    return E[:r, :r], E[:r, r:]


def gains_from_continuous_poles(poles: Sequence[complex]) -> np.ndarray:
    """``k_0 … k_{r-1}`` with ``s^r + k_{r-1} s^{r-1} + … + k_0 = Π (s − p_i)`` (eq. ``flat-controller-gain``)."""
    p = np.asarray(poles, complex)
    if np.any(p.real >= 0):
        raise ValueError(f"continuous poles must have negative real parts, got {p.tolist()}")
    c = np.poly(p)
    if np.max(np.abs(c.imag)) > 1e-9 * np.max(np.abs(c)):
        raise ValueError(f"poles {p.tolist()} do not come in conjugate pairs")
    return c.real[1:][::-1].copy()


def place_discrete(A: np.ndarray, B: np.ndarray, poles: Sequence[float]) -> np.ndarray:
    """State feedback ``K`` with ``eig(A − B K) = poles`` (``scipy.signal.place_poles``)."""
    p = np.asarray(poles, float)
    if p.size != A.shape[0]:
        raise ValueError(f"{p.size} poles given for a chain of {A.shape[0]} states")
    if np.any(np.abs(p) >= 1):
        raise ValueError(f"discrete poles must lie inside the unit circle, got {p.tolist()}")
    return scipy.signal.place_poles(A, B, p).gain_matrix


def observer_gain(A: np.ndarray, C: np.ndarray, poles: Sequence[float]) -> np.ndarray:
    """Luenberger gain ``L`` with ``eig(A − L C) = poles`` (dual pole placement)."""
    p = np.asarray(poles, float)
    if p.size != A.shape[0]:
        raise ValueError(f"{p.size} observer poles given for a chain of {A.shape[0]} states")
    if np.any(np.abs(p) >= 1):
        raise ValueError(f"discrete observer poles must lie inside the unit circle, got {p.tolist()}")
    return scipy.signal.place_poles(A.T, C.T, p).gain_matrix.T


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The discrete LQR ``ν = −K z`` minimising ``Σ zᵀQz + νᵀRν`` on ``z⁺ = A z + B ν``: ``(K, P)`` with ``P`` the
    stabilising solution of the discrete algebraic Riccati equation (``scipy.linalg.solve_discrete_are``)."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return K, P


def kalman_gain(A: np.ndarray, C: np.ndarray, W: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The steady-state Kalman filter of ``z⁺ = A z + B ν + w``, ``ζ = C z + v`` (``cov w = W``, ``cov v = V``) in
    current-estimate form ``ẑ = ẑ⁻ + L (ζ − C ẑ⁻)``, ``ẑ⁻⁺ = A ẑ + B ν``: ``(L, P⁻)`` with ``P⁻`` the predicted
    error covariance (the dual Riccati equation) and ``L = P⁻Cᵀ(C P⁻ Cᵀ + V)⁻¹``."""
    P = scipy.linalg.solve_discrete_are(A.T, C.T, W, V)
    L = np.linalg.solve(C @ P @ C.T + V, C @ P).T
    return L, P


@dataclass(frozen=True)
class ChainDesign:
    """The matrices of the flat controller and observer for ``m`` axes, chain length ``r``, period ``dt``.

    ``K`` (``m × r m``): ``ν = y_ref^(r) − K (z − z_ref)``; ``A, B`` the exact discrete chain;
    ``C`` selects the measured derivatives ``y … y^(q-1)``; ``L`` the observer gain (or ``None``).

    ``kind``: ``"paper"`` (today's design: gains or poles, a Luenberger observer fed with the input just computed,
    the feed-forward at the sample instant) or ``"lqg"`` (:func:`flatres.control.design.lqg_design`: LQR gains and a
    steady-state Kalman filter in current-estimate form, the feed-forward and the flat map at the middle of the
    hold interval, the computation delay ``delay`` compensated).  For ``"lqg"``, ``Q, R`` are the LQR weights and
    ``P`` the Riccati solution (the terminal cost of ``flat-mpc``), ``info`` what the design chose and why.
    """

    m: int
    r: int
    dt: float
    K: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    L: np.ndarray | None
    kind: str = "paper"
    delay: float = 0.0
    Q: np.ndarray | None = None
    R: np.ndarray | None = None
    P: np.ndarray | None = None
    info: dict | None = None
    #: integral action (LQG design): the gain ``K_i`` (``m × m``) on ``ι = ∫ (y − y_ref) dt``, ``ν −= K_i ι``
    Ki: np.ndarray | None = None

    def flow(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """``(A_h, B_h)`` of the ``m``-axis chain over a signed time ``h`` with ``ν`` held (:func:`chain_flow`)."""
        A1, B1 = chain_flow(self.r, h)
        I = np.eye(self.m)
        return np.kron(A1, I), np.kron(B1, I)

    @property
    def ref_offset(self) -> float:
        """The time after ``t_k`` at which the controller's reference jet is evaluated: ``0`` (``"paper"``), the
        middle ``delay + dt/2`` of the interval the new input is held over (``"lqg"``)."""
        return self.delay + self.dt / 2 if self.kind == "lqg" else 0.0

    def closed_loop_poles(self) -> np.ndarray:
        """The eigenvalues of ``A − B K`` (the state-feedback part of the loop, per step)."""
        return np.linalg.eigvals(self.A - self.B @ self.K)

    @staticmethod
    def build(m: int, r: int, dt: float, *, gains: Sequence[float] | None = None,
              continuous_poles: Sequence[complex] | None = None, discrete_poles: Sequence[float] | None = None,
              n_measured: int | None = None, observer_poles: Sequence[float] | None = None) -> "ChainDesign":
        """Exactly one of ``gains`` (``k_0 … k_{r-1}``), ``continuous_poles`` and ``discrete_poles`` sets ``K``."""
        given = [g is not None for g in (gains, continuous_poles, discrete_poles)]
        if sum(given) != 1:
            raise ValueError("give exactly one of gains, continuous_poles or discrete_poles")
        A1, B1 = chain_discrete(r, dt)
        if gains is not None:
            k = np.asarray(gains, float)
            if k.shape != (r,):
                raise ValueError(f"{k.size} gains given, the chain has r = {r} (k_0 … k_{r - 1})")
            K1 = k[None, :]
        elif continuous_poles is not None:
            K1 = gains_from_continuous_poles(continuous_poles)[None, :]
            if K1.shape[1] != r:
                raise ValueError(f"{K1.shape[1]} continuous poles given, the chain has r = {r}")
        else:
            K1 = place_discrete(A1, B1, discrete_poles)
        q = r if n_measured is None else n_measured
        if not 1 <= q <= r:
            raise ValueError(f"the observer measures 1 … r = {r} derivatives, got {q}")
        C1 = np.eye(r)[:q]
        L1 = observer_gain(A1, C1, observer_poles) if observer_poles is not None else None
        I = np.eye(m)
        return ChainDesign(m, r, dt, np.kron(K1, I), np.kron(A1, I), np.kron(B1, I), np.kron(C1, I),
                           None if L1 is None else np.kron(L1, I))
