"""Flatness-based linear MPC on the Brunovsky chain (``flat-mpc``), after Greeff & Schoellig, "Flatness-based model
predictive control for quadrotor trajectory tracking", IROS 2018.

The flat output ``y ∈ R^m`` of a pure-feedback system (the paper's Theorem 1/3) turns the dynamics into the chain
``y^(r) = ν`` with state ``z = [y; ẏ; …; y^(r-1)]`` (blocks of ``m``, as :class:`flatres.control.linear.ChainDesign`
stacks them).  On the exact zero-order-hold chain ``e_{k+1} = A e_k + B δν_k`` of the tracking error
``e = z − z_ref``, ``δν = ν − ν_ref``, the MPC minimises ``Σ_{k<N} e_kᵀ Q e_k + δν_kᵀ R δν_k + e_Nᵀ P e_N``.  The
plant input ``u(z, ν)`` (the flat map ``(Φ̂, Ψ̂)`` read through the plant view) is nonlinear in ``(z, ν)``; as in
Greeff & Schoellig its limits are imposed on the linearisation along the reference,
``u_k ≈ u(z_ref,k, ν_ref,k) + J_z,k e_k + J_ν,k δν_k`` (Jacobians by CasADi), which keeps the QP linear.

The constraints are soft (exact ℓ1 penalty :data:`SLACK_PENALTY` on slack variables), so the QP is always feasible;
it is solved by a CasADi ``conic`` Function built once (:data:`QP_SOLVER`), and the first move is a symbolic
expression that a bigger MX ``ca.Function`` (a controller update) can call.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import casadi as ca
import numpy as np
import scipy.linalg

from ..flatmap import FlatMap, checked_flat_map
from ..system import PureFeedbackSystem
from .fast import compile_c
from .linear import chain_discrete

SLACK_PENALTY = 1e6
"""ℓ1 weight ``ρ`` of the constraint slacks (an exact penalty: for ``ρ`` above the largest multiplier of the hard
QP the soft QP has the hard QP's solution whenever that one is feasible; otherwise the violation is the least
ℓ1 one)."""

SLACK_QUADRATIC = 1.0
"""Quadratic weight of the slacks, ``½ SLACK_QUADRATIC s²``: it makes the QP Hessian positive definite (which the
active-set solvers need) and changes nothing while the constraints hold (``s = 0``)."""

QP_SOLVER = "daqp"
"""The ``ca.conic`` plugin used by default.  Measured on quad2d (m = 2, r = 4, hover, Q = I, R = 1e-2 I, the QP data
compiled, the conic interpreted; median µs per call of a Function wrapping :meth:`FlatChainMPC.nu`, 2-core machine,
CasADi 3.8.2, ``/work/scratch/flat_mpc_bench.py``): with ``|τ| ≤ 0.02`` binding, daqp 160 (N = 10) and 613
(N = 20), qpoases 143 and 445, osqp 12 900 and 83 000 (and off by up to 6e-6); with no row binding all three skip
the QP (8–20 µs; the LQR move costs 1–2 µs).  daqp is the default: it agrees with the unconstrained optimum to
1e-8, keeps no state between calls (qpOASES hot-starts from its previous call, which makes it the fastest when
binding but makes the result depend on the call history, and it prints its banner), and returns NaN rather than
raising on a breakdown, which the LQR fallback catches.  None of the three can be code-generated here (CasADi's
wheel ships no daqp/qpOASES headers), so the outer Function stays interpreted."""

QP_SOLVERS = ("daqp", "qrqp", "qpoases", "osqp")
"""The plugins :class:`FlatChainMPC` accepts (each configured here for accuracy and for no printing)."""

_SOLVER_OPTIONS: dict[str, dict] = {
    "daqp": {},
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
    "qpoases": {"printLevel": "none", "sparse": False},
    "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 20000, "polish": True},
             "warm_start_primal": True, "warm_start_dual": True},
}

#: how many conic QP solvers this module has built (one per :class:`FlatChainMPC`; never one per call)
conic_builds = 0


class CondensedQP(NamedTuple):
    """The condensed QP ``½ Vᵀ H V + e0ᵀ Fᵀ V`` and the prediction ``E = S_x e0 + S_u V``."""

    H: np.ndarray  #: ``N n_u × N n_u``
    F: np.ndarray  #: ``N n_u × n_e``
    S_x: np.ndarray  #: ``(N+1) n_e × n_e``, block ``k`` is ``A^k``
    S_u: np.ndarray  #: ``(N+1) n_e × N n_u``, block ``(k, j)`` is ``A^{k-1-j} B`` for ``j < k``


def _matrix(a, name: str, shape: tuple[int, int]) -> np.ndarray:
    a = np.asarray(a, float)
    if a.shape != shape:
        raise ValueError(f"{name} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite entries at {np.argwhere(~np.isfinite(a)).tolist()[:4]}")
    return a


def _check_weight(a: np.ndarray, name: str, definite: bool) -> None:
    if not np.allclose(a, a.T, rtol=0, atol=1e-12 * max(1.0, np.abs(a).max())):
        raise ValueError(f"{name} is not symmetric (largest asymmetry {np.abs(a - a.T).max():.3g})")
    lam = np.linalg.eigvalsh(a).min()
    if definite and lam <= 0:
        raise ValueError(f"{name} must be positive definite, its smallest eigenvalue is {lam:.3g}")
    if not definite and lam < -1e-12 * max(1.0, np.abs(a).max()):
        raise ValueError(f"{name} must be positive semi-definite, its smallest eigenvalue is {lam:.3g}")


def condensed_chain_qp(A, B, Q, R, P, N: int) -> CondensedQP:
    """The condensed (dense, input-only) QP of the finite-horizon linear MPC (Greeff & Schoellig 2018, Sec. III;
    the standard condensing of e.g. Borrelli, Bemporad & Morari, *Predictive Control*, Sec. 8.2):

    ``min Σ_{k<N} e_kᵀ Q e_k + δν_kᵀ R δν_k + e_Nᵀ P e_N`` s.t. ``e_{k+1} = A e_k + B δν_k``
    equals ``½ Vᵀ H V + e0ᵀ Fᵀ V + const`` in ``V = [δν_0; …; δν_{N-1}]``, with
    ``H = 2 (S_uᵀ Q̄ S_u + R̄)``, ``F = 2 S_uᵀ Q̄ S_x``, ``Q̄ = diag(Q, …, Q, P)``, ``R̄ = diag(R, …, R)`` and the
    stacked prediction ``E = [e_0; …; e_N] = S_x e0 + S_u V``.  With ``P`` the DARE solution the unconstrained
    first move ``−(H⁻¹ F e0)_0`` is the infinite-horizon LQR move ``−K e0``.
    """
    if isinstance(N, bool) or not isinstance(N, (int, np.integer)) or N < 1:
        raise ValueError(f"horizon N must be a positive integer, got {N!r}")
    A = np.asarray(A, float)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A must be square, got shape {A.shape}")
    n = A.shape[0]
    A = _matrix(A, "A", (n, n))
    B = np.asarray(B, float)
    if B.ndim != 2 or B.shape[0] != n:
        raise ValueError(f"B has shape {B.shape}, expected ({n}, n_u) for A of shape {A.shape}")
    nu = B.shape[1]
    B = _matrix(B, "B", (n, nu))
    Q, P, R = _matrix(Q, "Q", (n, n)), _matrix(P, "P", (n, n)), _matrix(R, "R", (nu, nu))
    _check_weight(Q, "Q", False)
    _check_weight(P, "P", False)
    _check_weight(R, "R", True)
    N = int(N)
    powers = [np.eye(n)]
    for _ in range(N):
        powers.append(A @ powers[-1])
    S_x = np.vstack(powers)
    S_u = np.zeros(((N + 1) * n, N * nu))
    for k in range(1, N + 1):
        for j in range(k):
            S_u[k * n:(k + 1) * n, j * nu:(j + 1) * nu] = powers[k - 1 - j] @ B
    Qbar = scipy.linalg.block_diag(*([Q] * N + [P]))
    Rbar = np.kron(np.eye(N), R)
    H = 2.0 * (S_u.T @ Qbar @ S_u + Rbar)
    H = 0.5 * (H + H.T)
    F = 2.0 * S_u.T @ Qbar @ S_x
    return CondensedQP(H, F, S_x, S_u)


def lqr_gain(A, B, Q, R) -> tuple[np.ndarray, np.ndarray]:
    """``(K, P)``: the infinite-horizon discrete LQR gain ``K = (R + BᵀPB)⁻¹ BᵀPA`` with ``P`` the solution of the
    discrete algebraic Riccati equation (``scipy.linalg.solve_discrete_are``)."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    P = 0.5 * (P + P.T)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return K, P


