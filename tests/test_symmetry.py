"""Symmetries of the plant (flatres.symmetry): the declaration, the checks and the data augmentation."""

import casadi as ca
import numpy as np
import pytest

from flatres.config import TrainConfig
from flatres.data import Dataset
from flatres.errors import UsageError
from flatres.plugins import get_system
from flatres.symmetry import Symmetry, augment, model_equivariance_error, plant_equivariance_error
from flatres.system import PureFeedbackSystem
from flatres.train import train_residual


@pytest.fixture(scope="module")
def quad3d():
    plugin = get_system("quad3d")
    cfg = plugin.config("hummingbird")
    return plugin, cfg, plugin.build(cfg)


def _points(cfg, n, seed=0):
    d = cfg.data
    rng = np.random.default_rng(seed)
    return (rng.uniform(d.x0_low, d.x0_high, size=(n, len(d.x0_low))),
            rng.uniform(d.u_low, d.u_high, size=(n, len(d.u_low))), rng)


def _forgets_heading():
    """Rotates p and v but not ψ: not a symmetry of a quadrotor whose thrust direction depends on ψ."""
    from flatres_quad3d import rot_z

    return Symmetry("no-heading", lambda x, a: ca.vertcat(ca.mtimes(rot_z(a), x[0:3]), ca.mtimes(rot_z(a), x[3:6]),
                                                          x[6:12]))


def test_the_quadrotor_is_equivariant_under_yaw_and_a_wrong_rotation_is_caught(quad3d):
    plugin, cfg, system = quad3d
    (yaw,) = system.symmetries
    X, U, rng = _points(cfg, 100)
    alphas = yaw.sample(rng, 100)
    f_p = system.plant_dynamics()
    assert model_equivariance_error(f_p, yaw, X, U, alphas) < 1e-12
    assert model_equivariance_error(f_p, _forgets_heading(), X, U, alphas) > 0.1
    # the same on the nominal model's held step (RK4), with ψ wrapped: g commutes with the integrator
    from flatres.simulate import plant_step

    step = plant_step(f_p, cfg.data.dt)
    periods = [system.periodic.get(n) for n in system.plant_state_names]
    wrapped = np.array(alphas) + 2 * np.pi  # the same rotations, the heading shifted by a full turn
    assert plant_equivariance_error(step, yaw, X[:20], U[:20], wrapped[:20], periods) < 1e-12
    assert plant_equivariance_error(step, _forgets_heading(), X[:20], U[:20], alphas[:20], periods) > 1e-3


def test_augment_adds_exact_images_of_each_trajectory_deterministically(quad3d):
    plugin, cfg, system = quad3d
    rng = np.random.default_rng(1)
    t = np.arange(6) * 0.01
    x = rng.normal(size=(3, 6, 12))
    u = rng.normal(size=(3, 5, 4))
    data = Dataset(t, x, u, state_names=system.plant_state_names, input_names=system.plant_input_names)
    out = augment(data, system.symmetries, 2, seed=7)
    assert len(out.trajectories) == 9 and out.meta["augmented"] == {"copies": 2, "symmetries": ["yaw"]}
    for a, b in zip(out.trajectories[:3], data.trajectories):
        assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
    for k, img in enumerate(out.trajectories[3:]):
        src = data.trajectories[k % 3]
        alpha = img.x[0, 8] - src.x[0, 8]  # the heading's shift is the rotation's angle, the same for every row
        assert np.allclose(img.x[:, 8] - src.x[:, 8], alpha, atol=1e-14)
        c, s = np.cos(alpha), np.sin(alpha)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        assert np.allclose(img.x[:, 0:3], src.x[:, 0:3] @ Rz.T, atol=1e-13)
        assert np.allclose(img.x[:, 3:6], src.x[:, 3:6] @ Rz.T, atol=1e-13)
        assert np.array_equal(img.x[:, 6:8], src.x[:, 6:8]) and np.array_equal(img.x[:, 9:], src.x[:, 9:])
        assert np.array_equal(img.u, src.u)
    again = augment(data, system.symmetries, 2, seed=7)
    assert all(np.array_equal(a.x, b.x) for a, b in zip(out.trajectories, again.trajectories))
    other = augment(data, system.symmetries, 2, seed=8)
    assert not np.allclose(other.trajectories[3].x, out.trajectories[3].x)
    assert augment(data, system.symmetries, 0, seed=7) is data


def _integrator(symmetries=()):
    """ẍ = u, the position in block 1: translations x ↦ x + α are its symmetry."""
    return PureFeedbackSystem(
        name="dint", m=1, r=2, f_bar=(lambda xs: xs[1], lambda xs: xs[2]),
        h=(lambda xs, xd: xd, lambda xs, xd: xd), substate_names=(("q",), ("v",)), input_names=("a",),
        symmetries=symmetries)


def test_a_positive_augment_without_a_symmetry_is_refused_and_a_bad_declaration_named():
    t = np.arange(4) * 0.1
    data = Dataset(t, np.zeros((30, 4, 2)), np.zeros((30, 3, 1)))
    with pytest.raises(UsageError, match=r"train\.augment = 2: system dint declares no symmetry"):
        train_residual(_integrator(), data, _structure(), TrainConfig(augment=2, epochs=1), seed=0)
    with pytest.raises(ValueError, match="its state action returns shape"):
        _integrator((Symmetry("shift", lambda x, a: x[0] + a),))
    with pytest.raises(TypeError, match="symmetries must hold"):
        _integrator(("shift",))
    with pytest.raises(ValueError, match="expected finite low < high"):
        Symmetry("shift", lambda x, a: x, low=1.0, high=1.0)
    with pytest.raises(ValueError, match="at least two"):
        Symmetry("flip", lambda x, a: x, values=(1.0,))


def _structure():
    from flatres.residual import ResidualStructure

    return ResidualStructure(r=2, blocks={2: (2,)})


def test_training_on_augmented_data_sees_the_images_and_a_finite_group_is_sampled_from_its_values():
    shift = Symmetry("shift", lambda x, a: ca.vertcat(x[0] + a, x[1]), low=-5, high=5)
    flip = Symmetry("flip", lambda x, a: (1 - 2 * a) * x, input=lambda u, a: (1 - 2 * a) * u, values=(0.0, 1.0))
    system = _integrator((shift, flip))
    assert set(flip.sample(np.random.default_rng(0), 50)) == {0.0, 1.0}
    rng = np.random.default_rng(2)
    dt = 0.05
    x0 = rng.uniform(-1, 1, size=(20, 2))
    u = rng.uniform(-1, 1, size=(20, 8, 1))
    x = np.zeros((20, 9, 2))
    x[:, 0] = x0
    for k in range(8):  # ẍ = u − 0.5 v (a damping the nominal model lacks: odd, so the flip keeps it)
        v = x[:, k, 1]
        x[:, k + 1, 1] = v + dt * (u[:, k, 0] - 0.5 * v)
        x[:, k + 1, 0] = x[:, k, 0] + dt * v
    data = Dataset(np.arange(9) * dt, x, u)
    plain = train_residual(system, data, _structure(), TrainConfig(epochs=2, augment=0), seed=0)[1]
    aug = train_residual(system, data, _structure(), TrainConfig(epochs=2, augment=3), seed=0)[1]
    assert aug.n_train + aug.n_val == 4 * (plain.n_train + plain.n_val)
