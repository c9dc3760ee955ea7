"""The composer (Theorem 3) and the forward map, for every registered system."""

import dataclasses

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatres.experiments.open_loop import evaluate_open_loop
from flatres.flatmap import compose
from flatres.regularity import check_model, sample_region
from flatres.simulate import rk4_step, rollout_staged

from .conftest import random_residual


def fornberg_weights(z: float, x: np.ndarray, order: int) -> np.ndarray:
    """Finite-difference weights for derivatives 0 … order at z on nodes x (Fornberg's recursion)."""
    n = len(x)
    c = np.zeros((n, order + 1))
    c1, c4 = 1.0, x[0] - z
    c[0, 0] = 1.0
    for i in range(1, n):
        mn, c2, c5, c4 = min(i, order), 1.0, c4, x[i] - z
        for j in range(i):
            c3 = x[i] - x[j]
            c2 *= c3
            if j == i - 1:
                for k in range(mn, 0, -1):
                    c[i, k] = c1 * (k * c[i - 1, k - 1] - c5 * c[i - 1, k]) / c2
                c[i, 0] = -c1 * c5 * c[i - 1, 0] / c2
            for k in range(mn, 0, -1):
                c[j, k] = (c4 * c[j, k] - k * c[j, k - 1]) / c3
            c[j, 0] = c4 * c[j, 0] / c3
        c1 = c2
    return c


def test_fornberg_weights_differentiate_a_polynomial():
    x = 0.1 * np.arange(-4, 5)
    W = fornberg_weights(0.0, x, 4)
    f = 1 + 2 * x + 3 * x**2 + 4 * x**3 + 5 * x**4
    assert np.allclose(W.T @ f, [1, 2, 6, 24, 120], atol=1e-8)


def _ref_and_system(plugin):
    cfg = plugin.config()
    return plugin.build(cfg), plugin.references(cfg)[0], cfg


def test_composer_matches_finite_differences_of_a_simulated_trajectory(plugin):
    """Simulate f̄ + Δ̂ under a smooth input; the jet of y from finite differences, fed to Φ̂ and Ψ̂,
    gives back the simulated state and input."""
    system, ref, _ = _ref_and_system(plugin)
    res = random_residual(system, seed=1)
    fm = compose(system, res)
    x0, u0 = fm.flat(ref.jet(0.0, system.r)[0])
    x0, u0 = np.asarray(x0).ravel(), np.asarray(u0).ravel()
    f = system.dynamics(res)
    # smooth input u(t) = u0 + a sin(2t) + b t, integrated with a fine RK4 at stage times
    a = 0.02 * (1 + np.abs(u0))
    b = 0.01 * (1 + np.abs(u0))

    def u_of(t):
        return u0 + a * np.sin(2 * t) + b * t

    dt, K = 1e-3, 600
    ts = (dt * np.arange(K)[:, None] + np.array([0, dt / 2, dt])[None, :]).ravel()
    U = np.array([u_of(t) for t in ts]).reshape(K, 3, -1)
    X = rollout_staged(f, dt, x0, U)
    m, r = system.m, system.r
    k0, h = 300, 25  # stencil of 13 points spaced 25 steps around t* = 0.3 s
    idx = k0 + h * np.arange(-6, 7)
    W = fornberg_weights(0.0, dt * (idx - k0), r)
    Y = X[idx, :m]
    jet = np.concatenate([W[:, k] @ Y for k in range(r + 1)])
    x_fd, u_fd = fm.flat(jet)
    scale = 1 + np.abs(X[k0])
    assert np.max(np.abs(np.asarray(x_fd).ravel() - X[k0]) / scale) < 1e-5
    assert np.max(np.abs(np.asarray(u_fd).ravel() - u_of(dt * k0)) / (1 + np.abs(u0))) < 1e-4
    # and the nominal map does not (the residual matters, so the test can fail)
    xn, un = compose(system, None).flat(jet)
    assert np.max(np.abs(np.asarray(un).ravel() - u_of(dt * k0)) / (1 + np.abs(u0))) > 1e-3


def test_round_trip_reproduces_the_reference(plugin):
    """From Φ̂(jet(0)), applying Ψ̂(jet(t)) on f̄ + Δ̂ reproduces y(t) within 1e-6."""
    system, ref, _ = _ref_and_system(plugin)
    res = random_residual(system, seed=2)
    fm = compose(system, res)
    dt = 0.01
    K = int(round(ref.duration / dt))
    ts = (dt * np.arange(K)[:, None] + np.array([0, dt / 2, dt])[None, :]).ravel()
    x, u = fm.state_and_input(ref.jet(ts, system.r))
    X = rollout_staged(system.dynamics(res), dt, x[0], u.reshape(K, 3, -1))
    err = np.linalg.norm(X[1:, :system.m] - ref.jet(dt * np.arange(1, K + 1), 0), axis=1)
    assert err.max() < 1e-6
    # the nominal map on the augmented model drifts: the round trip is not trivially satisfied
    xn, un = compose(system, None).state_and_input(ref.jet(ts, system.r))
    Xn = rollout_staged(system.dynamics(res), dt, xn[0], un.reshape(K, 3, -1))
    assert np.linalg.norm(Xn[-1, :system.m] - ref.jet(dt * K, 0)[0]) > 1e-3


