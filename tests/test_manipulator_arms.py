"""Any arm from a URDF: defaults derived from the robot, stiffness-aware integration, model acceptance, the
open-loop horizon of an unstable plant and a Gauss-Newton NMPC — on the planar 4-link arm the test writes,
end to end at small sizes, and on UR5 and Panda when the optional extra ``flatres[robots]`` is installed."""

from __future__ import annotations

import json
import math

import casadi as ca
import numpy as np
import pytest

from flatres.acceptance import assess, held_out_data
from flatres.cli import main
from flatres.config import with_overrides
from flatres.control.nmpc import NMPC
from flatres.errors import AdmissionError
from flatres.experiments.open_loop import evaluate_open_loop, growth_horizon, open_loop_protocol
from flatres.flatmap import compose
from flatres.integration import (
    RK4_REAL_BOUND,
    auto_substeps,
    choose_substeps,
    reference_substeps,
    rk4_amplification,
    rk4_stable_step,
)
from flatres.plugins import get_system

#: the issue's light planar arm: lengths 0.4/0.35/0.3/0.25 m, masses 2/1.5/1/0.5 kg, efforts 80/40/15/5 N m, 3 rad/s
LENGTHS, MASSES, EFFORTS, VELOCITY = (0.4, 0.35, 0.3, 0.25), (2.0, 1.5, 1.0, 0.5), (80.0, 40.0, 15.0, 5.0), 3.0
#: the shipped 3-link arm's friction, which the 4-link arm inherited before its defaults were derived from it
SHIPPED_FRICTION = {"friction_viscous": 0.3, "friction_coulomb": 0.5, "coulomb_eps": 0.2}


@pytest.fixture(scope="module")
def plugin():
    return get_system("manipulator")


@pytest.fixture(scope="module")
def four_link(tmp_path_factory):
    """The 4-link URDF, written by the test from the issue's numbers."""
    from flatres_manipulator.planar import planar_arm_urdf

    path = tmp_path_factory.mktemp("urdf") / "four_link.urdf"
    path.write_text(planar_arm_urdf(LENGTHS, MASSES, EFFORTS, VELOCITY, name="planar_4link"))
    return path


def with_urdf(plugin, urdf, name="default", **params):
    """A configuration re-validated with another URDF, as ``flatres … --urdf PATH`` does."""
    cfg = plugin.config(name)
    return cfg.model_validate({**cfg.model_dump(), "params": {**cfg.params, "urdf": str(urdf), **params}})


def small(cfg, **sets):
    """``cfg`` with dotted overrides (as ``--set``)."""
    return with_overrides(cfg, sets)


def _numbers(text: str) -> list[float]:
    return [float(v) for v in text.split(",")]


# --------------------------------------------------------------------------- derived defaults
def test_the_four_link_urdf_has_the_issue_numbers(plugin, four_link):
    import flatres_manipulator as mp
    import pinocchio as pin

    arm = mp.arm_of(with_urdf(plugin, four_link))
    assert arm.m == 4 and np.allclose(arm.effort_limit, EFFORTS) and np.allclose(arm.velocity_limit, VELOCITY)
    masses = [arm.model.inertias[j].mass for j in range(1, 5)]
    assert np.allclose(masses, MASSES)
    data = arm.model.createData()
    pin.framesForwardKinematics(arm.model, data, np.zeros(4))
    tip = data.oMf[arm.model.getFrameId("tool")].translation - data.oMi[1].translation
    assert np.isclose(tip[0], sum(LENGTHS))  # links along x in the zero pose, total length 1.3 m


