"""The 3D quadrotor (quad3d): its nominal model, and RotorPy as its real plant (skipped without flatres[rotorpy])."""

from __future__ import annotations

import math
import sys

import casadi as ca
import flatres_quad3d as q3
import numpy as np
import pytest

from flatres.errors import UsageError
from flatres.plugins import get_system
from flatres.simulate import rk4_step


@pytest.fixture(scope="module")
def plugin():
    return get_system("quad3d")


@pytest.fixture(scope="module")
def system(plugin):
    return plugin.build(plugin.config())


def _pf_points(rng, n, mg):
    """Random [x_1; x_2; x_3; x_4; u] with F > 0, |φ| < π/2 (where h_2 inverts f̄_2) and θ anywhere in (−π, π)."""
    P = rng.uniform(-2, 2, size=(n, 20))
    P[:, 3] = rng.uniform(-7, 7, n)  # ψ beyond one turn
    P[:, 8] = rng.uniform(0.2, 3.0, n) * mg
    P[:, 9] = rng.uniform(-1.4, 1.4, n)
    P[:, 10] = rng.uniform(-3.0, 3.0, n)
    return P


# --------------------------------------------------------------------------- nominal model
def test_builds_with_the_plant_view_and_configs(plugin, system):
    assert system.m == 4 and system.r == 4 and system.n == 16
    assert system.plant_state_names == list(q3.PLANT_STATE_NAMES)
    assert system.plant_input_names == ["F", "phiddot", "thetaddot", "psiddot"]
    assert set(plugin.configs()) == {"hummingbird", "crazyflie"}
    cf = plugin.config("crazyflie")
    assert cf.params["mass"] == 0.03 and cf.residual == {2: [2]} and cf.closed_loop.bandwidth_max == 4.0
    assert "psi" in system.periodic
    f = system.plant_dynamics()  # raises if the plant's derivatives read an extension state
    assert f.size1_in(0) == 12 and f.size1_in(1) == 4


def test_inverse_maps_invert_the_blocks(system):
    """h_k(x_1 … x_k, f̄_k(x_1 … x_{k+1})) = x_{k+1} (Assumption 3) at random points, ψ beyond a turn."""
    xs, _ = system.symbols()
    P = _pf_points(np.random.default_rng(0), 300, 0.5 * 9.81)
    for k in range(1, 5):
        fk = system.f_bar[k - 1](xs[: k + 1])
        back = ca.Function("hk", [ca.vertcat(*xs)], [system.h[k - 1](xs[:k], fk) - xs[k]]).map(P.shape[0])
        err = np.abs(np.asarray(back(P.T)))
        assert err.max() < 1e-10, f"h_{k} does not invert f̄_{k}: {err.max():.3g}"


def test_h2_of_f2_recovers_the_attitude_and_thrust(system):
    """The velocity block's inverse map on its own: F, φ, θ, ψ̈ back from (v̇, ψ̈) and ψ."""
    xs, _ = system.symbols()
    h2f2 = ca.Function("h2f2", [xs[0], xs[2]], [system.h[1](xs[:2], system.f_bar[1](xs[:3]))])
    rng = np.random.default_rng(1)
    for _ in range(50):
        x1 = np.r_[rng.normal(size=3), rng.uniform(-10, 10)]
        x3 = np.r_[rng.uniform(0.5, 20), rng.uniform(-1.5, 1.5), rng.uniform(-3.1, 3.1), rng.normal()]
        assert np.allclose(np.asarray(h2f2(x1, x3)).ravel(), x3, atol=1e-10)


def test_singular_sets_are_where_the_velocity_block_determinant_vanishes(system):
    """det D_{x_3} f̄_2 (by CasADi) is F² cos φ / m³: zero on F = 0 and φ = ±π/2, not at θ = ±π/2."""
    det = q3.jacobian_determinant_x3(system)
    m = 0.5
    rng = np.random.default_rng(2)
    for _ in range(20):
        x1 = np.r_[rng.normal(size=3), rng.uniform(-4, 4)]
        F, phi, th = rng.uniform(0.5, 10), rng.uniform(-3, 3), rng.uniform(-3, 3)
        assert float(det(x1, [F, phi, th, 0.3])) == pytest.approx(F**2 * math.cos(phi) / m**3, rel=1e-10, abs=1e-12)
    assert abs(float(det(x1, [0.0, 0.2, 0.1, 0]))) < 1e-12
    assert abs(float(det(x1, [3.0, math.pi / 2, 0.1, 0]))) < 1e-12
    assert abs(float(det(x1, [3.0, 0.2, math.pi / 2, 0]))) > 1.0
    where = [s.where for s in system.singular_sets]
    assert where == [{"F": 0.0}, {"phi": math.pi / 2}, {"phi": -math.pi / 2}]
    assert system.singular_sets[0].margin == pytest.approx(0.1 * 0.5 * 9.81)
    assert all("F² cos φ / m³" in s.reason for s in system.singular_sets)


