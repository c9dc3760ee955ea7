"""The manipulator plugin's joint types: prismatic, continuous and fixed joints work, in both engines alike.

adam-robotics' CasADi ``M(q)``, bias ``h(q, q̇)`` and the nominal ``f̄_2`` (ABA) / ``h_2`` (RNEA) of
Assumptions 1 and 3 equal Pinocchio's CRBA, nonLinearEffects, aba and rnea to 1e-10; the plugin builds, its
check region passes Assumptions 2 and 3, and the true plant equals nominal + true residual (Definition 1).
A URDF the plugin cannot read faithfully is refused with a UsageError that names the joint, its type and
the file.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from flatres.cli import main
from flatres.errors import UsageError
from flatres.experiments.open_loop import evaluate_open_loop
from flatres.flatmap import compose
from flatres.plugins import get_system
from flatres.regularity import check_model, sample_region


def _inertial(mass, com="0 0 0", rpy="0 0 0", ixx=0.002, iyy=0.02, izz=0.02, ixy=0.0005):
    return (f'<inertial><origin xyz="{com}" rpy="{rpy}"/><mass value="{mass}"/>'
            f'<inertia ixx="{ixx}" ixy="{ixy}" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/></inertial>')


def _link(name, *args, **kw):
    return f'<link name="{name}">{_inertial(*args, **kw)}</link>'


def _joint(name, kind, parent, child, xyz, rpy="0 0 0", axis="0 1 0", limit=""):
    axis_el = f'<axis xyz="{axis}"/>' if axis is not None else ""
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="{rpy}"/>{axis_el}{limit}</joint>')


def _robot(name, *parts):
    return f'<?xml version="1.0"?>\n<robot name="{name}">\n  ' + "\n  ".join(parts) + "\n</robot>\n"


#: shoulder (revolute about y) and a telescoping slide (prismatic) whose joint frame is rotated (rpy ≠ 0),
#: so that its axis, given in the joint frame, is not the parent's x axis; a tool link fixed after it
REVOLUTE_PRISMATIC = _robot(
    "revolute_prismatic",
    _link("base", 3.0, com="0 0 0.1"),
    _joint("shoulder", "revolute", "base", "upper", "0 0 0.5", rpy="0 0.9 0",
           limit='<limit lower="-1.5" upper="1.5" effort="60" velocity="3"/>'),
    _link("upper", 1.5, com="0.2 0 0.01", rpy="0.1 0 0.2"),
    _joint("slide", "prismatic", "upper", "carriage", "0.35 0.02 0", rpy="0.3 0.4 -0.2", axis="1 0 0",
           limit='<limit lower="-0.1" upper="0.25" effort="150" velocity="0.5"/>'),
    _link("carriage", 2.0, com="0.05 0.01 0", ixx=0.0016, iyy=0.016, izz=0.016),
    _joint("flange", "fixed", "carriage", "hand", "0.15 0 0"),
    _link("hand", 0.3, ixx=1e-4, iyy=1e-4, izz=1e-4, ixy=0.0),
)

#: two revolute joints with a fixed joint (rotated, carrying a massive link) between them
REVOLUTE_FIXED_REVOLUTE = _robot(
    "revolute_fixed_revolute",
    _link("base", 3.0),
    _joint("shoulder", "revolute", "base", "upper", "0 0 0.5", rpy="0 1.0 0",
           limit='<limit lower="-2" upper="2" effort="50" velocity="3"/>'),
    _link("upper", 1.5, com="0.2 0 0"),
    _joint("bracket", "fixed", "upper", "adapter", "0.4 0 0", rpy="0.2 0.3 0.1", axis=None),
    _link("adapter", 0.8, com="0.03 0.01 0", rpy="0 0.3 0"),
    _joint("elbow", "revolute", "adapter", "lower", "0.05 0 0", rpy="0 0.4 0",
           limit='<limit lower="-2.5" upper="2.5" effort="30" velocity="3"/>'),
    _link("lower", 2.0, com="0.15 0 0"),
)

#: a revolute shoulder and a continuous (unlimited) wrist roll; the limit element gives effort and velocity only
REVOLUTE_CONTINUOUS = _robot(
    "revolute_continuous",
    _link("base", 3.0),
    _joint("shoulder", "revolute", "base", "upper", "0 0 0.5", rpy="0 0.8 0",
           limit='<limit lower="-2" upper="2" effort="50" velocity="3"/>'),
    _link("upper", 1.5, com="0.2 0 0"),
    _joint("wrist", "continuous", "upper", "hand", "0.4 0 0", rpy="0 0.2 0", axis="1 0 0",
           limit='<limit effort="8" velocity="6"/>'),
    _link("hand", 0.9, com="0.05 0.04 0.02", ixx=0.003, iyy=0.004, izz=0.005),
)


@pytest.fixture(scope="module")
def plugin():
    return get_system("manipulator")


def write_joint_urdfs(d):
    """The three small arms of this file written as URDF files into the folder ``d``: ``{"rp", "rfr", "rc"}`` to
    their paths (revolute–prismatic, revolute–fixed–revolute, revolute–continuous)."""
    out = {}
    for name, text in (("rp", REVOLUTE_PRISMATIC), ("rfr", REVOLUTE_FIXED_REVOLUTE), ("rc", REVOLUTE_CONTINUOUS)):
        out[name] = d / f"{name}.urdf"
        out[name].write_text(text)
    return out


@pytest.fixture(scope="module")
def urdfs(tmp_path_factory):
    return write_joint_urdfs(tmp_path_factory.mktemp("joints"))


def with_urdf(plugin, urdf, **params):
    """The default configuration re-validated with another URDF, as ``flatres … --urdf PATH`` does."""
    cfg = plugin.config()
    return cfg.model_validate({**cfg.model_dump(), "params": {**cfg.params, "urdf": str(urdf), **params}})


def _close(a, b, tol=1e-10):
    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    assert a.shape == b.shape
    return float(np.max(np.abs(a - b) / (1.0 + np.abs(b)))) <= tol


def _assert_agrees_with_pinocchio(plugin, cfg, q_lo, q_hi, n=12, seed=5):
    """M = CRBA, bias = nonLinearEffects, f̄_2 = ABA, h_2 = RNEA, tool J and J̇q̇ = Pinocchio's, to 1e-10."""
    import flatres_manipulator as mp

    arm = mp.arm_of(cfg)
    system = plugin.build(cfg)
    m = arm.m
    xs, _ = system.symbols()
    f2 = ca.Function("f2", xs, [system.f_bar[1](xs)])
    h2 = ca.Function("h2", xs, [system.h[1](xs[:2], xs[2])])
    model, data = arm.model, arm.model.createData()
    fid = arm.tool_frame_id()
    rng = np.random.default_rng(seed)
    for _ in range(n):
        q = rng.uniform(q_lo, q_hi)
        v, a, tau = rng.uniform(-2, 2, m), rng.uniform(-3, 3, m), rng.uniform(-20, 20, m)
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        assert _close(arm.M(q), M)
        assert _close(arm.bias(q, v), pin.nonLinearEffects(model, data, q, v))
        assert _close(f2(q, v, tau), pin.aba(model, data, q, v, tau))
        assert _close(h2(q, v, a), pin.rnea(model, data, q, v, a))
        J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)[:3].reshape(3, m)
        pin.forwardKinematics(model, data, q, v, np.zeros(m))
        a0 = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear
        assert _close(arm.tool_jacobian(q), J) and _close(arm.tool_bias_acc(q, v), a0)
    return arm, system


