"""The manipulator plugin: adam-robotics' CasADi model = Pinocchio's (nominal f̄_2, h_2), the URDF drives the model,
and the true residual is physical and lower-triangular (Definition 1)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from flatres.cli import main
from flatres.experiments.open_loop import evaluate_open_loop
from flatres.flatmap import compose
from flatres.plugins import get_system
from flatres.regularity import check_model, sample_region

#: a 2-link arm in a vertical plane, written by the test (the shipped default has 3 links); its elbow is a
#: ``continuous`` joint (no limits), its home pose hangs below the shoulder so the open loop is stable
TWO_LINK = """<?xml version="1.0"?>
<robot name="two_link_test_arm">
  <link name="base"><inertial><origin xyz="0 0 0"/><mass value="3"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <joint name="shoulder" type="revolute"><parent link="base"/><child link="upper"/>
    <origin xyz="0 0 0.5" rpy="0 1.0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.5" upper="2.5" effort="50" velocity="4"/></joint>
  <link name="upper"><inertial><origin xyz="0.2 0 0"/><mass value="1.5"/>
    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.021" iyz="0" izz="0.021"/></inertial></link>
  <joint name="elbow" type="continuous"><parent link="upper"/><child link="lower"/>
    <origin xyz="0.4 0 0" rpy="0 0.4 0"/><axis xyz="0 1 0"/></joint>
  <link name="lower"><inertial><origin xyz="0.15 0 0"/><mass value="2.0"/>
    <inertia ixx="0.0016" ixy="0" ixz="0" iyy="0.016" iyz="0" izz="0.016"/></inertial></link>
  <joint name="flange" type="fixed"><parent link="lower"/><child link="hand"/><origin xyz="0.3 0 0"/></joint>
  <link name="hand"><inertial><origin xyz="0 0 0"/><mass value="0.2"/>
    <inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial></link>