def test_references_start_with_finite_jets_and_keep_the_tilt_small(plugin):
    from flatres.flatmap import compose

    for name, tilt in (("hummingbird", 30), ("crazyflie", 20)):
        cfg = plugin.config(name)
        fm = compose(plugin.build(cfg))
        refs = plugin.references(cfg)
        assert [r.name for r in refs] == ["circle", "lissajous"]
        for ref in refs:
            assert np.all(np.isfinite(ref.jet(0.0, 4)))
            X, _ = fm.state_and_input(ref.jet(np.linspace(0, ref.duration, 300), 4))
            assert np.degrees(np.abs(X[:, 9:11]).max()) < tilt, (name, ref.name)
    circle = plugin.references(plugin.config())[0]
    v = np.linalg.norm(circle.jet(np.linspace(0, 3, 7), 1)[:, 4:7], axis=1)
    assert np.allclose(v, 2 * math.pi * 1.5 / 3.4) and circle.duration == pytest.approx(6.8)
    bad = plugin.config().references[0].model_copy(update={"params": {"radius": 1.5, "wobble": 1}})
    with pytest.raises(UsageError, match="wobble"):
        plugin.reference(bad, plugin.config())
    with pytest.raises(UsageError, match="radius must be positive"):
        plugin.reference(bad.model_copy(update={"params": {"radius": -1.0}}), plugin.config())


def test_params_default_to_the_vehicle_and_refuse_unknown_keys(plugin):
    P = q3.Quad3DParams(vehicle="crazyflie")
    assert (P.mass, P.Izz) == (0.03, 2.89e-5)
    assert P.F_max == pytest.approx(4 * 2.3e-8 * 2500**2)
    assert q3.Quad3DParams(vehicle="crazyflie", mass=0.04).mass == 0.04
    with pytest.raises(ValueError, match="drag"):
        q3.Quad3DParams(drag=0.1)
    with pytest.raises(ValueError, match="blimp"):
        q3.Quad3DParams(vehicle="blimp")


def test_true_plant_without_rotorpy_says_how_to_install_it(plugin, monkeypatch):
    monkeypatch.setitem(sys.modules, "rotorpy", None)  # import rotorpy raises ImportError
    with pytest.raises(UsageError, match=r"pip install 'flatres\[rotorpy\]'"):
        plugin.true_plant(plugin.config())


# --------------------------------------------------------------------------- RotorPy
def test_params_equal_rotorpys():
    pytest.importorskip("rotorpy")
    from flatres_quad3d.rotorpy_plant import vehicle_params

    for vehicle, table in q3.VEHICLES.items():
        qp = vehicle_params(vehicle)
        for key, value in table.items():
            assert qp[key] == value, (vehicle, key)
        assert qp["Ixy"] == qp["Ixz"] == qp["Iyz"] == 0.0  # the nominal inertia is diagonal
        assert q3.vehicle_thrust_max(vehicle) == pytest.approx(qp["num_rotors"] * qp["k_eta"] *
                                                               qp["rotor_speed_max"] ** 2)


def test_mapping_pair_inverts_and_matches_the_kinematics():
    """command_to_plant_input ∘ plant_input_to_command = id; and the ω̇ it implies is the time derivative of
    ω = W(η) η̇ along η(t) = η + η̇ t + η̈ t²/2 (central differences), so W and Ẇ η̇ are right."""
    pytest.importorskip("rotorpy")
    from flatres_quad3d.rotorpy_plant import body_rates, command_to_plant_input, plant_input_to_command

    J = np.array([3.65e-3, 3.68e-3, 7.03e-3])
    fwd, inv = plant_input_to_command(J), command_to_plant_input(J)
    w = body_rates()
    rng = np.random.default_rng(3)
    h = 1e-5
    for _ in range(20):
        x = np.r_[rng.normal(size=6), rng.uniform(-1, 1, 2), rng.uniform(-6, 6), rng.uniform(-3, 3, 3)]
        u = np.r_[rng.uniform(1, 10), rng.uniform(-20, 20, 3)]
        thrust, M = fwd(x, u)
        assert np.allclose(np.asarray(inv(x, thrust, M)).ravel(), u, rtol=1e-10, atol=1e-10)
        eta, etad, etadd = x[6:9], x[9:12], u[1:4]

        def om(t, eta=eta, etad=etad, etadd=etadd):
            return np.asarray(w(eta + etad * t + 0.5 * etadd * t**2, etad + etadd * t)).ravel()

        omd = (om(h) - om(-h)) / (2 * h)
        o = om(0.0)
        M_fd = J * omd + np.cross(o, J * o)
        assert np.allclose(np.asarray(M).ravel(), M_fd, rtol=1e-6, atol=1e-9)