def test_defaults_are_derived_from_the_robot_and_shown(plugin, four_link):
    """Friction from each joint's effort and velocity limits (the URDF declares none), ε from the velocity limit,
    torque excitation around gravity compensation sized by each link's inertia; written into the resolved
    configuration's parameters."""
    cfg = with_urdf(plugin, four_link)
    P = cfg.params
    assert P["friction_coulomb"] == "auto"
    assert np.allclose(_numbers(P["derived_friction_coulomb"]), 0.01 * np.array(EFFORTS))
    assert np.allclose(_numbers(P["derived_friction_viscous"]), 0.01 * np.array(EFFORTS) / VELOCITY)
    assert np.allclose(_numbers(P["derived_coulomb_eps"]), VELOCITY / 15)
    assert cfg.data.inputs == "hold" and np.allclose(cfg.data.u_low, -np.array(cfg.data.u_high))
    du = np.array(cfg.data.u_high)
    assert np.all(np.diff(du) < 0)  # heavier proximal links get larger torque excitations
    assert np.allclose(_numbers(P["derived_u_high"]), du)
    # the shipped arm keeps its numbers: its URDF declares <dynamics damping="0.3" friction="0.5">
    shipped = plugin.config()
    assert np.allclose(_numbers(shipped.params["derived_friction_coulomb"]), 0.5)
    assert np.allclose(_numbers(shipped.params["derived_friction_viscous"]), 0.3)
    assert np.allclose(_numbers(shipped.params["derived_coulomb_eps"]), 0.2)
    # controllers in time units: the discrete poles follow the control period
    assert np.allclose(cfg.closed_loop.controller_poles, [0.15, 0.2])
    assert cfg.closed_loop.nmpc.horizon == 20 and cfg.closed_loop.nmpc.hessian == "gauss-newton"
    import flatres_manipulator as mp

    hold = mp.joint_ranges(cfg).hold_max  # the NMPC's input weight follows the robot's holding torque
    assert 20 < hold < 40 and cfg.closed_loop.nmpc.R == pytest.approx((0.02 / hold) ** 2)
    assert plugin.config().closed_loop.nmpc.R == pytest.approx(1e-6, rel=0.05)  # the shipped arm's, as tuned
    faster = small(cfg, **{"closed_loop.dt": 0.005, "closed_loop.nmpc.dt": 0.005})
    rates = _numbers(cfg.params["controller_rates"])
    assert np.allclose(faster.closed_loop.controller_poles, np.exp(-np.array(rates) * 0.005))
    assert faster.closed_loop.nmpc.horizon == 40  # 0.2 s at 5 ms


def test_a_parameter_the_user_sets_overrides_the_derived_default(plugin, four_link, two_link_urdf):
    cfg = with_urdf(plugin, four_link, friction_coulomb="0.5, 0.4, 0.3, 0.2", coulomb_eps=0.3)
    assert _numbers(cfg.params["derived_friction_coulomb"]) == [0.5, 0.4, 0.3, 0.2]
    assert np.allclose(_numbers(cfg.params["derived_coulomb_eps"]), 0.3)
    import flatres_manipulator as mp

    rp = mp.residual_params(cfg)
    assert rp.coulomb == (0.5, 0.4, 0.3, 0.2) and rp.eps == (0.3,) * 4
    with pytest.raises(ValueError, match="lists 3 values; the arm has 4 joints"):
        with_urdf(plugin, four_link, friction_coulomb="1, 2, 3")
    # a generated field the user sets is kept, also when the robot changes afterwards
    user = small(cfg, **{"closed_loop.nmpc.horizon": 7, "data.u_high": [1.0, 1.0, 1.0, 1.0]})
    assert user.closed_loop.nmpc.horizon == 7 and user.params["derived_nmpc_horizon"] == "set"
    again = user.model_validate({**user.model_dump(), "params": {**user.params, "coulomb_eps": 0.25}})
    assert again.closed_loop.nmpc.horizon == 7 and again.data.u_high == [1.0] * 4
    quiet = small(cfg, **{"closed_loop.meas_noise_std": [], "closed_loop.input_noise_std": []})
    assert quiet.closed_loop.meas_noise_std == [] and quiet.closed_loop.input_noise_std == []  # no noise, kept
    # untouched generated fields follow a new URDF (m = 2 there)
    other = with_urdf(plugin, two_link_urdf, tool="")
    assert len(other.data.x0_low) == 4 and len(other.closed_loop.input_noise_std) == 2