def _assert_plant_is_nominal_plus_residual(plugin, cfg, system, n=10):
    """The true plant (a Callback around pin.aba) is f̄ + Δ of the CasADi model (eq. joint-dynamics-perturbed)."""
    plant = plugin.true_plant(cfg)
    f = system.plant_dynamics(plugin.true_residual(cfg))
    box = plugin.check_region(cfg)
    lo = np.array([box[c][0] for c in system.state_names])
    hi = np.array([box[c][1] for c in system.state_names])
    ulo, uhi = np.array(cfg.data.u_low), np.array(cfg.data.u_high)
    rng = np.random.default_rng(3)
    for _ in range(n):
        x, u = rng.uniform(lo, hi), rng.uniform(ulo, uhi)
        assert _close(plant(x, u), f(x, u))


# --------------------------------------------------------------------------- prismatic joints
def test_prismatic_joint_agrees_with_pinocchio(plugin, urdfs):
    cfg = with_urdf(plugin, urdfs["rp"], tool="")
    arm, system = _assert_agrees_with_pinocchio(plugin, cfg, [-1.4, -0.1], [1.4, 0.25])
    assert arm.joints == ("shoulder", "slide") and arm.urdf.kinds == ("revolute", "prismatic")
    assert arm.tool == "hand"
    # the slide's coordinate is a length, its velocity m/s, its input a force
    assert (system.units["q2"], system.units["dq2"], system.units["tau2"]) == ("m", "m/s", "N")
    assert (system.units["q1"], system.units["tau1"]) == ("rad", "N m")
    assert np.all(system.plant_input_bounds[1] == [60.0, 150.0])
    _assert_plant_is_nominal_plus_residual(plugin, cfg, system)