@pytest.fixture(scope="module")
def nominal_step(system):
    return rk4_step(system.plant_dynamics(), 0.01)


def _one_steps(plant, step, seed=4, n=6):
    rng = np.random.default_rng(seed)
    errs = []
    for _ in range(n):
        x = np.r_[rng.uniform(-1, 1, 6), rng.uniform(-0.5, 0.5, 2), rng.uniform(-3, 3), rng.uniform(-2, 2, 3)]
        u = np.r_[rng.uniform(0.8, 1.2) * 0.5 * 9.81, rng.uniform(-5, 5, 3)]
        native = plant.step(plant.initial(x, np.random.default_rng(0)), u, 0.01)
        errs.append(np.abs(plant.view(native) - np.asarray(step(x, u)).ravel()))
    return np.max(errs, axis=0)


def test_one_rotorpy_step_matches_the_nominal_plant_view(nominal_step):
    """Without aerodynamics and with fast motors (τ_m = 0.1 ms), one 10 ms RotorPy step from random (x_p, u_p)
    is the RK4 step of the nominal plant view.  What remains (measured: p 6e-7, v 2e-4, η 5e-6, η̇ 7e-4) is the
    motor lag, |ΔF| τ_m / m ≤ 0.3 g τ_m ≈ 3e-4 m/s in v, and the moment held over the step where the plant view
    holds η̈ (W(η) changes over the step: O(dt² |d η̈/dt|) ≈ 1e-3 rad/s in η̇); the tolerances are 3–10 times
    those.  With a wrong nominal inertia (doubled) the rates are off by dt |η̈| ≈ 4e-2: the test can fail."""
    pytest.importorskip("rotorpy")
    from flatres_quad3d.rotorpy_plant import RotorPyPlant

    plant = RotorPyPlant(conditions={"aero": False}, overrides={"tau_m": 1e-4})
    E = _one_steps(plant, nominal_step)
    tol = np.r_[[1e-5] * 3, [1e-3] * 3, [5e-5] * 3, [3e-3] * 3]
    assert np.all(E < tol), dict(zip(q3.PLANT_STATE_NAMES, E))
    wrong = RotorPyPlant(conditions={"aero": False}, overrides={"tau_m": 1e-4},
                         inertia=2 * np.array([3.65e-3, 3.68e-3, 7.03e-3]))
    assert _one_steps(wrong, nominal_step)[9:12].max() > 1e-2


def test_view_of_initial_is_the_state_and_natives_are_not_modified():
    pytest.importorskip("rotorpy")
    from flatres_quad3d.rotorpy_plant import RotorPyPlant

    plant = RotorPyPlant(conditions={"wind": [1.0, 0.0, 0.0], "gusts": 0.5}, seed=3)
    rng = np.random.default_rng(5)
    for _ in range(10):
        x = np.r_[rng.normal(size=6), rng.uniform(-1, 1, 2), rng.uniform(-9, 9), rng.normal(size=3)]
        assert np.allclose(plant.view(plant.initial(x, np.random.default_rng(0))), x, rtol=0, atol=1e-12)
    native = plant.initial(x, np.random.default_rng(0))
    before = plant.view(native).copy()
    u = np.array([5.0, 1.0, -1.0, 0.5])
    a = plant.view(plant.step(native, u, 0.01))
    b = plant.view(plant.step(native, u, 0.01))  # the gust stream lives in the native state: the same step
    assert np.array_equal(plant.view(native), before) and np.array_equal(a, b)
    # the plant's seed makes gusts reproducible and distinct between seeds
    runs = {}
    for seed in (0, 0, 1):
        p = plant.with_conditions(seed=seed)
        nat = p.initial(x, np.random.default_rng(seed))
        for _ in range(20):
            nat = p.step(nat, u, 0.01)
        runs.setdefault(seed, []).append(p.view(nat))
    assert np.array_equal(runs[0][0], runs[0][1]) and not np.allclose(runs[0][0], runs[1][0])