</robot>
"""


@pytest.fixture(scope="module")
def plugin():
    return get_system("manipulator")


@pytest.fixture(scope="module")
def two_link(tmp_path_factory):
    path = tmp_path_factory.mktemp("urdf") / "two_link.urdf"
    path.write_text(TWO_LINK)
    return path


def with_urdf(plugin, urdf, **params):
    """The default configuration re-validated with another URDF, as ``flatres … --urdf PATH`` does."""
    cfg = plugin.config()
    return cfg.model_validate({**cfg.model_dump(), "params": {**cfg.params, "urdf": str(urdf), **params}})


def _robots(plugin, two_link):
    """Every robot the plugin loads: the shipped arm, the test's 2-link arm, UR5 and the Panda's arm (extra)."""
    out = [("shipped arm3", plugin.config()), ("test 2-link", with_urdf(plugin, two_link, tool=""))]
    cfgs = plugin.configs()
    for name in ("ur5", "panda"):
        if name in cfgs:
            out.append((name, cfgs[name]))
    return out


def _pin_matrices(model, data, q, v, a, tau):
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    return (M, pin.nonLinearEffects(model, data, q, v), pin.aba(model, data, q, v, tau),
            pin.rnea(model, data, q, v, a))


def _close(a, b, tol=1e-10):
    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    return np.max(np.abs(a - b) / (1.0 + np.abs(b))) <= tol


@pytest.mark.parametrize("robot", ["shipped arm3", "test 2-link", "ur5", "panda"])
def test_adam_model_equals_pinocchio(plugin, two_link, robot):
    """M = CRBA, bias = nonLinearEffects, f̄_2 = ABA, h_2 = RNEA to 1e-10 on random states (both engines)."""
    robots = dict(_robots(plugin, two_link))
    if robot not in robots:
        pytest.skip(f"{robot}: example-robot-data (flatres[robots]) is not installed")
    import flatres_manipulator as mp

    cfg = robots[robot]
    arm = mp.arm_of(cfg)
    system = plugin.build(cfg)
    m = arm.m
    assert system.m == m == arm.model.nv
    xs, _ = system.symbols()
    f2 = ca.Function("f2", xs, [system.f_bar[1](xs)])
    h2 = ca.Function("h2", xs, [system.h[1](xs[:2], xs[2])])
    model = arm.model
    data = model.createData()
    assert np.allclose(model.gravity.linear, [0, 0, -9.80665])
    rng = np.random.default_rng(7)
    lo, hi = np.maximum(arm.lower, -np.pi), np.minimum(arm.upper, np.pi)
    for _ in range(10):
        q = rng.uniform(lo, hi)
        v, a, tau = rng.uniform(-2, 2, m), rng.uniform(-3, 3, m), rng.uniform(-10, 10, m)
        M, h, ddq, rnea = _pin_matrices(model, data, q, v, a, tau)
        assert _close(arm.M(q), M)
        assert _close(arm.bias(q, v), h)
        assert _close(f2(q, v, tau), ddq)
        assert _close(h2(q, v, a), rnea)
        # the tool's Jacobian and bias acceleration, used by the true residual
        fid = arm.tool_frame_id()
        J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)[:3]
        pin.forwardKinematics(model, data, q, v, np.zeros(m))
        a0 = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear
        assert _close(arm.tool_jacobian(q), J) and _close(arm.tool_bias_acc(q, v), a0)


@pytest.mark.parametrize("robot", ["shipped arm3", "test 2-link"])
def test_pinocchio_plant_equals_nominal_plus_true_residual(plugin, two_link, robot):
    """The true plant (a Callback around pin.aba) is f̄ + Δ of the CasADi model (eq. joint-dynamics-perturbed)."""
    cfg = dict(_robots(plugin, two_link))[robot]
    system = plugin.build(cfg)
    plant = plugin.true_plant(cfg)
    f = system.plant_dynamics(plugin.true_residual(cfg))
    rng = np.random.default_rng(3)
    for _ in range(10):
        x = rng.uniform(-1, 1, 2 * system.m)
        u = rng.uniform(-5, 5, system.m)
        assert _close(plant(x, u), f(x, u))
    assert plugin.true_plant(cfg) is plant  # cached: a Callback must outlive the Functions that call it


def test_the_urdf_drives_the_model_end_to_end(plugin, two_link):
    """A 2-link URDF: m = 2 everywhere (names, boxes, noise, references), regular and consistent on its
    check region, and the open loop with the true residual within 1e-8 rad."""
    cfg = with_urdf(plugin, two_link, tool="")
    system = plugin.build(cfg)
    assert (system.m, system.r) == (2, 2)
    assert system.coordinate_names == ["q1", "q2", "dq1", "dq2", "tau1", "tau2"]
    assert "shoulder" in system.description and "elbow" in system.description
    assert len(cfg.data.x0_low) == 4 and len(cfg.data.u_high) == 2
    assert len(cfg.closed_loop.meas_noise_std) == 4 and len(cfg.closed_loop.input_noise_std) == 2
    lo, hi = system.plant_input_bounds
    assert np.all(hi == [50.0, 1000.0]) and np.all(lo == -hi)  # URDF effort; default where it has none
    rep = check_model(system, sample_region(system, plugin.check_region(cfg), 300))
    assert rep.ok and max(c.max_error for c in rep.consistency) < 1e-8
    assert rep.regularity[1].min_abs_det > 0
    true = plugin.true_residual(cfg)
    plant = plugin.true_plant(cfg)
    for rc in cfg.references:
        ref = plugin.reference(rc.model_copy(update={"duration": 2.0}), cfg)
        assert ref.m == 2
        r = evaluate_open_loop(system, compose(system, true), true, ref, 0.01, plant=plant)
        assert r.error < 1e-8
        assert evaluate_open_loop(system, compose(system, None), true, ref, 0.01, plant=plant).error > 1e-3


def test_cli_check_with_another_urdf(two_link, capsys):
    assert main(["check", "manipulator", "--urdf", str(two_link), "--points", "200"]) == 0
    out = capsys.readouterr().out
    assert "m=2, r=2" in out and "all points regular and consistent" in out
    assert main(["check", "manipulator", "--urdf", "/nonexistent.urdf"]) == 2


def test_default_references_stay_inside_the_data(plugin):
    """Every default reference's (q, q̇) lies in the data's initial-state box and its torques (true model),
    relative to the holding torque the data are sampled around, in the data's torque box: the learned residual
    is evaluated where it was trained."""
    from flatres.simulate import holding_input

    cfg = plugin.config()
    system = plugin.build(cfg)
    fm = compose(system, plugin.true_residual(cfg))
    d = cfg.data
    assert d.inputs == "hold"
    hold = holding_input(system)
    for ref in plugin.references(cfg):
        x, u = fm.state_and_input(ref.jet(np.linspace(0, ref.duration, 401), system.r))
        assert np.all(x >= np.array(d.x0_low)) and np.all(x <= np.array(d.x0_high)), ref.name
        du = u - np.asarray(hold.map(x.shape[0])(x.T)).T
        assert np.all(du >= np.array(d.u_low)) and np.all(du <= np.array(d.u_high)), ref.name
        box = plugin.check_region(cfg)
        for j, name in enumerate(system.state_names):
            assert box[name][0] <= x[:, j].min() and x[:, j].max() <= box[name][1]


def _with_point_mass(model, frame_id, mass):
    """Pinocchio's model with a point mass added at the origin of a frame (the payload as a rigid body)."""
    mod = model.copy()
    fr = mod.frames[frame_id]
    point = pin.Inertia(mass, fr.placement.translation, np.zeros((3, 3)))
    mod.inertias[fr.parentJoint] = mod.inertias[fr.parentJoint] + point
    return mod


