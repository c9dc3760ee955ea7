"""The unicycle plugin: its true residual (Definition 1, physics), the v = 0 singularity (Assumption 2),
its references and sampling ranges, and the open loop with the true residual (Section 6.1)."""

import dataclasses

import casadi as ca
import numpy as np
import pytest
from flatres_unicycle import drift_curvature, line, rolling_resistance

from flatres.admission import check_reference
from flatres.config import ReferenceConfig
from flatres.experiments.closed_loop import run_flat
from flatres.experiments.open_loop import evaluate_open_loop
from flatres.experiments.reproduce import sample_data
from flatres.flatmap import compose
from flatres.plugins import get_system
from flatres.regularity import check_model, sample_region
from flatres.residual import NeuralResidual, periodic_inputs
from flatres.simulate import rollout_staged
from flatres.train import residual_targets


@pytest.fixture(scope="module")
def uni():
    plugin = get_system("unicycle")
    cfg = plugin.config()
    return plugin, cfg, plugin.build(cfg)


def _delta(plugin, cfg):
    """The true residual Δ(x) stacked, as a Function of the pure-feedback state, and its Jacobian."""
    f = plugin.true_residual(cfg).function(2)
    x = ca.SX.sym("x", 4)
    return f, ca.Function("J", [x], [ca.jacobian(f(x), x)])


def test_true_residual_is_lower_triangular_and_reads_p_and_v(uni):
    """Δ_1 = 0 and Δ_2 reads x_1 = p and x_2 (Definition 1); no block reads beyond its own sub-state."""
    plugin, cfg, _ = uni
    _, J = _delta(plugin, cfg)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.uniform([-1, -1, 0.3, -3], [1, 1, 2, 3])
        Jn = np.asarray(J(x))
        assert np.all(Jn[:2] == 0.0)  # Δ_1 ≡ 0
        assert np.any(Jn[2:, :2] != 0.0) and np.any(Jn[2:, 2:] != 0.0)  # Δ_2 reads p and (v, θ)
    st = plugin.true_residual(cfg).structure
    assert st.blocks == {2: (1, 2)} and plugin.residual_structure(cfg).blocks == {2: (1, 2)}


def test_rolling_resistance_opposes_motion_and_is_smooth_at_rest(uni):
    plugin, cfg, _ = uni
    f, _ = _delta(plugin, cfg)
    rng = np.random.default_rng(1)
    P = rng.uniform([-2, -2, -2, -4], [2, 2, 2, 4], size=(400, 4))
    D = np.asarray(f.map(400)(P.T)).T
    v = P[:, 2]
    assert np.all(D[:, 2] * v < 0)  # −R(v) v < 0: the resistance always opposes the motion
    vs = np.linspace(-2, 2, 401)
    R = rolling_resistance(vs, cfg.params)
    assert np.all(np.diff(R) > 0) and np.allclose(R, -R[::-1])  # increasing, odd: zero at rest
    # magnitude: Coulomb μ g plus viscous and quadratic terms, of the order of a real wheeled robot
    mu_g = cfg.params["mu_rr"] * cfg.params["g"]
    assert mu_g < rolling_resistance(1.0, cfg.params) < mu_g + cfg.params["c_v"] + cfg.params["c_d"] + 1e-12
    # first and second derivatives exist at v = 0 (CasADi's norm_2 would have a NaN derivative there)
    x = ca.SX.sym("x", 4)
    d = f(x)
    J = ca.Function("J", [x], [ca.jacobian(d, x), ca.jacobian(ca.jacobian(d, x)[:, 2], x)])
    for j in J([0.3, -0.2, 0.0, 1.0]):
        assert np.all(np.isfinite(np.asarray(j)))