def test_conditions_are_checked():
    pytest.importorskip("rotorpy")
    from flatres_quad3d.rotorpy_plant import RotorPyPlant

    plant = RotorPyPlant()
    assert "aero on" in plant.description
    with pytest.raises(UsageError, match="rain"):
        plant.with_conditions({"rain": 1})
    with pytest.raises(UsageError, match="wind"):
        plant.with_conditions({"wind": [1.0, 2.0]})
    with pytest.raises(UsageError, match="gusts"):
        plant.with_conditions({"gusts": -1.0})
    with pytest.raises(UsageError, match="tau_motor"):
        RotorPyPlant(overrides={"tau_motor": 0.1})
    assert "aero off" in plant.with_conditions({"aero": False}).description


def test_yaw_winds_continuously_over_a_full_turn():
    """A spin at ψ̇ = 3 rad/s from ψ = 3 rad (next to the quaternion's branch cut) for 2.5 s: ψ grows by 7.5 rad
    without a jump (the view unwraps to the branch nearest the previous angles).  Without aerodynamics: RotorPy's
    rotor drag damps a spin (ψ̇ falls from 3 to 0.3 rad/s in 2.5 s with aero on)."""
    pytest.importorskip("rotorpy")
    from flatres_quad3d.rotorpy_plant import RotorPyPlant

    plant = RotorPyPlant(conditions={"aero": False})
    x = np.r_[np.zeros(6), 0.0, 0.0, 3.0, 0.0, 0.0, 3.0]
    native = plant.initial(x, np.random.default_rng(0))
    psi = [x[8]]
    for _ in range(250):
        native = plant.step(native, [0.5 * 9.81, 0.0, 0.0, 0.0], 0.01)
        psi.append(plant.view(native)[8])
    d = np.diff(psi)
    assert psi[-1] - psi[0] > 2 * math.pi + 1.0
    assert np.all((d > 0.02) & (d < 0.04)), (d.min(), d.max())


def test_se3_control_tracks_the_circle():
    pytest.importorskip("rotorpy")
    from flatres_quad3d.rotorpy_plant import RotorPyPlant, se3_track

    plugin = get_system("quad3d")
    circle = plugin.references(plugin.config())[0]
    out = se3_track(RotorPyPlant(), circle, duration=1.0)
    assert out["positions"].shape == (101, 3) and out["states"].shape == (101, 12)
    assert np.allclose(out["positions"][0], circle.jet(0.0, 0)[0, :3], atol=1e-12)
    assert out["mean_position_error"] < 0.2
    assert out["time_per_update_ns"] > 0


def test_collected_flights_are_a_dataset_that_replays_and_round_trips(tmp_path):
    """Two 1 s min-snap flights: the right shapes, finite; without noise, the recorded u_p stepped through the plant
    from the recorded start reproduces the recorded states (u_p is the SE3 command mapped back); save/load."""
    pytest.importorskip("rotorpy")
    from flatres_quad3d.rotorpy_plant import RotorPyPlant, collect_flights, random_input_flights

    from flatres.data import Dataset

    plant = RotorPyPlant()
    ds = collect_flights(plant, 2, 1.0, seed=7)
    assert ds.x.shape == (2, 101, 12) and ds.u.shape == (2, 100, 4)
    assert np.all(np.isfinite(ds.x)) and np.all(np.isfinite(ds.u))
    assert ds.state_names == list(q3.PLANT_STATE_NAMES) and ds.input_names == list(q3.PLANT_INPUT_NAMES)
    assert ds.meta == {"seed": 7, "dt": 0.01, "source": "rotorpy SE3Control min-snap flights"}
    assert np.linalg.norm(ds.x[:, -1, 3:6], axis=1).max() > 0.3  # it flew
    native = plant.initial(ds.x[0, 0], np.random.default_rng(0))
    for k in range(100):
        native = plant.step(native, ds.u[0, k], 0.01)
    assert np.allclose(plant.view(native), ds.x[0, -1], atol=1e-9)
    system = get_system("quad3d").build(get_system("quad3d").config())
    path = ds.save(tmp_path / "flights.npz")
    back = Dataset.load(path, system)
    assert np.array_equal(back.x, ds.x) and np.array_equal(back.u, ds.u)
    noisy = collect_flights(plant, 1, 1.0, seed=7, noise_std=1e-3)  # flight 0 of seed 7 again, measured noisily
    assert np.std(noisy.x[0] - ds.x[0]) == pytest.approx(1e-3, rel=0.1)
    assert not np.allclose(noisy.u[0], ds.u[0])  # u_p is mapped at the measured state
    rand = random_input_flights(plant, 2, 0.1, seed=1)
    assert rand.x.shape == (2, 11, 12) and rand.meta["source"].startswith("rotorpy random-input")
    with pytest.raises(UsageError, match="noise_std"):
        collect_flights(plant, 1, 0.1, noise_std=[1.0, 2.0])
