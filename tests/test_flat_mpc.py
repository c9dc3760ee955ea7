"""The flat-chain MPC building block (flat-mpc, after Greeff & Schoellig 2018)."""

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

from flatres.control import flat_mpc as fmpc
from flatres.control.flat_mpc import FlatChainMPC, condensed_chain_qp
from flatres.control.linear import ChainDesign, chain_discrete
from flatres.flatmap import compose
from flatres.plugins import get_system

M, R_CHAIN, DT = 2, 4, 0.01


@pytest.fixture(scope="module")
def quad():
    p = get_system("quad2d")
    s = p.build(p.config("paper"))
    return s, compose(s), ChainDesign.build(M, R_CHAIN, DT, gains=[3.96, 12.08, 13.16, 6.03])


def make(quad, N=10, lo=None, hi=None, **kw):
    s, fm, d = quad
    blo, bhi = s.plant_input_bounds
    return FlatChainMPC(s, fm, d.A, d.B, np.eye(R_CHAIN * M), 1e-2 * np.eye(M), N, DT,
                        blo if lo is None else lo, bhi if hi is None else hi, s.pf_to_plant(), **kw)


def hover_window(N, y=(0.0, 1.0)):
    z = np.zeros(R_CHAIN * M)
    z[:M] = y
    return np.tile(z[:, None], (1, N)), np.zeros((M, N))


def circle_window(N, radius=1.0, period=2.0, t0=0.3):
    """The jet of ``y = radius (cos ωt, sin ωt)`` at ``t0 + k dt``: z (r m × N) and y^(4) (m × N)."""
    w = 2 * np.pi / period
    t = t0 + DT * np.arange(N)
    ders = []
    for k in range(R_CHAIN + 1):  # d^k/dt^k (cos, sin)(ωt) = ω^k (cos, sin)(ωt + kπ/2)
        ders.append(radius * w**k * np.vstack([np.cos(w * t + k * np.pi / 2), np.sin(w * t + k * np.pi / 2)]))
    return np.vstack(ders[:R_CHAIN]), ders[R_CHAIN]


def test_condensed_qp_predicts_the_chain_and_its_first_move_is_lqr():
    rng = np.random.default_rng(0)
    A1, B1 = chain_discrete(R_CHAIN, DT)
    A, B = np.kron(A1, np.eye(M)), np.kron(B1, np.eye(M))
    Q, R = np.diag(rng.uniform(0.5, 2, R_CHAIN * M)), np.diag([1e-2, 3e-2])
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    H, F, S_x, S_u = condensed_chain_qp(A, B, Q, R, P, 7)
    e0, V = rng.normal(size=R_CHAIN * M), rng.normal(size=7 * M)
    e, E = e0, [e0]
    for k in range(7):
        e = A @ e + B @ V[k * M:(k + 1) * M]
        E.append(e)
    assert np.allclose(S_x @ e0 + S_u @ V, np.concatenate(E), atol=1e-12)
    cost = sum(E[k] @ Q @ E[k] + V[k * M:(k + 1) * M] @ R @ V[k * M:(k + 1) * M] for k in range(7)) + E[7] @ P @ E[7]
    const = e0 @ (S_x.T @ scipy.linalg.block_diag(*([Q] * 7 + [P])) @ S_x) @ e0
    assert np.isclose(0.5 * V @ H @ V + e0 @ F.T @ V + const, cost, rtol=1e-10)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    assert np.allclose(-np.linalg.solve(H, F @ e0)[:M], -K @ e0, atol=1e-9 * np.abs(K @ e0).max())


def test_bad_qp_inputs_are_refused():
    A1, B1 = chain_discrete(2, DT)
    with pytest.raises(ValueError, match="R must be positive definite"):
        condensed_chain_qp(A1, B1, np.eye(2), np.zeros((1, 1)), np.eye(2), 3)
    with pytest.raises(ValueError, match="horizon N must be a positive integer, got 0"):
        condensed_chain_qp(A1, B1, np.eye(2), np.eye(1), np.eye(2), 0)
    with pytest.raises(ValueError, match=r"Q has shape \(3, 3\), expected \(2, 2\)"):
        condensed_chain_qp(A1, B1, np.eye(3), np.eye(1), np.eye(2), 3)


def test_inactive_constraints_give_the_lqr_move(quad):
    mpc = make(quad)
    Zr, Vr = circle_window(mpc.N, radius=0.2)
    e0 = np.r_[0.01, -0.02, 0.005, 0.0, 0.0, 0.01, 0.0, 0.0]
    nu, status, w = mpc.solve(e0, Zr, Vr)
    assert int(status) == 0
    assert np.abs(np.asarray(w)[mpc.N * M:]).max() < 1e-9  # no slack
    assert np.allclose(np.asarray(nu).ravel(), Vr[:, 0] - mpc.K @ e0, rtol=0, atol=1e-8)
    # the same through the QP solver itself (solve() skips it when the unconstrained optimum is feasible)
    g, a, lba, uba, ok = mpc.qp_data(e0, Zr, Vr)
    x = np.asarray(mpc.solver(h=mpc._H, g=g, a=a, lba=lba, uba=uba, lbx=mpc._lbx)["x"]).ravel()
    assert int(ok) == 1 and np.allclose(x[:M], -mpc.K @ e0, rtol=0, atol=1e-8)