def test_true_residual_is_physical(plugin):
    """Friction dissipates (q̇ᵀ τ_friction < 0, each joint's opposes its motion); the payload term is the
    gravity and velocity-product force of a point mass at the tool: −(h_with payload − h) in Pinocchio."""
    import flatres_manipulator as mp
    from flatres_manipulator.model import residual_torque_pin

    cfg = plugin.config()
    arm = mp.arm_of(cfg)
    rp = mp.residual_params(cfg)
    assert min(rp.viscous) > 0 and min(rp.coulomb) > 0 and rp.payload > 0
    data = arm.model.createData()
    friction_only = rp.__class__(rp.viscous, rp.coulomb, rp.eps, 0.0)
    payload_only = rp.__class__(0.0, 0.0, rp.eps, rp.payload)
    heavy = _with_point_mass(arm.model, arm.tool_frame_id(), rp.payload)
    heavy_data = heavy.createData()
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(-0.8, 0.8, arm.m)
        v = rng.uniform(-1.5, 1.5, arm.m)
        tf = residual_torque_pin(arm, data, q, v, friction_only)
        assert np.all(tf * v < 0) and float(v @ tf) < 0
        assert np.allclose(residual_torque_pin(arm, data, q, np.zeros(arm.m), friction_only), 0.0)
        tp = residual_torque_pin(arm, data, q, v, payload_only)
        dh = pin.nonLinearEffects(heavy, heavy_data, q, v) - pin.nonLinearEffects(arm.model, data, q, v)
        assert np.allclose(tp, -dh, atol=1e-10)
        # and the holding torque grows by the payload's weight (it pulls the arm down)
        dg = pin.computeGeneralizedGravity(heavy, heavy_data, q) - pin.computeGeneralizedGravity(arm.model, data, q)
        assert np.allclose(residual_torque_pin(arm, data, q, np.zeros(arm.m), payload_only), -dg, atol=1e-10)


def test_true_residual_is_lower_triangular_and_smooth(plugin):
    """Δ_1 = 0 and Δ_2 reads (q, q̇) only (Definition 1); its derivatives exist at rest (the composer needs C^r)."""
    cfg = plugin.config()
    true = plugin.true_residual(cfg)
    assert true.structure.blocks == {2: (1, 2)}
    system = plugin.build(cfg)
    x = ca.SX.sym("x", system.n)
    d = true.function(system.r)(x)
    J = ca.Function("J", [x], [ca.jacobian(d, x), ca.jacobian(ca.jacobian(d, x)[:, 0], x)])
    j1, j2 = (np.asarray(a) for a in J(np.zeros(system.n)))
    assert np.all(np.isfinite(j1)) and np.all(np.isfinite(j2))
    assert np.all(j1[: system.m] == 0)  # Δ_1 = 0


def test_urdf_preparation(tmp_path):
    from flatres_manipulator.model import CONTINUOUS_LIMIT, CONTINUOUS_RANGE, load_arm, prepare_urdf

    p = tmp_path / "a.urdf"
    p.write_text(TWO_LINK)
    prep = prepare_urdf(p)
    assert prep.joints == ("shoulder", "elbow") and prep.kinds == ("revolute", "revolute")
    arm = load_arm(p)
    assert prep.continuous == (False, True)
    # the continuous elbow: never bound in Pinocchio, one turn for the boxes
    assert arm.model.upperPositionLimit[1] == CONTINUOUS_LIMIT and (arm.lower[1], arm.upper[1]) == CONTINUOUS_RANGE
    assert arm.tool == "hand"  # the link farthest from the last joint
    one = load_arm(p, joints="shoulder")  # the elbow fixed at zero
    assert one.m == 1
    with pytest.raises(ValueError, match="not in"):
        prepare_urdf(p, "wrist")
    bad = tmp_path / "b.urdf"
    bad.write_text(TWO_LINK.replace('type="revolute"', 'type="floating"'))
    with pytest.raises(ValueError, match="floating"):
        prepare_urdf(bad)
    with pytest.raises(FileNotFoundError):
        prepare_urdf(tmp_path / "missing.urdf")