@settings(max_examples=25, deadline=None)
@given(t=st.floats(0, 14), seed=st.integers(0, 3))
def test_forward_map_inverts_phi(t, seed):
    """forward(Φ̂(jet)) = jet: the forward map recovers y … y^(r-1) of a state under f̄ + Δ̂."""
    from flatres.plugins import registry

    for plugin in registry().values():
        system, ref, _ = _ref_and_system(plugin)
        fm = compose(system, random_residual(system, seed=seed))
        jet = ref.jet(t, system.r - 1)[0]
        back = np.asarray(fm.forward(fm.phi(jet))).ravel()
        assert np.allclose(back, jet, rtol=1e-9, atol=1e-9)
        jet_full = ref.jet(t, system.r)[0]
        x, u = fm.flat(jet_full)
        assert np.allclose(np.asarray(fm.forward_full(x, u)).ravel(), jet_full, rtol=1e-9, atol=1e-9)


def test_model_is_consistent_on_its_region(plugin):
    """Assumptions 2 and 3 hold on each plugin's own check region."""
    cfg = plugin.config()
    system = plugin.build(cfg)
    rep = check_model(system, sample_region(system, plugin.check_region(cfg), 500))
    assert rep.ok, rep.singular_set
    assert all(c.max_error < 1e-8 for c in rep.consistency)


def test_broken_inverse_map_is_caught(plugin):
    cfg = plugin.config()
    system = plugin.build(cfg)
    k = system.r  # break the last inverse map: a 1 % gain error
    h = list(system.h)
    good = h[k - 1]
    h[k - 1] = lambda xs, xd: 1.01 * good(xs, xd)
    broken = dataclasses.replace(system, h=tuple(h))
    rep = check_model(broken, sample_region(broken, plugin.check_region(cfg), 300))
    assert not rep.ok
    bad = [c for c in rep.consistency if c.n_failed]
    assert [c.k for c in bad] == [k]


def test_quad2d_singular_set_is_F_nonpositive():
    from flatres.plugins import get_system

    plugin = get_system("quad2d")
    cfg = plugin.config()
    system = plugin.build(cfg)
    box = dict(plugin.check_region(cfg), F=(-2.0, 15.0))
    rep = check_model(system, sample_region(system, box, 1000))
    assert rep.n_failed > 0
    assert len(rep.singular_set) == 1 and rep.singular_set[0].startswith("F <= ")
    assert float(rep.singular_set[0].split()[2]) <= 0.0
    # an exactly singular point, F = 0, is flagged by regularity itself
    P = sample_region(system, plugin.check_region(cfg), 5, include_corners=False)
    P[:, system.coordinate_names.index("F")] = 0.0
    rep0 = check_model(system, P)
    assert rep0.regularity[1].n_singular == 5 and rep0.regularity[1].min_abs_det == 0.0


@pytest.mark.parametrize("config", ["paper", "paper-text"])
def test_quad2d_open_loop_true_and_nominal(config):
    """True residual: open-loop error below 1e-8 m; nominal: the paper's 0.312 / 0.238 within 15 %."""
    from flatres.plugins import get_system

    plugin = get_system("quad2d")
    cfg = plugin.config(config)
    system, true = plugin.build(cfg), plugin.true_residual(cfg)
    paper = {"circle": 0.312, "lemniscate": 0.238}
    for ref in plugin.references(cfg):
        e_true = evaluate_open_loop(system, compose(system, true), true, ref).error
        assert e_true < 1e-8
        e_nom = evaluate_open_loop(system, compose(system, None), true, ref).error
        if config == "paper":
            assert abs(e_nom - paper[ref.name]) < 0.15 * paper[ref.name]


def test_smooth_norm_differentiates_at_rest():
    """‖v‖ v in the true drag has a finite derivative at v = 0 (CasADi's norm_2 has a NaN derivative there)."""
    from flatres.plugins import get_system

    plugin = get_system("quad2d")
    res = plugin.true_residual(plugin.config())
    v = ca.SX.sym("v", 2)
    d = res.funcs[2](v)
    J = ca.Function("J", [v], [ca.jacobian(d, v), ca.jacobian(ca.jacobian(d, v)[:, 0], v)])
    j1, j2 = J([0.0, 0.0])
    assert np.all(np.isfinite(np.asarray(j1))) and np.all(np.isfinite(np.asarray(j2)))


def test_rk4_step_is_fourth_order():
    x = ca.SX.sym("x")
    u = ca.SX.sym("u")
    f = ca.Function("f", [x, u], [-x + u])
    errs = []
    for dt in (0.1, 0.05):
        step = rk4_step(f, dt)
        xk = 1.0
        for _ in range(int(round(1 / dt))):
            xk = float(step(xk, 0.0))
        errs.append(abs(xk - np.exp(-1)))
    assert 14 < errs[0] / errs[1] < 18


def test_open_loop_path_has_one_row_per_step():
    from flatres.plugins import get_system

    plugin = get_system("quad2d")
    cfg = plugin.config()
    system, true = plugin.build(cfg), plugin.true_residual(cfg)
    ref = plugin.references(cfg)[0]
    r = evaluate_open_loop(system, compose(system, true), true, ref)
    K = int(round(ref.duration / 0.01))
    assert r.path.shape == (K + 1, 2) and r.reference.shape == (K + 1, 2)
    assert np.allclose(r.path, r.reference, atol=1e-8)