@pytest.fixture(scope="module")
def two_link_urdf(tmp_path_factory):
    from flatres_manipulator.planar import planar_arm_urdf

    path = tmp_path_factory.mktemp("urdf2") / "two_link.urdf"
    path.write_text(planar_arm_urdf((0.4, 0.3), (1.5, 1.0), (50.0, 20.0), 3.0))
    return path


# --------------------------------------------------------------------------- stiffness-aware integration
def test_rk4_stability_region():
    assert np.isclose(rk4_stable_step(-1.0), RK4_REAL_BOUND, rtol=1e-9)
    assert float(rk4_amplification(-RK4_REAL_BOUND)) == pytest.approx(1.0, abs=1e-9)
    assert rk4_stable_step(2.0) == math.inf  # a growing mode is the plant's own
    h = rk4_stable_step(-1 + 3j)
    assert float(rk4_amplification(h * (-1 + 3j))) == pytest.approx(1.0, abs=1e-6)
    assert auto_substeps(1000.0, 0.01) == 10 and auto_substeps(50.0, 0.01) == 1


def test_a_stiff_linear_plant_gets_substeps_and_a_fixed_unstable_step_is_refused():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("f", [x, u], [ca.vertcat(x[1], -1000.0 * x[1] + u)])  # a 1/1000 s velocity mode
    X, U = np.zeros((3, 2)), np.zeros((3, 1))
    assert choose_substeps(f, 0.01, X, U, "auto", what="test") == 10
    with pytest.raises(AdmissionError, match=r"unstable for the true plant: its local eigenvalue λ = -1000.*"
                                             r"stable for steps up to 0.00279"):
        choose_substeps(f, 0.01, X, U, 1, what="test")
    warned = []
    assert choose_substeps(f, 0.01, X, U, 4, what="test", warn=warned.append) == 4  # h λ = −2.5: stable
    assert len(warned) == 1 and "inaccurate" in warned[0]


def test_the_stiff_four_link_plant_is_refused_at_a_fixed_step_and_integrated_with_auto_substeps(plugin, four_link):
    """The issue's case: the shipped arm's friction on the 4-link arm makes the true plant too stiff for RK4 at
    10 ms (the true residual's open loop was off by 0.16 rad within 1 s, silently)."""
    cfg = small(with_urdf(plugin, four_link, **SHIPPED_FRICTION), **{"references.0.duration": 1.0,
                                                                     "references.1.duration": 1.0})
    fixed = small(cfg, **{"open_loop.plant_substeps": 1})
    with pytest.raises(AdmissionError, match="RK4 at the fixed step 0.01 s .* is unstable for the true plant"):
        open_loop_protocol(plugin, fixed)
    S = open_loop_protocol(plugin, cfg).substeps
    assert S >= 9
    system, true, plant = plugin.build(cfg), plugin.true_residual(cfg), plugin.true_plant(cfg)
    ref = plugin.references(cfg)[0]
    fm = compose(system, true)
    assert evaluate_open_loop(system, fm, true, ref, 0.01, plant=plant, substeps=1).error > 1e-2
    assert evaluate_open_loop(system, fm, true, ref, 0.01, plant=plant, substeps=S).error < 1e-6
    # the derived defaults avoid the stiffness: a smooth plant that one or two sub-steps resolve
    derived = with_urdf(plugin, four_link)
    assert reference_substeps(plugin, derived, 0.01, "auto", what="test") <= 2


def test_non_stiff_systems_keep_one_substep():
    """quad2d and the unicycle: the automatic choice is the plain RK4 step, so their results do not change."""
    for name in ("quad2d", "unicycle"):
        p = get_system(name)
        cfg = p.config()
        assert cfg.open_loop.plant_substeps == "auto" and cfg.open_loop.horizon == "reference"
        assert open_loop_protocol(p, cfg).substeps == 1
        cl = cfg.closed_loop
        assert reference_substeps(p, cfg, cl.dt, cl.plant_substeps, what=name) == 1