def _linearised_input(quad, z, nu_ref, nu):
    """The plant input linearised in ν at (z, ν_ref), by CasADi here (independently of the module)."""
    s, fm, _ = quad
    zs, ns = ca.SX.sym("z", R_CHAIN * M), ca.SX.sym("n", M)
    _, up = s.pf_to_plant()(*fm.flat(ca.vertcat(zs, ns)))
    f = ca.Function("u", [zs, ns], [up, ca.jacobian(up, ns)])
    u0, Jn = (np.asarray(v) for v in f(z, nu_ref))
    return u0.ravel() + Jn @ (np.asarray(nu).ravel() - nu_ref)


@pytest.mark.parametrize("window", ["hover", "circle"])
def test_binding_torque_limit_is_kept_where_lqr_violates_it(quad, window):
    s, fm, _ = quad
    tau_max = 0.02
    mpc = make(quad, lo=[0.0, -tau_max], hi=[25.0, tau_max])
    Zr, Vr = hover_window(mpc.N) if window == "hover" else circle_window(mpc.N, radius=0.2, period=4.0)
    e0 = np.zeros(R_CHAIN * M)
    e0[0] = 0.5  # half a metre off in p_x: the LQR asks for a sharp roll
    z0 = Zr[:, 0] + e0
    nu, status, w = mpc.solve(e0, Zr, Vr)
    assert int(status) == 0
    lqr = Vr[:, 0] - mpc.K @ e0
    u_lqr = _linearised_input(quad, z0, Vr[:, 0], lqr)
    u_mpc = _linearised_input(quad, z0, Vr[:, 0], nu)
    assert abs(u_lqr[1]) > 1.5 * tau_max  # the bound binds: LQR violates it
    assert abs(u_mpc[1]) <= tau_max + 1e-7
    assert 0.0 <= u_mpc[0] <= 25.0
    assert np.abs(np.asarray(w)[mpc.N * M:]).max() < 1e-6  # feasible without slack


def test_nonfinite_data_fall_back(quad):
    mpc = make(quad)
    Zr, Vr = hover_window(mpc.N)
    nu, status, _ = mpc.solve(np.full(R_CHAIN * M, np.nan), Zr, Vr)
    assert int(status) == 3 and np.isnan(np.asarray(nu)).all()  # documented: no finite move exists, status says so
    Zr[4, 5] = np.nan  # a non-finite acceleration at a later knot: the QP cannot be formed, the LQR move (knot 0) can
    e0 = np.r_[0.01, 0, 0, 0, 0, 0, 0, 0]
    nu, status, _ = mpc.solve(e0, Zr, Vr)
    assert int(status) == 1
    assert np.allclose(np.asarray(nu).ravel(), Vr[:, 0] - mpc.K @ e0, atol=1e-12)


def test_qp_is_built_once_and_called_symbolically(quad):
    before = fmpc.conic_builds
    mpc = make(quad, N=5)
    assert fmpc.conic_builds == before + 1
    solver, function = mpc.solver, mpc.function
    e0, Z, V = ca.MX.sym("e0", R_CHAIN * M), ca.MX.sym("Z", R_CHAIN * M * 5), ca.MX.sym("V", M, 5)
    outer = ca.Function("outer", [e0, Z, V], [2 * mpc.nu(e0, Z, V), mpc.nu(e0, Z, V)])
    assert fmpc.conic_builds == before + 1 and mpc.solver is solver and mpc.function is function
    Zr, Vr = hover_window(5)
    e = np.r_[0.01, 0.02, 0, 0, 0, 0, 0, 0]
    a, b = outer(e, Zr.ravel(order="F"), Vr)
    assert np.allclose(np.asarray(a), 2 * np.asarray(b)) and np.allclose(np.asarray(b).ravel(), -mpc.K @ e, atol=1e-8)
    with pytest.raises(TypeError, match="SX expression"):
        mpc.nu(ca.SX.sym("e", R_CHAIN * M), Zr, Vr)
    with pytest.raises(ValueError, match="z_ref_seq has 8 entries"):
        mpc.nu(e, Zr[:, 0], Vr)


def test_wrong_chain_is_refused(quad):
    s, fm, d = quad
    with pytest.raises(ValueError, match="not the exact ZOH chain"):
        FlatChainMPC(s, fm, d.A, d.B, np.eye(8), np.eye(2), 5, 0.02, *s.plant_input_bounds, s.pf_to_plant())
    with pytest.raises(ValueError, match="unknown QP solver 'gurobi'"):
        make(quad, solver="gurobi")
