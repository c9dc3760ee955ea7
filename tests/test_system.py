"""PureFeedbackSystem and PlantView validation, and the plant view of quad2d."""

import dataclasses

import casadi as ca
import numpy as np
import pytest

from flatres.config import DataConfig
from flatres.plugins import get_system
from flatres.simulate import Dataset
from flatres.system import PlantView


def quad():
    p = get_system("quad2d")
    return p, p.config(), p.build(p.config())


def test_wrong_block_counts_are_refused():
    _, _, s = quad()
    with pytest.raises(ValueError, match="3 nominal blocks"):
        dataclasses.replace(s, f_bar=s.f_bar[:3])
    with pytest.raises(ValueError, match="inverse maps"):
        dataclasses.replace(s, h=s.h[:2])
    with pytest.raises(ValueError, match="out of range"):
        dataclasses.replace(s, plant=dataclasses.replace(s.plant, state_index=(0, 1, 2, 3, 5, 99)))


def test_plant_view_of_quad2d():
    p, cfg, s = quad()
    assert s.observable_depth == 3  # p, v, (F, θ) are read off the plant; Ḟ is not
    f = s.plant_dynamics(p.true_residual(cfg))
    xp = np.array([0.1, 0.2, 0.3, -0.1, 0.05, 0.2])
    F, tau = 9.0, 0.1
    d = np.asarray(f(xp, [F, tau])).ravel()
    v = xp[2:4]
    drag = -0.01 * np.array([v[0], 0]) - 0.1 * np.linalg.norm(v) * v
    assert np.allclose(d[:2], v)
    assert np.allclose(d[2:4], [-F * np.sin(0.05), F * np.cos(0.05) - 9.81] + drag, atol=1e-9)
    assert np.allclose(d[4:], [0.2, tau / 0.1])


def test_plant_that_depends_on_a_dropped_coordinate_is_refused():
    _, _, s = quad()
    bad = dataclasses.replace(s, plant=dataclasses.replace(
        s.plant, state_index=(0, 1, 2, 3, 5), state_names=("px", "py", "vx", "vy", "theta")))
    with pytest.raises(ValueError, match="dynamic-extension coordinate"):
        bad.plant_dynamics()


def test_plant_view_validation():
    with pytest.raises(ValueError, match="lower bound 2.0 above upper bound 1.0"):
        PlantView((0,), (("u", 0),), ("x",), ("u",), (2.0,), (1.0,))
    with pytest.raises(ValueError, match="input source kind"):
        PlantView((0,), (("z", 0),), ("x",), ("u",), (0.0,), (1.0,))


def test_dataset_and_config_validation():
    with pytest.raises(ValueError, match="shapes disagree"):
        Dataset(np.arange(3.0), np.zeros((2, 3, 1)), np.zeros((2, 3, 1)))
    with pytest.raises(ValueError, match="NaN"):
        Dataset(np.arange(3.0), np.full((1, 3, 1), np.nan), np.zeros((1, 2, 1)))
    with pytest.raises(ValueError, match="whole number of steps"):
        DataConfig(n_trajectories=1, duration=0.305, dt=0.01, x0_low=[0], x0_high=[1], u_low=[0], u_high=[1])
    with pytest.raises(ValueError, match="x0_low > x0_high"):
        DataConfig(n_trajectories=1, duration=0.3, x0_low=[2], x0_high=[1], u_low=[0], u_high=[1])


def test_mx_graphs_with_external_functions_compose():
    """The composer accepts MX systems whose blocks call external Functions (the Callback route)."""
    from flatres.flatmap import compose

    p, cfg, s = quad()
    xs, xu = s.symbols()
    f2 = ca.Function("f2_ext", [xs[2]], [s.f_bar[1](xs)])  # an opaque Function of (F, θ)
    mx = dataclasses.replace(s, symbolic=ca.MX, f_bar=(s.f_bar[0], lambda z: f2(z[2]), s.f_bar[2], s.f_bar[3]))
    jet = p.references(cfg)[0].jet(0.3, 4)[0]
    a = compose(s, p.true_residual(cfg)).flat(jet)
    b = compose(mx, p.true_residual(cfg)).flat(jet)
    for x, y in zip(a, b):
        assert np.allclose(np.asarray(x), np.asarray(y), atol=1e-12)
    assert np.allclose(np.asarray(compose(mx).forward(a[0])), np.asarray(compose(s).forward(a[0])), atol=1e-12)