# --------------------------------------------------------------------------- open loop on an unstable plant
def test_growth_horizon(plugin, four_link):
    """The shipped arm works below its shoulder (stable): the whole duration.  The planar arm holds its links
    out against gravity (unstable): the horizon where the plant doubles a deviation is far shorter."""
    for cfg, stable in ((plugin.config(), True), (with_urdf(plugin, four_link), False)):
        cfg = small(cfg, **{"references.0.duration": 3.0})
        system, plant = plugin.build(cfg), plugin.true_plant(cfg)
        fm = compose(system, plugin.true_residual(cfg))
        scale = (np.array(cfg.data.x0_high) - np.array(cfg.data.x0_low)) / 2
        ref = plugin.references(cfg)[0]
        g = growth_horizon(system, fm, ref, 0.01, plant, scale, cfg.open_loop.growth_limit)
        assert g.gain[0] == pytest.approx(1.0, abs=0.05)
        if stable:
            assert g.horizon == ref.duration and g.gain.max() < 2
        else:
            assert 0.3 < g.horizon < 3 and g.gain[int(round(g.horizon / 0.01)) - 1] >= 2


# --------------------------------------------------------------------------- model acceptance
def test_acceptance_measures_held_out_one_step_error(plugin, four_link):
    cfg = small(with_urdf(plugin, four_link), **{"data.n_trajectories": 30})
    system, true = plugin.build(cfg), plugin.true_residual(cfg)
    data = held_out_data(plugin, cfg, 0)
    assert data.u.shape[0] == 20  # at least 20 held-out trajectories
    assert assess(system, data, true, seed=0).ratio < 1e-3  # the true residual: exact up to RK4's error
    from flatres.residual import AnalyticResidual

    wrong = AnalyticResidual(true.structure, system.m, {2: lambda q, dq: -true.block(2, [q, dq])}, name="wrong")
    a = assess(system, data, wrong, seed=0)
    assert not a.accepted and a.ratio == pytest.approx(2.0, rel=0.05) and "failed fit" in a.message


def test_a_failed_fit_is_flagged_in_json_and_table(plugin, tmp_path, monkeypatch):
    """One epoch on tiny data (20 trajectories, one Adam step) is not better than nominal on held-out data."""
    import os

    from flatres.experiments.reproduce import run_open_loop

    monkeypatch.setattr(os, "cpu_count", lambda: 1)  # one torch thread per seed job

    cfg = small(plugin.config(), **{"data.n_trajectories": 20, "train.epochs": 1, "references.0.duration": 0.5,
                                    "references.1.duration": 0.5})
    res = run_open_loop("manipulator", cfg, 1, tmp_path, progress=False)
    assert len(res.acceptance) == 1 and not res.acceptance[0].accepted and res.acceptance[0].ratio >= 1
    js = json.loads((tmp_path / "open_loop.json").read_text())
    assert js["acceptance"][0]["accepted"] is False
    md = (tmp_path / "open_loop.md").read_text()
    assert "⚠ 1 failed fit" in md and "Warning: seed 0: failed fit" in md


# --------------------------------------------------------------------------- NMPC build options
def test_gauss_newton_and_exact_hessians_reach_the_same_plan(plugin):
    """The tracking cost is a sum of squares: the Gauss-Newton NMPC converges to the exact-Hessian NMPC's plan."""
    cfg = plugin.config()
    system, true = plugin.build(cfg), plugin.true_residual(cfg)
    ref = plugin.references(cfg)[0]
    plans = {}
    for hess in ("exact", "gauss-newton"):
        nc = cfg.closed_loop.nmpc.model_copy(update={"hessian": hess, "horizon": 6, "jit": "off"})
        ctrl = NMPC(system, true, nc)
        assert ctrl.build_info["hessian"] == hess and ctrl.build_info["build_time_s"] > 0
        x, u = compose(system, true).flat(ref.jet(0.0, system.r)[0])
        x0, u0 = np.asarray(x).ravel(), np.asarray(u).ravel()
        t = np.arange(1)[:, None] * 0.01 + np.arange(nc.horizon + 1)[None, :] * nc.dt
        ctrl.reset(x0, u0)
        plans[hess] = ctrl(x0 + 1e-3, ctrl.reference_windows(ref, t, start=x0)[0])
        assert ctrl.statuses == ["Solve_Succeeded"]
    assert np.allclose(plans["exact"], plans["gauss-newton"], rtol=1e-5, atol=1e-6)