class FlatChainMPC:
    """Linear MPC on the flat chain with linearised plant-input limits (Greeff & Schoellig 2018): the first move
    ``ν_0 = ν_ref,0 + δν_0`` of the soft-constrained condensed QP (:func:`condensed_chain_qp`).

    * ``system``, ``flat_map``: the pure-feedback model and its flat map (Theorem 3; the same objects, checked
      by :func:`flatres.flatmap.checked_flat_map`);
    * ``A`` (``r m × r m``), ``B`` (``r m × m``): the ``m``-axis chain, which must be the exact ZOH
      ``kron(chain_discrete(r, dt), I_m)``; ``Q`` (``r m × r m``), ``R`` (``m × m``) the weights, ``N`` the horizon;
      ``P``: the terminal weight, by default the DARE solution (then the unconstrained move is the LQR move);
    * ``lo``, ``hi``: limits of the *plant* input (``n_u`` entries each, ``±inf`` for none), and ``to_plant``:
      ``(x_pf, u_pf) -> (x_plant, u_plant)`` as ``system.pf_to_plant()`` returns it;
    * ``solver``: one of :data:`QP_SOLVERS` (default :data:`QP_SOLVER`); ``compile_data``: the QP data (linearisation
      and condensing, an SX Function) as generated C through :func:`flatres.control.fast.compile_c` (falls back to
      interpreted; :attr:`data_backend` says which).

    The plant input along the reference, ``u(z, ν) = to_plant(Φ̂(z), Ψ̂(z, ν))``, is linearised with
    ``casadi.jacobian`` at each knot; the rows ``lo ≤ u_k ≤ hi`` for ``k = 0 … N−1`` (only the entries with a
    finite limit) become ``G_k V − s_k ≤ hi − c_k`` and ``G_k V + s_k ≥ lo − c_k`` with one slack ``s_k ≥ 0``
    per row, penalised by ``SLACK_PENALTY · Σ s + ½ SLACK_QUADRATIC ‖s‖²``.  When the unconstrained optimum
    ``V = −H⁻¹ F e0`` satisfies every row it is the QP's solution (with ``s = 0``) and the solver is not called
    (a short-circuit ``if_else``): the common tracking case costs no QP.  The error ``e0`` is taken as given: angle
    entries of the flat output must be wrapped by the caller.  The solver is built once, here; :meth:`nu` only calls it.

    Attributes: ``K`` (LQR gain, ``m × r m``), ``P``, ``qp`` (:class:`CondensedQP`), ``solver`` (the conic Function,
    or ``None`` when no plant input has a finite limit: then the move is the closed-form unconstrained one),
    ``function`` (the MX Function of :meth:`solve`), ``n_w`` (QP variables), ``n_con`` (constrained input entries
    per knot).
    """

    def __init__(self, system: PureFeedbackSystem, flat_map: FlatMap, A, B, Q, R, N: int, dt: float, lo, hi,
                 to_plant: Callable, P=None, solver: str | None = None, compile_data: bool = False):
        global conic_builds
        fm = checked_flat_map(flat_map, system, flat_map.residual if isinstance(flat_map, FlatMap) else None,
                              "FlatChainMPC")
        m, r = system.m, system.r
        n_e = r * m
        if not (isinstance(dt, (int, float, np.floating)) and np.isfinite(dt) and dt > 0):
            raise ValueError(f"sampling time dt must be a positive finite number, got {dt!r}")
        A = _matrix(A, "A", (n_e, n_e))
        B = _matrix(B, "B", (n_e, m))
        A1, B1 = chain_discrete(r, float(dt))
        Aw, Bw = np.kron(A1, np.eye(m)), np.kron(B1, np.eye(m))
        if not (np.allclose(A, Aw, rtol=1e-10, atol=1e-12) and np.allclose(B, Bw, rtol=1e-10, atol=1e-12)):
            raise ValueError(f"(A, B) are not the exact ZOH chain of r = {r}, m = {m} at dt = {dt} "
                             f"(largest difference {max(np.abs(A - Aw).max(), np.abs(B - Bw).max()):.3g}); build "
                             "them as kron(chain_discrete(r, dt), I_m) (ChainDesign.A, ChainDesign.B)")
        Q = _matrix(Q, "Q", (n_e, n_e))
        R = _matrix(R, "R", (m, m))
        _check_weight(Q, "Q", False)
        _check_weight(R, "R", True)
        K, P_dare = lqr_gain(A, B, Q, R)
        P = P_dare if P is None else _matrix(P, "P", (n_e, n_e))
        self.qp = condensed_chain_qp(A, B, Q, R, P, N)
        self.system, self.flat_map, self.N, self.dt = system, fm, int(N), float(dt)
        self.A, self.B, self.Q, self.R, self.P, self.K = A, B, Q, R, P, K
        name = solver if solver is not None else QP_SOLVER
        if name not in QP_SOLVERS:
            raise ValueError(f"unknown QP solver {name!r}; expected one of {', '.join(QP_SOLVERS)}")
        if not ca.has_conic(name):
            raise ValueError(f"CasADi {ca.__version__} has no conic plugin {name!r}; "
                             f"available here: {[s for s in QP_SOLVERS if ca.has_conic(s)]}")
        self.solver_name = name

        # the plant input as a function of the chain state and input, and its Jacobians (CasADi)
        sym = system.symbolic
        zs, ns = sym.sym("z", n_e), sym.sym("nu", m)
        x_pf, u_pf = fm.flat(ca.vertcat(zs, ns))
        _, up = to_plant(x_pf, u_pf)
        n_u = up.numel()
        lo = np.asarray(lo, float).ravel()
        hi = np.asarray(hi, float).ravel()
        if lo.shape != (n_u,) or hi.shape != (n_u,):
            raise ValueError(f"input bounds lo, hi have {lo.size} and {hi.size} entries; the plant input has {n_u}")
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
            raise ValueError(f"input bounds must satisfy lo ≤ hi (no NaN), got lo = {lo.tolist()}, hi = {hi.tolist()}")
        self.lo, self.hi = lo, hi
        self.plant_input = ca.Function("plant_input", [zs, ns], [up, ca.jacobian(up, zs), ca.jacobian(up, ns)],
                                       ["z", "nu"], ["u", "J_z", "J_nu"])
        idx = [i for i in range(n_u) if np.isfinite(lo[i]) or np.isfinite(hi[i])]
        self.constrained = idx
        self.n_con = len(idx)
        Nn = self.N
        n_v = Nn * m
        n_s = Nn * self.n_con
        self.n_w = n_v + n_s

        # the QP data as one Function of the error and the reference window (built once)
        e0 = sym.sym("e0", n_e)
        Zr = sym.sym("z_ref", n_e, Nn)
        Vr = sym.sym("nu_ref", m, Nn)
        H, F, S_x, S_u = self.qp
        g_v = ca.mtimes(ca.DM(F), e0)
        self._unconstrained = ca.DM(-np.linalg.solve(H, F)[:m])  # first block of −H⁻¹F: the unconstrained move
        if self.n_con:
            U, Jz, Jn = self.plant_input.map(Nn)(Zr, Vr)
            rows, lbs, ubs = [], [], []
            sel = ca.DM(np.eye(n_u)[idx])
            for k in range(Nn):
                Jzk, Jnk = Jz[:, k * n_e:(k + 1) * n_e], Jn[:, k * m:(k + 1) * m]
                Ek = np.zeros((m, n_v))
                Ek[:, k * m:(k + 1) * m] = np.eye(m)
                Gk = ca.mtimes(Jzk, ca.DM(S_u[k * n_e:(k + 1) * n_e])) + ca.mtimes(Jnk, ca.DM(Ek))
                ck = U[:, k] + ca.mtimes(Jzk, ca.mtimes(ca.DM(S_x[k * n_e:(k + 1) * n_e]), e0))
                rows.append(ca.mtimes(sel, Gk))
                lbs.append(ca.DM(lo[idx]) - ca.mtimes(sel, ck))
                ubs.append(ca.DM(hi[idx]) - ca.mtimes(sel, ck))
            G = ca.vertcat(*rows)
            I_s = ca.DM.eye(n_s)
            Aw_ = ca.vertcat(ca.horzcat(G, -I_s), ca.horzcat(G, I_s))
            g = ca.vertcat(g_v, SLACK_PENALTY * ca.DM.ones(n_s))
            lba = ca.vertcat(-ca.inf * ca.DM.ones(n_s), *lbs)
            uba = ca.vertcat(*ubs, ca.inf * ca.DM.ones(n_s))
            # the constraint matrix as a dense pattern: the solver's sparsity must not depend on structural zeros
            # of one reference's Jacobians
            Aw_ = ca.densify(Aw_)
            # non-finite data would make the conic Function raise (CasADi checks lba ≤ uba): such a QP is replaced
            # by a trivial one (zero cost and rows, 0 ≤ ±s ≤ 0) and flagged, and the caller falls back to LQR
            ok = ca.sum1(ca.fabs(ca.vertcat(e0, ca.vec(U), ca.vec(Jz), ca.vec(Jn))) < ca.inf) \
                >= n_e + U.numel() + Jz.numel() + Jn.numel()
            g = ca.if_else(ok, g, ca.DM.zeros(g.shape))
            Aw_ = ca.if_else(ok, Aw_, ca.DM.zeros(Aw_.shape))
            lba = ca.if_else(ok, lba, ca.DM.zeros(lba.shape))
            uba = ca.if_else(ok, uba, ca.DM.zeros(uba.shape))
            self.qp_data = ca.Function("flat_mpc_qp_data", [e0, Zr, Vr], [g, Aw_, lba, uba, ok],
                                       ["e0", "z_ref", "nu_ref"], ["g", "a", "lba", "uba", "ok"])
            self.data_backend = "interpreted"
            if compile_data:  # the QP data as generated C (the conic itself cannot be code-generated here)
                self.qp_data, self.data_backend = compile_c(self.qp_data)
            Hw = scipy.linalg.block_diag(H, SLACK_QUADRATIC * np.eye(n_s))
            self._H = ca.DM(Hw)
            self._lbx = ca.DM(np.r_[np.full(n_v, -np.inf), np.zeros(n_s)])
            opts = dict(_SOLVER_OPTIONS[name])
            opts["error_on_fail"] = False
            self.solver = ca.conic("flat_mpc_qp", name, {"h": self._H.sparsity(), "a": Aw_.sparsity()}, opts)
            conic_builds += 1
        else:
            self.qp_data = None
            self.solver = None
        self.function = self._build_function()

    # ------------------------------------------------------------------ the symbolic first move
    def _build_function(self) -> ca.Function:
        m, n_e, Nn = self.system.m, self.system.r * self.system.m, self.N
        e0 = ca.MX.sym("e0", n_e)
        Zr = ca.MX.sym("z_ref", n_e, Nn)
        Vr = ca.MX.sym("nu_ref", m, Nn)
        w0 = ca.MX.sym("w0", self.n_w)
        lqr = Vr[:, 0] - ca.mtimes(ca.DM(self.K), e0)
        if self.solver is None:
            dnu = ca.mtimes(self._unconstrained, e0)
            w = ca.mtimes(ca.DM(-np.linalg.solve(self.qp.H, self.qp.F)), e0)
            fallback = ca.MX(0)
        else:
            g, a, lba, uba, data_ok = self.qp_data(e0, Zr, Vr)
            n_s = self.n_w - Nn * m
            w_unc = ca.vertcat(ca.mtimes(ca.DM(-np.linalg.solve(self.qp.H, self.qp.F)), e0), ca.MX.zeros(n_s))
            rows = ca.mtimes(a, w_unc)
            # the unconstrained optimum is feasible (a NaN compares false: infeasible, and the QP path decides)
            free = ca.logic_and(data_ok, ca.sum1(ca.logic_and(rows >= lba, rows <= uba)) >= rows.numel())
            x = ca.MX.sym("x", self.n_w)
            gs, as_, ls, us = (ca.MX.sym(nm, v.sparsity())
                               for nm, v in (("g", g), ("a", a), ("lba", lba), ("uba", uba)))
            take = ca.Function("take_unconstrained", [x, w0, gs, as_, ls, us], [x])
            qp = ca.Function("solve_qp", [x, w0, gs, as_, ls, us],
                             [self.solver(h=self._H, g=gs, a=as_, lba=ls, uba=us, lbx=self._lbx, x0=w0)["x"]])
            # short-circuit: the solver is evaluated only when some row of the unconstrained optimum is violated
            branch = ca.Function.if_else("flat_mpc_branch", take, qp)
            w = branch(free, w_unc, w0, g, a, lba, uba)
            dnu = w[:m]
            # a NaN compares false: ok is 0 unless the data and every entry of the solution are finite
            ok = ca.logic_and(data_ok, ca.sum1(ca.fabs(w) < ca.inf) >= self.n_w)
            fallback = 1 - ok
        nu_qp = Vr[:, 0] + dnu
        nu0 = ca.if_else(fallback, lqr, nu_qp) if self.solver is not None else nu_qp
        bad = ca.sum1(ca.fabs(nu0) < ca.inf) < m
        status = fallback + 2 * bad
        return ca.Function("flat_mpc", [e0, Zr, Vr, w0], [nu0, status, w],
                           ["e0", "z_ref", "nu_ref", "w0"], ["nu", "status", "w"])

    def _args(self, e0, z_ref_seq, nu_ref_seq):
        m, n_e, Nn = self.system.m, self.system.r * self.system.m, self.N
        out = []
        for v, rows, what in ((e0, n_e, "e0"), (z_ref_seq, n_e, "z_ref_seq"), (nu_ref_seq, m, "nu_ref_seq")):
            if isinstance(v, ca.SX):
                raise TypeError(f"FlatChainMPC: {what} is an SX expression; the QP solver is a conic Function, which "
                                "CasADi evaluates on MX symbols or numbers only (build the caller's Function with MX)")
            if not isinstance(v, ca.MX):
                v = ca.DM(np.asarray(v, float))
            cols = 1 if what == "e0" else Nn
            if v.numel() != rows * cols:
                raise ValueError(f"FlatChainMPC: {what} has {v.numel()} entries ({v.shape[0]}×{v.shape[1]}), expected "
                                 f"{rows}×{cols}")
            if v.shape != (rows, cols):
                v = ca.reshape(v, rows, cols)
            out.append(v)
        return out

    def solve(self, e0, z_ref_seq, nu_ref_seq, w0=None):
        """``(ν_0, status, w)`` of the soft-constrained QP (class docstring) for the error ``e0 = z_0 − z_ref,0``
        (``r m``) and the reference window ``z_ref_seq`` (``r m × N``, column ``k`` = ``z_ref(t_k)``, or its
        ``N r m`` column-major stacking) and ``nu_ref_seq`` (``m × N``, column ``k`` = ``y_ref^(r)(t_k)``).

        ``w0`` (``n_w`` entries, default zeros): the initial guess of the QP variables ``[V; s]``, e.g. the
        previous solution ``w`` shifted (the conic's ``x0``: osqp warm-starts from it;
        daqp was not faster with it when measured; qpOASES hot-starts from its own previous call).
        ``status``: ``0`` solved; ``1`` the QP solution was not finite and ``ν_0`` is the unconstrained LQR move
        ``ν_ref,0 − K e0`` instead; ``+ 2`` the returned ``ν_0`` is itself not finite (a non-finite ``e0`` or
        reference).  Works on MX symbols (one call node of :attr:`function`) and on numbers (DM results).
        """
        e0, Zr, Vr = self._args(e0, z_ref_seq, nu_ref_seq)
        if w0 is None:
            w0 = ca.DM.zeros(self.n_w)
        return self.function(e0, Zr, Vr, w0)

    def nu(self, e0, z_ref_seq, nu_ref_seq):
        """The first move ``ν_0 = ν_ref,0 + δν_0`` of the flat MPC (Greeff & Schoellig 2018), ``m`` entries, with the
        LQR fallback of :meth:`solve` (same arguments; ``status`` and ``w`` dropped)."""
        return self.solve(e0, z_ref_seq, nu_ref_seq)[0]