def test_heading_drift_is_proportional_to_speed_and_depends_on_position(uni):
    plugin, cfg, _ = uni
    f, _ = _delta(plugin, cfg)
    P = cfg.params
    centre = [P["patch_x"], P["patch_y"]]
    far = [centre[0] + 10 * P["patch_sigma"], centre[1]]
    for p in (centre, far):
        for th in (-2.0, 0.5, 7.0):  # the drift does not depend on the heading (or its branch)
            at = [np.asarray(f([*p, v, th])).ravel()[3] for v in (0.0, 0.5, 1.0, -1.0)]
            assert at[0] == 0.0  # no yaw drift at rest
            assert np.isclose(at[2], 2 * at[1]) and np.isclose(at[3], -at[2])
            assert np.isclose(at[2], drift_curvature(np.array(p), P))
    k_c, k_far = drift_curvature(np.array(centre), P), drift_curvature(np.array(far), P)
    assert np.isclose(k_c, P["kappa_0"] + P["kappa_1"]) and np.isclose(k_far, P["kappa_0"], atol=1e-12)


def test_inverse_map_is_differentiable_at_rest(uni):
    """h_1's speed entry ‖ṗ‖ is written sqrt(ṗ·ṗ + ε²): a finite derivative at ṗ = 0 (norm_2's is NaN)."""
    _, _, system = uni
    xs, _ = system.symbols()
    pd = ca.SX.sym("pd", 2)
    speed = system.h[0](xs[:1], pd)[0]
    g = ca.Function("g", [pd], [ca.gradient(speed, pd)])
    assert np.all(np.isfinite(np.asarray(g([0.0, 0.0]))))


def test_singular_set_is_v_nonpositive(uni):
    """`flatres check unicycle --box v=-1:1`: the failing points are exactly those with v ≤ 0."""
    plugin, cfg, system = uni
    box = dict(plugin.check_region(cfg), v=(-1.0, 1.0))
    rep = check_model(system, sample_region(system, box, 600))
    assert rep.n_failed > 0
    assert len(rep.singular_set) == 1 and rep.singular_set[0].startswith("v <= ")
    assert float(rep.singular_set[0].split()[2]) <= 0.0
    # at v = 0 exactly, regularity itself fails: det D_(v,θ) f̄_1 = v
    P = sample_region(system, plugin.check_region(cfg), 5, include_corners=False)
    P[:, system.coordinate_names.index("v")] = 0.0
    rep0 = check_model(system, P)
    assert rep0.regularity[0].n_singular == 5 and rep0.regularity[0].min_abs_det == 0.0


@pytest.mark.parametrize("period, heading", [(4.0, 0.0), (4.0013, 0.7)])
def test_reference_through_v0_is_refused_by_the_framework(uni, period, heading):
    """A straight line decelerating through v = 0 at t = 2 s is refused by the framework's reference
    admission (the unicycle declares v = 0 with the margin v_min = 0.1), naming the first time: v = 0.1
    at t = 1.8 s; the grid hits the stop exactly (4.0 s) or not (4.0013 s)."""
    plugin, cfg, system = uni
    ref = plugin.reference(ReferenceConfig(name="line", period=period,
                                           params={"v0": 1.0, "accel": -0.5, "heading": heading}), cfg)
    rep = check_reference(compose(system, plugin.true_residual(cfg)), ref, model="true")
    assert not rep.ok
    assert rep.first.condition == "singular-set" and abs(rep.first.t - 1.8) < 0.006
    assert "v = 0" in rep.message() and "t = 1.80" in rep.message()
    # without the margin, the stop itself is found: the heading turns by π where v passes through 0
    bare = dataclasses.replace(system, singular_sets=())
    rep0 = check_reference(compose(bare), ref)
    assert {f.condition for f in rep0.failures} & {"branch-jump", "non-finite", "regularity"}
    assert abs(rep0.first.t - 2.0) < 0.006


def test_reference_slowing_below_v_min_is_refused_and_a_moving_one_is_not(uni):
    plugin, cfg, system = uni
    fm = compose(system)
    rep = check_reference(fm, line(2.0, v0=1.0, accel=-0.475))
    assert rep.first.condition == "singular-set" and abs(rep.first.t - 0.9 / 0.475) < 0.006
    ok = plugin.reference(ReferenceConfig(name="line", period=3.0, params={"v0": 1.0, "accel": 0.3}), cfg)
    assert check_reference(fm, ok).ok