def test_jit_auto_compiles_small_stages_and_interprets_large_ones(plugin):
    cfg = plugin.config()
    one = cfg.model_validate({**cfg.model_dump(), "params": {**cfg.params, "joints": "joint1"}})
    system = plugin.build(one)
    nc = one.closed_loop.nmpc.model_copy(update={"horizon": 3, "jit_opt_level": 0})
    ctrl = NMPC(system, None, nc)
    assert ctrl.build_info["jit"] and "compiled with -O0" in ctrl.build_info["jit_reason"]
    again = NMPC(system, None, nc)
    assert again.build_info["reused"] and again.build_info["build_time_s"] == ctrl.build_info["build_time_s"]
    tiny = NMPC(system, None, nc.model_copy(update={"jit_max_size": 10}))
    assert not tiny.build_info["jit"] and "above jit_max_size = 10: interpreted" in tiny.build_info["jit_reason"]
    assert NMPC(system, None, nc.model_copy(update={"jit": "off"})).backend.endswith("interpreted")


def test_with_substeps_only_one_substep_is_compiled_and_the_plan_is_the_interpreted_one(plugin):
    """Gauss-Newton with RK4 sub-steps: one sub-step (and its Jacobian) is compiled and called ``substeps`` times;
    the C code is that of one sub-step, and the plan equals the interpreted NMPC's (all sub-steps inlined)."""
    cfg = plugin.config()
    one = cfg.model_validate({**cfg.model_dump(), "params": {**cfg.params, "joints": "joint1"}})
    system, true = plugin.build(one), plugin.true_residual(one)
    ref = plugin.references(one)[0]
    base = one.closed_loop.nmpc.model_copy(update={"horizon": 4, "hessian": "gauss-newton", "jit_opt_level": 0})
    x, u = compose(system, true).flat(ref.jet(0.0, system.r)[0])
    x0, u0 = np.asarray(x).ravel(), np.asarray(u).ravel()
    plans, sizes = {}, {}
    for name, upd in (("compiled", {"substeps": 3, "jit": "on"}), ("interpreted", {"substeps": 3, "jit": "off"}),
                      ("one substep", {"substeps": 1, "jit": "on"})):
        nc = base.model_copy(update=upd)
        ctrl = NMPC(system, true, nc)
        if nc.jit == "on":
            sizes[name] = int(ctrl.build_info["jit_reason"].split(" SX instructions")[0].split()[-1])
        t = np.arange(1)[:, None] * 0.01 + np.arange(nc.horizon + 1)[None, :] * nc.dt
        ctrl.reset(x0, u0)
        plans[name] = ctrl(x0 + 1e-3, ctrl.reference_windows(ref, t, start=x0)[0])
        assert ctrl.statuses == ["Solve_Succeeded"], name
    assert "one RK4 sub-step of 3, called 3 times per step" in NMPC(
        system, true, base.model_copy(update={"substeps": 3, "jit": "on"})).build_info["jit_reason"]
    # the compiled code is one sub-step's: a third of the inlined step's, about the size of a 1-sub-step NMPC's
    assert sizes["compiled"] <= 1.2 * sizes["one substep"]
    assert np.allclose(plans["compiled"], plans["interpreted"], rtol=1e-8, atol=1e-10)