def test_prismatic_axis_is_read_in_the_joint_frame(plugin, tmp_path):
    """A vertical lift whose joint frame is turned by rpy = (π/2, 0, 0), so that its axis (0, 1, 0) in the joint
    frame is the world's z: the arm's inertia is its moving mass and its bias the weight of that mass
    (M = m, h = m g in kg and N), whatever q and q̇; along the parent's y axis there would be no weight."""
    import flatres_manipulator as mp

    text = _robot("lift", _link("base", 10.0),
                  _joint("lift", "prismatic", "base", "carriage", "0.1 0.2 0.3", rpy=f"{math.pi / 2} 0 0",
                         axis="0 1 0", limit='<limit lower="-0.5" upper="0.5" effort="500" velocity="1"/>'),
                  _link("carriage", 2.5, com="0.1 0 0.05"),
                  _joint("flange", "fixed", "carriage", "tool", "0 0.2 0"),
                  _link("tool", 0.5))
    path = tmp_path / "lift.urdf"
    path.write_text(text)
    cfg = with_urdf(plugin, path, tool="tool")
    arm, _ = _assert_agrees_with_pinocchio(plugin, cfg, [-0.5], [0.5])
    g = arm.gravity
    for q, v in ((-0.3, 0.0), (0.0, 0.7), (0.4, -1.2)):
        assert float(arm.M([q])) == pytest.approx(3.0, abs=1e-12)
        assert float(arm.bias([q], [v])) == pytest.approx(3.0 * g, abs=1e-10)
        assert np.allclose(np.asarray(arm.tool_jacobian([q])).ravel(), [0, 0, 1], atol=1e-12)
    # the payload's weight is carried by the lift: the true residual's holding force is −m_p g
    tau_d = mp.model.residual_torque_pin(arm, arm.model.createData(), np.array([0.1]), np.zeros(1),
                                         mp.residual_params(cfg))
    assert tau_d[0] == pytest.approx(-mp.residual_params(cfg).payload * g, abs=1e-10)


def test_prismatic_arm_checks_and_tracks(plugin, urdfs, capsys):
    """``flatres check manipulator --urdf FILE`` passes; the open loop with the true residual is exact."""
    assert main(["check", "manipulator", "--urdf", str(urdfs["rp"]), "--points", "200"]) == 0
    out = capsys.readouterr().out
    assert "m=2, r=2" in out and "all points regular and consistent" in out
    cfg = with_urdf(plugin, urdfs["rp"], tool="")
    system = plugin.build(cfg)
    true = plugin.true_residual(cfg)
    rc = cfg.references[0]
    ref = plugin.reference(rc.model_copy(update={"duration": 1.0}), cfg)
    jet = ref.jet(np.linspace(0, 1, 101), 0)
    assert jet[:, 1].min() >= -0.1 and jet[:, 1].max() <= 0.25  # the slide stays inside its limits
    r = evaluate_open_loop(system, compose(system, true), true, ref, 0.01, plant=plugin.true_plant(cfg))
    assert r.error < 1e-8


