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
from flatres.simulate import rk4_step
from flatres.testing.registry_checks import (
    composer_vs_finite_differences,
    fornberg_weights,
    relative_residual,
    round_trip_against_nominal,
)

from .conftest import random_residual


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
    gives back the simulated state and input, and the nominal map does not (so the test can fail).  The
    residual, the input and the thresholds are relative to the plugin's own sizes on its check region
    (flatres.testing.registry_checks), so that a correct plugin of any scale passes."""
    system, ref, cfg = _ref_and_system(plugin)
    box = plugin.check_region(cfg)
    composer_vs_finite_differences(system, ref, relative_residual(system, box, seed=1), box).require()


def test_round_trip_reproduces_the_reference(plugin):
    """From Φ̂(jet(0)), applying Ψ̂(jet(t)) on f̄ + Δ̂ reproduces y(t) within 1e-6 of the flat output's scale; the
    nominal map on the augmented model drifts by more than 1e-3 of it (the round trip is not trivially met)."""
    system, ref, cfg = _ref_and_system(plugin)
    box = plugin.check_region(cfg)
    round_trip_against_nominal(system, ref, relative_residual(system, box, seed=2), box).require()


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