# --------------------------------------------------------------------------- end to end, small sizes
def test_four_link_end_to_end(plugin, four_link, tmp_path, capsys, monkeypatch):
    """check, train (+ acceptance), open loop, closed loop with the flatness controller, NMPC at a short horizon,
    on the 4-link arm with its derived defaults."""
    import os

    from flatres.experiments.closed_loop import run_closed_loop
    from flatres.experiments.reproduce import run_open_loop

    monkeypatch.setattr(os, "cpu_count", lambda: 1)  # one torch thread per seed job: a shared machine's CI
    # the strong NMPC over 0.1 s instead of its derived 0.5 s (the derivation is the next test's): its interpreted
    # solves of the stiff arm cost in proportion to the horizon in seconds, and were most of this test's time
    import flatres.control.nmpc as nmpc_module

    derived = nmpc_module.strong_config

    def short(*args, **kwargs):
        c = derived(*args, **kwargs)
        return c.model_copy(update={"horizon": max(5, round(0.1 / c.dt))})

    monkeypatch.setattr(nmpc_module, "strong_config", short)

    assert main(["check", "manipulator", "--urdf", str(four_link), "--points", "200"]) == 0
    assert "m=4, r=2" in capsys.readouterr().out
    cfg = small(with_urdf(plugin, four_link), **{
        "data.n_trajectories": 400, "train.epochs": 20, "train.batch_size": 64, "train.lr": 0.01,
        "references": [cfg_ref("sines", 1.0)],
        "closed_loop.backend": "buffer", "closed_loop.nmpc.jit": "off", "params.nmpc_horizon_s": 0.05,
        # the strong NMPC's problem with Fatrop and the MPC on the chain are their own tests' (test_nmpc_solvers,
        # test_flat_mpc): here they would only double the strong NMPC's 50-step solves
        "closed_loop.fast_nmpc": False, "closed_loop.flat_mpc": False})
    assert cfg.closed_loop.nmpc.horizon == 5
    ol = run_open_loop("manipulator", cfg, 1, tmp_path, progress=False)
    rows = {r.model: r for r in ol.rows}
    assert rows["true"].error_mean <= 1e-6 and not ol.failures
    assert rows["learned"].error_mean < rows["nominal"].error_mean / 3
    assert ol.acceptance[0].accepted and ol.acceptance[0].ratio < 0.5
    assert 0 < rows["learned"].horizon_s <= 1.0 and "growth horizon" in ol.horizon_rule
    assert set(rows["learned"].errors_at) == {"0.5"}
    cl = run_closed_loop("manipulator", cfg, 1, 1, tmp_path, progress=False)
    c = {r.controller: r for r in cl.rows}
    assert all(np.isfinite(r.error_mean) for r in cl.rows) and c["nmpc"].solver_failures == 0
    assert c["flat-learned"].error_mean < c["flat-nominal"].error_mean
    assert c["flat-learned"].error_mean < 0.05  # rad: tracks, does not diverge
    assert c["nmpc"].build_time_s > 0 and c["nmpc"].build["hessian"] == "gauss-newton"
    # the paper-style NMPC keeps its step, with the RK4 sub-steps its model needs there: the 4-link arm's true
    # model is too stiff for one RK4 step of 10 ms (its plant needs 2), so the true-model nmpc-paper takes 2
    t = {r.controller: r for r in cl.true_model_rows}
    assert cfg.closed_loop.nmpc.substeps == 1 and t["nmpc-paper"].build["dt"] == pytest.approx(cfg.closed_loop.dt)
    assert t["nmpc-paper"].build["substeps"] == 2 and t["nmpc-paper"].solver_failures == 0
    md = (tmp_path / "closed_loop.md").read_text()
    assert "NMPC solver build" in md and "Model acceptance" in md