def test_panda_with_its_prismatic_finger(plugin):
    """The Franka Panda of example-robot-data with every non-mimic joint: 7 revolute and the prismatic
    finger (the mimicking finger is fixed at zero); a real URDF whose prismatic joint adam 0.5 could not read."""
    import flatres_manipulator as mp

    try:
        urdf = mp.erd_urdf("panda")
    except (ImportError, KeyError, OSError):
        pytest.skip("example-robot-data (flatres[robots]) is not installed")
    cfg = with_urdf(plugin, urdf, joints="", tool="panda_hand")
    arm = mp.arm_of(cfg)
    assert arm.m == 8 and arm.joints[-1] == "panda_finger_joint1" and arm.urdf.kinds[-1] == "prismatic"
    _assert_agrees_with_pinocchio(plugin, cfg, arm.lower, arm.upper, n=5)


def test_the_correction_leaves_revolute_arms_untouched(plugin):
    """On a revolute-only arm (the shipped one) the corrected adam model is adam's own, expression for expression."""
    from adam.casadi import KinDynComputations
    from flatres_manipulator._adam import kindyn
    from flatres_manipulator.model import SHIPPED_URDF, prepare_urdf

    prep = prepare_urdf(SHIPPED_URDF)
    g = np.array([0.0, 0.0, -9.80665, 0.0, 0.0, 0.0])
    stock = KinDynComputations(prep.xml, list(prep.joints), gravity=g)
    ours = kindyn(prep.xml, list(prep.joints), 9.80665)
    H, q, v = ca.SX.eye(4), ca.SX.sym("q", 3), ca.SX.sym("v", 3)
    x = (np.array([0.3, -0.7, 1.1]), np.array([0.5, 0.2, -0.4]))
    for kd_a, kd_b in ((stock, ours),):
        for a, b in ((kd_a.mass_matrix_fun()(H, q), kd_b.mass_matrix_fun()(H, q)),
                     (kd_a.bias_force_fun()(H, q, ca.SX.zeros(6), v), kd_b.bias_force_fun()(H, q, ca.SX.zeros(6), v))):
            assert str(a) == str(b)  # the same expression graph
            fa, fb = ca.Function("a", [q, v], [a]), ca.Function("b", [q, v], [b])
            assert np.array_equal(np.asarray(fa(*x)), np.asarray(fb(*x)))


# --------------------------------------------------------------------------- continuous joints
def test_continuous_joint_agrees_and_its_box_is_one_turn(plugin, urdfs):
    import flatres_manipulator as mp
    from flatres_manipulator.model import CONTINUOUS_LIMIT, CONTINUOUS_RANGE

    cfg = with_urdf(plugin, urdfs["rc"], tool="")
    # the wrist has no limits: agree well beyond one turn too
    arm, system = _assert_agrees_with_pinocchio(plugin, cfg, [-2, -8.0], [2, 8.0])
    assert arm.urdf.continuous == (False, True) and arm.urdf.kinds == ("revolute", "revolute")
    assert arm.model.upperPositionLimit[1] == CONTINUOUS_LIMIT  # never binds in Pinocchio
    assert (arm.lower[1], arm.upper[1]) == CONTINUOUS_RANGE == (-math.pi, math.pi)
    assert np.all(system.plant_input_bounds[1] == [50.0, 8.0])  # the continuous joint's effort is kept
    R = mp.joint_ranges(cfg)
    assert np.allclose(R.center, 0) and np.allclose(R.half, 0.6)  # q_halfwidth binds both joints
    assert R.dq[1] == pytest.approx(0.7)
    # a wide request: each joint's box stays inside its range (the continuous one: 90 % of one turn)
    wide = mp.joint_ranges({**cfg.params, "q_halfwidth": 50.0})
    assert wide.half[0] == pytest.approx(0.9 * 2.0) and wide.half[1] == pytest.approx(0.9 * math.pi)
    box = plugin.check_region(with_urdf(plugin, urdfs["rc"], q_halfwidth=50.0))
    assert box["q2"] == pytest.approx((-0.9 * math.pi, 0.9 * math.pi))
    assert all(abs(v) <= math.pi for name in ("q1", "q2") for v in box[name])
    rep = check_model(system, sample_region(system, plugin.check_region(cfg), 200))
    assert rep.ok
    _assert_plant_is_nominal_plus_residual(plugin, cfg, system)