def test_default_references_stay_regular_and_inside_the_data(uni):
    """Every default reference is admitted (v stays above v_min, no branch jump once the heading is
    unwrapped, inputs inside the limits) and stays in the sampled position and speed ranges."""
    plugin, cfg, system = uni
    lo, hi = np.array(cfg.data.x0_low), np.array(cfg.data.x0_high)
    ulo, uhi = system.plant_input_bounds
    fm = compose(system, plugin.true_residual(cfg))
    for ref in plugin.references(cfg):
        rep = check_reference(fm, ref, model="true")
        assert rep.ok, rep.message()
        assert rep.singular_distance["v = 0"] > lo[2] + 0.1
        t = np.linspace(0, ref.duration, 701)
        x, u = fm.along(ref, t)
        assert np.all(x[:, :2] > lo[:2]) and np.all(x[:, :2] < hi[:2])
        assert np.all(x[:, 2] < hi[2])
        assert np.all(np.abs(np.diff(x[:, 3])) < 0.1)  # unwrapped: continuous
        assert np.all(np.abs(u) < 0.5 * np.maximum(np.abs(ulo), uhi))  # limits generous, never binding


def test_open_loop_true_residual_is_exact_and_nominal_is_not(uni):
    """Section 6.1: with the true residual the open-loop error is below 1e-8 m; the nominal map drifts."""
    plugin, cfg, system = uni
    true = plugin.true_residual(cfg)
    plant = plugin.true_plant(cfg)
    for ref in plugin.references(cfg):
        r_true = evaluate_open_loop(system, compose(system, true), true, ref, cfg.open_loop.dt, plant=plant)
        assert r_true.error < 1e-8 and r_true.saturations == 0
        r_nom = evaluate_open_loop(system, compose(system, None), true, ref, cfg.open_loop.dt, plant=plant)
        assert r_nom.error > 0.1


def test_plant_is_the_pure_feedback_model(uni):
    plugin, cfg, system = uni
    assert system.observable_depth == 3  # every x_i and u is measured
    f_pf = system.dynamics(plugin.true_residual(cfg))
    f_plant = plugin.true_plant(cfg)
    rng = np.random.default_rng(2)
    for _ in range(3):
        x, u = rng.normal(size=4), rng.normal(size=2)
        assert np.allclose(np.asarray(f_pf(x, u)), np.asarray(f_plant(x, u)), rtol=0, atol=1e-15)


def test_rk4_targets_recover_the_true_residual(uni):
    """Section 5 targets from the configured sampling protocol are Δ_2 averaged over the step: equal to
    Δ_2 at the step's midpoint to O(dt²), and to Δ_2 at its start only to O(dt)."""
    plugin, cfg, system = uni
    small = cfg.model_copy(update={"data": cfg.data.model_copy(update={"n_trajectories": 20})})
    data = sample_data(plugin, small, seed=0)
    assert np.all(data.x[:, :, 2] > 0.2)  # sampled speeds stay well away from v = 0
    z, y = residual_targets(system, data, plugin.residual_structure(cfg), "rk4")[2]
    f = plugin.true_residual(cfg).function(2)
    n = z.shape[0]
    assert np.array_equal(z, data.x[:, :-1].reshape(n, 4))  # Δ_2 reads (p, v, θ), the plant state
    mid = 0.5 * (data.x[:, :-1] + data.x[:, 1:]).reshape(n, 4)
    at_mid = np.asarray(f.map(n)(mid.T)).T[:, 2:]
    at_start = np.asarray(f.map(n)(z.T)).T[:, 2:]
    assert np.max(np.abs(y - at_mid)) < 5e-5
    assert np.max(np.abs(y - at_start)) < 1e-2
    assert np.sqrt(np.mean(at_start**2)) > 0.05  # and the residual is not negligible