def test_the_strong_nmpc_step_resolves_the_arms_fast_poles(plugin, four_link):
    """strong_config: the prediction step is at most the flatness loop's fastest time constant (rounded up to the
    control period). On the 4-link arm (poles of about 6 ms) that is the control period, over 50 steps; the
    quadrotor's step (poles of 0.45 s and more) stays 0.1 s.  With the true model on 1 s of sines, the strong
    NMPC at the control period tracks at least twice as well as with the previous rule's 30 ms step (measured
    over 3 s: 0.0023 against 0.0090 rad)."""
    from flatres.control.nmpc import STRONG_MAX_STEPS, with_model_substeps
    from flatres.experiments.closed_loop import closed_loop_substeps, run_nmpc, with_strong_nmpc
    from flatres.plugins import real_plant, true_residual_or_none

    quad = get_system("quad2d")
    qc = quad.config("paper")
    qs = with_strong_nmpc(quad.build(qc), qc, quad.references(qc)).closed_loop.nmpc_strong
    assert (qs.horizon, qs.dt) == (20, pytest.approx(0.1))
    cfg = small(with_urdf(plugin, four_link), references=[cfg_ref("sines", 1.0)])
    system = plugin.build(cfg)
    refs = plugin.references(cfg)
    cfg = with_strong_nmpc(system, cfg, refs)
    cl = cfg.closed_loop
    assert cl.nmpc_strong.dt == pytest.approx(cl.dt) and cl.nmpc_strong.horizon == STRONG_MAX_STEPS
    true = true_residual_or_none(plugin, cfg)
    plant, S, ref = real_plant(plugin, cfg, "x"), closed_loop_substeps(plugin, cfg), refs[0]
    xp0, up0 = system.pf_to_plant()(*compose(system, true).flat(ref.jet(0.0, system.r)[0]))
    x0, u0 = np.asarray(xp0).ravel(), np.asarray(up0).ravel()
    errors = {}
    for name, c in (("control period", cl.nmpc_strong),
                    ("30 ms", cl.nmpc_strong.model_copy(update={"dt": 3 * cl.dt, "horizon": 17}))):
        c = with_model_substeps(system, c, [ref], true)
        run = run_nmpc(system, true, true, ref, cl.model_copy(update={"nmpc": c}), x0, u0, 0, plant=plant,
                       substeps=S)
        assert run.solver_failures == 0, name
        errors[name] = run.error
    assert errors["control period"] < errors["30 ms"] / 2, errors


def cfg_ref(name: str, duration: float) -> dict:
    return {"name": name, "period": 8.0, "duration": duration, "params": {"amplitude": 0.8}}


# --------------------------------------------------------------------------- UR5 and Panda (optional extra)
@pytest.mark.parametrize("robot", ["ur5", "panda"])
def test_ur5_and_panda_with_derived_defaults(plugin, robot):
    cfgs = plugin.configs()
    if robot not in cfgs:
        pytest.skip(f"{robot}: example-robot-data (flatres[robots]) is not installed")
    cfg = small(cfgs[robot], **{"references.0.duration": 1.0, "references.1.duration": 1.0})
    import flatres_manipulator as mp

    arm = mp.arm_of(cfg)
    rp = mp.residual_params(cfg)
    assert np.allclose(rp.coulomb, 0.01 * arm.effort_limit)
    if robot == "panda":  # the Panda's URDF declares its joints' damping
        assert np.allclose(rp.viscous, 0.003)
    proto = open_loop_protocol(plugin, cfg)
    system, true, plant = plugin.build(cfg), plugin.true_residual(cfg), plugin.true_plant(cfg)
    for ref in plugin.references(cfg):
        T = proto.horizon[ref.name]
        assert 0 < T <= 1.0
        r = evaluate_open_loop(system, compose(system, true), true, ref, 0.01, plant=plant, substeps=proto.substeps)
        assert r.error_at(T) <= 1e-6
    nc = cfg.closed_loop.nmpc.model_copy(update={"horizon": 4, "jit": "off"})
    ctrl = NMPC(system, true, nc)
    ref = plugin.references(cfg)[0]
    x, u = compose(system, true).flat(ref.jet(0.0, system.r)[0])
    x0, u0 = np.asarray(x).ravel(), np.asarray(u).ravel()
    ctrl.reset(x0, u0)
    t = np.arange(1)[:, None] * 0.01 + np.arange(nc.horizon + 1)[None, :] * nc.dt
    ctrl(x0, ctrl.reference_windows(ref, t, start=x0)[0])
    assert ctrl.statuses == ["Solve_Succeeded"]