# --------------------------------------------------------------------------- fixed joints
def test_fixed_joint_between_revolute_joints(plugin, urdfs, capsys):
    cfg = with_urdf(plugin, urdfs["rfr"], tool="")
    arm, system = _assert_agrees_with_pinocchio(plugin, cfg, [-2, -2.5], [2, 2.5])
    assert arm.joints == ("shoulder", "elbow") and "bracket" not in arm.joints
    assert arm.tool == "lower"
    # the adapter's 0.8 kg, behind the fixed joint, is part of the model: without it M differs
    import flatres_manipulator as mp

    light = urdfs["rfr"].with_name("rfr_light.urdf")
    light.write_text(REVOLUTE_FIXED_REVOLUTE.replace('<mass value="0.8"/>', '<mass value="0.0001"/>'))
    q = np.array([0.3, -0.4])
    assert not np.allclose(np.asarray(mp.model.load_arm(light).M(q)), np.asarray(arm.M(q)), atol=1e-3)
    _assert_plant_is_nominal_plus_residual(plugin, cfg, system)
    assert main(["check", "manipulator", "--urdf", str(urdfs["rfr"]), "--points", "200"]) == 0
    assert "all points regular and consistent" in capsys.readouterr().out


# --------------------------------------------------------------------------- the URDF's defaults
@pytest.mark.parametrize("case", ["no axis", "no origin", "non-unit axes", "unselected prismatic", "inertial origin"])
def test_urdf_defaults_are_read_alike(plugin, tmp_path, case):
    """Where the URDF format has defaults (no <axis>: (1, 0, 0); no <origin>: identity; a unit axis), both
    engines read them alike; an unselected prismatic joint is fixed at zero."""
    text = REVOLUTE_PRISMATIC
    joints = ""
    if case == "no axis":
        text = text.replace('<axis xyz="1 0 0"/>', "").replace('<axis xyz="0 1 0"/>', "")
    elif case == "no origin":
        text = text.replace('<origin xyz="0.35 0.02 0" rpy="0.3 0.4 -0.2"/>', "")
    elif case == "non-unit axes":
        text = text.replace('<axis xyz="0 1 0"/>', '<axis xyz="0 2.5 0"/>').replace(
            '<axis xyz="1 0 0"/>', '<axis xyz="1 1 0.5"/>')
    elif case == "unselected prismatic":
        joints = "shoulder"
    elif case == "inertial origin":
        text = text.replace('<origin xyz="0.05 0.01 0" rpy="0 0 0"/>', "")
    assert text != REVOLUTE_PRISMATIC or joints
    path = tmp_path / "case.urdf"
    path.write_text(text)
    cfg = with_urdf(plugin, path, tool="hand", joints=joints)
    lo, hi = ([-1.4], [1.4]) if joints else ([-1.4, -0.1], [1.4, 0.25])
    arm, _ = _assert_agrees_with_pinocchio(plugin, cfg, lo, hi, n=5)
    assert arm.m == len(lo)


