"""The shared trainer (Section 5): targets, determinism, and that learning helps."""

import numpy as np
import pytest
import torch

from flatres.experiments.open_loop import evaluate_open_loop
from flatres.experiments.reproduce import sample_data
from flatres.flatmap import compose
from flatres.plugins import get_system
from flatres.residual import ResidualStructure
from flatres.train import residual_targets, train_residual


@pytest.fixture(scope="module")
def quad():
    plugin = get_system("quad2d")
    cfg = plugin.config("paper")
    cfg = cfg.model_validate({**cfg.model_dump(), "data": {**cfg.data.model_dump(), "n_trajectories": 400}})
    return plugin, cfg, plugin.build(cfg), sample_data(plugin, cfg, seed=0)


def _true_delta(plugin, cfg, Z):
    import casadi as ca

    v = ca.SX.sym("v", 2)
    f = ca.Function("d", [v], [plugin.true_residual(cfg).funcs[2](v)])
    return np.asarray(f.map(Z.shape[0])(Z.T)).T


def test_targets_approximate_the_true_residual(quad):
    plugin, cfg, system, data = quad
    st = plugin.residual_structure(cfg)
    err = {}
    for method in ("euler", "rk4"):
        z, y = residual_targets(system, data, st, method)[2]
        assert z.shape == (data.n_transitions, 2) and y.shape == z.shape
        err[method] = np.sqrt(np.mean((y - _true_delta(plugin, cfg, z)) ** 2))
    # the drag is of order 1e-2 m/s²; RK4 targets are an order of magnitude closer than Euler's
    assert err["rk4"] < 1e-3
    assert err["rk4"] < 0.2 * err["euler"]


def test_unobservable_block_is_refused(quad):
    plugin, cfg, system, data = quad
    with pytest.raises(ValueError, match=r"block 3 cannot be learned from plant data.*x_4"):
        residual_targets(system, data, ResidualStructure(r=4, blocks={3: (3,)}), "euler")


def test_training_is_deterministic_and_reduces_the_open_loop_error(quad):
    plugin, cfg, system, data = quad
    tc = cfg.train.model_copy(update={"epochs": 3})
    st = plugin.residual_structure(cfg)
    res, rep = train_residual(system, data, st, tc, seed=0, progress=False)
    res2, _ = train_residual(system, data, st, tc, seed=0, progress=False)
    for a, b in zip(res.module.parameters(), res2.module.parameters()):
        assert torch.equal(a, b)
    assert rep.val_loss[-1] < rep.val_loss[0] or rep.train_loss[-1] < rep.train_loss[0]
    assert next(res.module.parameters()).dtype == torch.float64
    true = plugin.true_residual(cfg)
    ref = plugin.references(cfg)[0]
    e_nom = evaluate_open_loop(system, compose(system, None), true, ref).error
    e_learned = evaluate_open_loop(system, compose(system, res), true, ref).error
    assert e_learned < 0.3 * e_nom


def test_dataset_sampling_is_seeded_and_within_the_box(quad):
    plugin, cfg, system, data = quad
    again = sample_data(plugin, cfg, seed=0)
    other = sample_data(plugin, cfg, seed=1)
    assert np.array_equal(data.x, again.x) and not np.array_equal(data.x, other.x)
    lo, hi = np.array(cfg.data.x0_low), np.array(cfg.data.x0_high)
    assert np.all(data.x[:, 0] >= lo) and np.all(data.x[:, 0] <= hi)
    assert np.all(data.u >= np.array(cfg.data.u_low)) and np.all(data.u <= np.array(cfg.data.u_high))
    assert data.x.shape == (400, cfg.data.n_steps + 1, 6)