def test_circle_crosses_pi_and_round_trips_with_a_periodic_learned_residual(uni):
    """The unrotated circle starts at heading π/2 and crosses π at T/4: Φ̂'s atan2 heading jumps by 2π
    there, the framework's unwrapped heading does not, and a learned Δ̂_2 that reads θ through
    (cos θ, sin θ) (periodic by construction) round-trips the whole circle within 1e-6 m."""
    plugin, cfg, system = uni
    ref = next(r for r in plugin.references(cfg) if r.name == "circle")
    structure = plugin.residual_structure(cfg)
    res = NeuralResidual(structure, 2, [8], "tanh", periodic_inputs(system, structure))
    res.module.double()
    assert res.periodic == {2: {3: 2 * np.pi}}
    fm = compose(system, res)
    dt = 0.01
    K = int(round(ref.duration / dt))
    ts = (dt * np.arange(K)[:, None] + np.array([0, dt / 2, dt])[None, :]).ravel()
    x_raw, _ = fm.state_and_input(ref.jet(ts, system.r))
    assert abs(x_raw[0, 3] - np.pi / 2) < 1e-9
    jumps = np.flatnonzero(np.abs(np.diff(x_raw[:, 3])) > np.pi)
    assert jumps.size == 1 and np.isclose(ts[jumps[0]], 0.25 * ref.duration, atol=dt)
    x, u = fm.along(ref, ts)
    assert np.max(np.abs(np.diff(x[:, 3]))) < 0.05 and x[-1, 3] - x[0, 3] > 2 * np.pi - 0.05
    X = rollout_staged(system.dynamics(res), dt, x[0], u.reshape(K, 3, -1))
    assert np.max(np.linalg.norm(X[1:, :2] - ref.jet(dt * np.arange(1, K + 1), 0), axis=1)) < 1e-6
    # a learned block that reads θ itself (no periodic features) does not round-trip: the check can fail
    raw = NeuralResidual(structure, 2, [8], "tanh")
    raw.module.double()
    raw.load_state_dict({k: v for k, v in res.state_dict().items()} | _resize(raw, res))
    fr = compose(system, raw)
    xr, ur = fr.along(ref, ts)
    Xr = rollout_staged(system.dynamics(raw), dt, xr[0], ur.reshape(K, 3, -1))
    assert np.max(np.linalg.norm(Xr[1:, :2] - ref.jet(dt * np.arange(1, K + 1), 0), axis=1)) > 1e-4


def _resize(raw, res):
    """The first layer and input normalisation of ``raw`` (inputs (x_1, x_2)) from ``res`` (inputs with
    (cos θ, sin θ)), reading θ where ``res`` reads sin θ: the same network but not periodic."""
    import torch

    sd = res.state_dict()
    W = sd["2.layers.0.weight"]
    keep = [0, 1, 2, 4]  # px, py, v, sin θ -> px, py, v, θ
    out = {"2.layers.0.weight": W[:, keep].clone(), "2.in_mean": torch.zeros(4, dtype=W.dtype),
           "2.in_std": torch.ones(4, dtype=W.dtype)}
    return out


def test_flat_controller_of_the_configuration_tracks_without_noise(uni):
    """The configured gains and observer (Section 6.2) with the true residual and no noise track the
    first two seconds of each reference to 1e-4 m (zero-order hold); the NMPC's horizon fits the reference windows."""
    plugin, cfg, system = uni
    true = plugin.true_residual(cfg)
    cl = cfg.closed_loop.model_copy(update={"meas_noise_std": [], "input_noise_std": []})
    assert len(cfg.closed_loop.meas_noise_std) == 4 and len(cfg.closed_loop.input_noise_std) == 2
    fm = compose(system, true)
    for rc in cfg.references:
        ref = plugin.reference(rc.model_copy(update={"duration": 2.0}), cfg)
        xp0, _ = system.pf_to_plant()(*fm.flat(ref.jet(0.0, system.r)[0]))
        run, _ = run_flat(system, true, true, ref, cl, np.asarray(xp0).ravel(), 0, backend="buffer",
                          plant=plugin.true_plant(cfg))
        assert run.error < 1e-4 and run.saturations == 0