# --------------------------------------------------------------------------- clear refusals
_BAD = {
    "spherical": ("hinge_type", lambda t: t.replace('name="slide" type="prismatic"', 'name="slide" type="spherical"'),
                  ["'slide'", "'spherical'", "not a URDF joint type", "revolute, continuous or prismatic"]),
    "floating": ("floating", lambda t: t.replace('name="shoulder" type="revolute"', 'name="shoulder" type="floating"'),
                 ["'shoulder'", "floating", "fixed-base arm"]),
    "planar": ("planar", lambda t: t.replace('name="slide" type="prismatic"', 'name="slide" type="planar"'),
               ["'slide'", "planar", "fixed-base arm"]),
    "zero axis": ("zero_axis", lambda t: t.replace('<axis xyz="1 0 0"/>', '<axis xyz="0 0 0"/>'),
                  ["'slide' (prismatic)", "zero"]),
    "no limit": ("no_limit", lambda t: t.replace('<limit lower="-0.1" upper="0.25" effort="150" velocity="0.5"/>', ""),
                 ["'slide' (prismatic)", "no <limit>", "continuous"]),
    "no effort": ("no_effort", lambda t: t.replace('effort="60" ', ""), ["'shoulder' (revolute)", "effort"]),
    "empty range": ("empty_range", lambda t: t.replace('lower="-0.1" upper="0.25"', 'lower="0.3" upper="0.25"'),
                    ["'slide' (prismatic)", "[0.3, 0.25]", "lower < upper"]),
    "bad number": ("bad_number", lambda t: t.replace('<axis xyz="1 0 0"/>', '<axis xyz="1 zero 0"/>'),
                   ["'slide' (prismatic)", "'1 zero 0'", "3 finite numbers"]),
    "no mass": ("no_mass", lambda t: t.replace('<mass value="2.0"/>', ""), ["link 'carriage'", "no <mass"]),
    "fixed selected": ("fixed_selected", None, ["'flange'", "fixed", "cannot be actuated"]),
}


@pytest.mark.parametrize("case", sorted(_BAD))
def test_unsupported_urdfs_are_refused_by_name(tmp_path, case, capsys):
    from flatres_manipulator.model import load_arm

    stem, edit, needles = _BAD[case]
    text = edit(REVOLUTE_PRISMATIC) if edit else REVOLUTE_PRISMATIC
    assert edit is None or text != REVOLUTE_PRISMATIC
    path = tmp_path / f"{stem}.urdf"
    path.write_text(text)
    joints = "shoulder,flange" if case == "fixed selected" else ""
    with pytest.raises(UsageError) as err:
        load_arm(path, joints=joints)
    msg = str(err.value)
    assert path.name in msg, msg
    for needle in needles:
        assert needle in msg, (needle, msg)
    if not joints:  # the command line says the same and exits 2 (usage), without a traceback
        assert main(["check", "manipulator", "--urdf", str(path), "--points", "20"]) == 2
        errout = capsys.readouterr().err
        assert needles[0] in errout and "Traceback" not in errout


def test_a_failure_inside_adam_names_the_file(tmp_path, monkeypatch, urdfs):
    """An error raised inside adam-robotics or CasADi becomes a UsageError naming the file and its joints."""
    import flatres_manipulator._adam as ad
    from flatres_manipulator.model import load_arm

    def broken(*args, **kwargs):
        raise RuntimeError(".../casadi/core/sparsity.cpp:435: Assertion \"x.size2()==y.size1()\" failed:\nmore")

    monkeypatch.setattr(ad, "kindyn", broken)
    path = tmp_path / "copy.urdf"
    path.write_text(REVOLUTE_PRISMATIC)
    with pytest.raises(UsageError, match=r"adam-robotics cannot build .*copy\.urdf.*slide \(prismatic\).*"
                                         r"RuntimeError: .*Assertion"):
        load_arm(path)


def test_the_cross_check_catches_a_wrong_model(urdfs):
    """cross_check holds adam's model against Pinocchio's; a model that is off by 1 % is refused by quantity."""
    from dataclasses import replace

    from flatres_manipulator.model import cross_check, load_arm

    arm = load_arm(urdfs["rp"])
    assert cross_check(arm) < 1e-12
    q = ca.SX.sym("q", 2)
    wrong = replace(arm, M=ca.Function("M", [q], [1.01 * arm.M(q)]))
    with pytest.raises(UsageError, match=r"disagree on M\(q\) \(CRBA\) of .*rp\.urdf.*slide \(prismatic\)"):
        cross_check(wrong)
