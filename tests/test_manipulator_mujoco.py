"""The arm on MuJoCo: the engine cross-check (3-link, the 4-link arm of the tests, the joint kinds, UR5 and Panda
with ``flatres[robots]``), its refusal of a MuJoCo model whose link mass differs, MuJoCo's joint effects against
their formulas, and the shipped 3-link arm on MuJoCo end to end at a tiny size."""

from __future__ import annotations

import dataclasses
import re

import casadi as ca
import numpy as np
import pytest

pytest.importorskip("mujoco")

import flatres_manipulator as mp  # noqa: E402
from flatres_manipulator.mujoco_plant import CROSS_CHECK_TOL, MujocoPlant  # noqa: E402

from flatres.cli import main  # noqa: E402
from flatres.config import with_overrides  # noqa: E402
from flatres.errors import UsageError  # noqa: E402
from flatres.plant import is_external  # noqa: E402
from flatres.plugins import get_system, real_plant, true_rows_absent  # noqa: E402
from flatres.simulate import holding_input, rk4_step  # noqa: E402

from .test_manipulator_arms import EFFORTS, LENGTHS, MASSES, VELOCITY  # noqa: E402


@pytest.fixture(scope="module")
def plugin():
    return get_system("manipulator")


def with_urdf(plugin, urdf, name="mujoco", **params):
    """A configuration re-validated with another URDF, as ``flatres … --urdf PATH`` does."""
    cfg = plugin.config(name)
    return cfg.model_validate({**cfg.model_dump(), "params": {**cfg.params, "urdf": str(urdf), **params}})


@pytest.fixture(scope="module")
def four_link(tmp_path_factory):
    from flatres_manipulator.planar import planar_arm_urdf

    path = tmp_path_factory.mktemp("urdf") / "four_link.urdf"
    path.write_text(planar_arm_urdf(LENGTHS, MASSES, EFFORTS, VELOCITY, name="planar_4link"))
    return path


@pytest.fixture(scope="module")
def joint_kinds(tmp_path_factory):
    from .test_manipulator_joints import write_joint_urdfs

    return write_joint_urdfs(tmp_path_factory.mktemp("joints"))


def _robot_config(plugin, robot):
    if robot == "arm3":
        return plugin.config("mujoco")
    cfgs = plugin.configs()
    if f"{robot}-mujoco" not in cfgs:
        pytest.skip(f"{robot}: example-robot-data (flatres[robots]) is not installed")
    return plugin.config(f"{robot}-mujoco")


@pytest.mark.parametrize("robot", ["arm3", "ur5", "panda"])
def test_engine_cross_check_holds_on_the_shipped_arm_ur5_and_panda(plugin, robot):
    cfg = _robot_config(plugin, robot)
    chk = mp.mujoco_cross_check(cfg)
    assert chk.ok and chk.worst <= CROSS_CHECK_TOL, chk.table()
    assert chk.joints == mp.arm_of(cfg).joints and chk.n_states == 200 and chk.dt == cfg.data.dt
    # MuJoCo's own integrator differs from RK4 by its order, which the report shows beside the check
    assert max(chk.own_integrator) > 100 * chk.worst


def test_engine_cross_check_holds_on_the_four_link_arm_and_every_joint_kind(plugin, four_link, joint_kinds):
    for urdf in (four_link, *joint_kinds.values()):
        cfg = with_urdf(plugin, urdf)
        chk = mp.mujoco_cross_check(cfg)
        assert chk.ok, f"{urdf.name}: {chk.table()}"
    # the prismatic joint is MuJoCo's slide joint, stepped in metres
    assert mp.mujoco_cross_check(with_urdf(plugin, joint_kinds["rp"])).joints == ("shoulder", "slide")


def _heavier(xml: str, link: str, factor: float) -> str:
    out, n = re.subn(rf'(<link name="{link}">\s*<inertial>.*?<mass value=")([0-9.eE+-]+)',
                     lambda m: m.group(1) + repr(float(m.group(2)) * factor), xml, count=1, flags=re.S)
    assert n == 1, link
    return out


def test_a_link_mass_changed_in_the_mujoco_model_only_is_refused_naming_its_joint(plugin):
    cfg = plugin.config("mujoco")
    settings = mp.mujoco_settings(cfg)
    heavy = dataclasses.replace(settings, xml=_heavier(settings.xml, "link3", 1.05))  # the forearm, after joint3
    chk = mp.mujoco_cross_check(cfg, heavy)
    assert not chk.ok and chk.worst_joint == "joint3" and "DISAGREE" in chk.table()
    with pytest.raises(UsageError, match=r"disagree: .* at joint joint3 \(tolerance 1e-06"):
        mp.mujoco_true_plant(cfg, heavy)
    # the configuration's own MuJoCo model is the URDF's: accepted, and it is the pipeline's real plant
    plant = real_plant(plugin, cfg, "the test")
    assert isinstance(plant, MujocoPlant) and is_external(plant)
    assert "no analytic true residual" in true_rows_absent(plugin, cfg)


def test_flatres_check_prints_the_cross_check(capsys, monkeypatch):
    assert main(["check", "manipulator", "--config", "mujoco", "--points", "50"]) == 0
    out = capsys.readouterr().out
    assert "engine cross-check" in out and re.search(r"agree: \S+ <= 1e-06", out)
    assert all(f"joint{j}" in out for j in (1, 2, 3))
    # a MuJoCo model whose forearm is heavier: the check prints the disagreement and exits with 3
    real = mp.mujoco_settings

    def heavier(config):
        s = real(config)
        return dataclasses.replace(s, xml=_heavier(s.xml, "link3", 1.05))

    monkeypatch.setattr(mp, "mujoco_settings", heavier)
    assert main(["check", "manipulator", "--config", "mujoco", "--points", "50"]) == 3
    assert re.search(r"DISAGREE: \S+ > 1e-06 at joint joint3", capsys.readouterr().out)


def _mujoco_step_vs_formula(cfg, expr_of, integrator="rk4", n=40, seed=3):
    """MuJoCo's step against RK4 of ``q̈ = expr_of(arm, q, q̇, τ)`` (CasADi) at the same step, from the data box."""
    system = get_system("manipulator").build(cfg)
    arm = mp.arm_of(cfg)
    settings = dataclasses.replace(mp.mujoco_settings(cfg), integrator=integrator)
    plant = MujocoPlant(settings)
    m = arm.m
    x, u = ca.SX.sym("x", 2 * m), ca.SX.sym("u", m)
    f = ca.Function("f", [x, u], [ca.vertcat(x[m:], expr_of(arm, x[:m], x[m:], u))])
    step = rk4_step(f, cfg.data.dt, 1)
    rng = np.random.default_rng(seed)
    X = rng.uniform(cfg.data.x0_low, cfg.data.x0_high, size=(n, 2 * m))
    hold = holding_input(system)
    worst = 0.0
    for k in range(n):
        uk = np.asarray(hold(X[k])).ravel() + rng.uniform(cfg.data.u_low, cfg.data.u_high)
        worst = max(worst, float(np.max(np.abs(plant.step(X[k], uk, cfg.data.dt)
                                                - np.asarray(step(X[k], uk)).ravel()))))
    return worst


def test_mujoco_damping_is_viscous_and_armature_scales_how_the_torque_enters(plugin):
    """Damping ``d`` is ``q̈ = M⁻¹(τ − h − d q̇)`` (a residual of ``(q, q̇)``, Definition 1); armature ``a`` is
    ``q̈ = (M + diag a)⁻¹(τ − h)``, whose difference from ``f̄_2`` reads ``τ`` (not lower-triangular)."""
    damped = with_overrides(plugin.config("mujoco"), {"params.mujoco_frictionloss": 0.0})
    d = ca.DM(mp.mujoco_effects(damped)[0])
    assert float(ca.mmin(d)) > 0

    def viscous(arm, q, dq, tau):
        return ca.solve(arm.M(q), tau - arm.bias(q, dq) - d * dq)

    assert _mujoco_step_vs_formula(damped, viscous) < 1e-12
    cfg = plugin.config("mujoco-armature")
    a = mp.mujoco_effects(cfg)[2]
    assert np.allclose(a, mp.joint_ranges(cfg).effort / 1000.0) and not any(mp.mujoco_effects(cfg)[0])

    def rotor(arm, q, dq, tau):
        return ca.solve(arm.M(q) + ca.diag(ca.DM(a)), tau - arm.bias(q, dq))

    assert _mujoco_step_vs_formula(cfg, rotor) < 1e-12
    # and the MuJoCo plant with its own integrator (implicitfast) is that physics to the integrator's accuracy
    assert _mujoco_step_vs_formula(cfg, rotor, integrator="implicitfast") < 1e-3


def test_the_mujoco_configurations_and_their_refusals(plugin):
    rows = {k: mp.mujoco_effects(plugin.config(k)) for k in ("mujoco", "mujoco-armature", "mujoco-both")}
    assert np.allclose(rows["mujoco"][0], 0.3) and np.allclose(rows["mujoco"][1], 0.5)  # arm3's <dynamics>
    assert not any(rows["mujoco"][2]) and not any(rows["mujoco-armature"][0]) and any(rows["mujoco-both"][2])
    cfg = plugin.config("mujoco")
    assert cfg.params["derived_mujoco_frictionloss"] == "0.5, 0.5, 0.5"
    with pytest.raises(UsageError, match="payload_mass = 0.3 .* set payload_mass=0 with plant=mujoco"):
        mp.plant_kind({**cfg.params, "payload_mass": 0.3})
    with pytest.raises(UsageError, match="plant = 'bullet'; choose one of pinocchio, mujoco"):
        mp.plant_kind({**cfg.params, "plant": "bullet"})
    with pytest.raises(UsageError, match="mujoco_integrator = 'verlet'"):
        mp.mujoco_settings({**cfg.params, "mujoco_integrator": "verlet"})
    with pytest.raises(UsageError, match=r"mujoco_armature lists 2 values; the arm has 3 joints"):
        mp.mujoco_effects({**cfg.params, "mujoco_armature": "0.1, 0.2"})
    with pytest.raises(UsageError, match="mujoco_damping = -1 must be >= 0"):
        mp.mujoco_effects({**cfg.params, "mujoco_damping": -1})


def test_the_nominal_open_loop_on_mujoco_matches_pinocchio_without_the_extras(plugin):
    """With damping, frictionloss and armature at zero (and no payload), the nominal model's open loop on the
    MuJoCo plant is the one on the Pinocchio plant (RK4, inputs at the stage times) to the integrators' accuracy:
    with MuJoCo's RK4 what is left is the held input (the midpoint of each 10 ms step), whatever MuJoCo's step;
    with implicitfast (first order) the gap halves with MuJoCo's step."""
    from dataclasses import replace

    from flatres.experiments.open_loop import evaluate_open_loop
    from flatres.flatmap import compose

    pin_cfg = with_overrides(plugin.config("mujoco"), {"params.plant": "pinocchio", "params.friction_viscous": 0.0,
                                                       "params.friction_coulomb": 0.0})
    system = plugin.build(pin_cfg)
    nominal = compose(system, None)
    ref = replace(plugin.references(pin_cfg)[0], duration=1.0, _jets={})
    base = evaluate_open_loop(system, nominal, None, ref, 0.01, plant=real_plant(plugin, pin_cfg, "the test"),
                              substeps=4)
    assert base.error < 1e-9  # the Pinocchio plant without friction and payload is the nominal model

    def gap(integrator, timestep):
        cfg = with_overrides(plugin.config("mujoco"), {
            "params.mujoco_damping": 0.0, "params.mujoco_frictionloss": 0.0, "params.mujoco_armature": 0.0,
            "params.mujoco_integrator": integrator, "params.mujoco_timestep": timestep})
        run = evaluate_open_loop(system, nominal, None, ref, 0.01, plant=real_plant(plugin, cfg, "the test"))
        return float(np.max(np.abs(run.path - base.path)))

    hold = gap("rk4", 1e-3)
    assert hold < 2e-5 and gap("rk4", 5e-4) == pytest.approx(hold, rel=1e-3)
    first, half = gap("implicitfast", 1e-3), gap("implicitfast", 5e-4)
    assert first < 5e-4 and 1.8 < first / half < 2.2


def test_the_three_link_arm_on_mujoco_end_to_end(plugin, tmp_path, monkeypatch):
    """Data on MuJoCo, training, the open loop and the closed loop (flatness controllers) at a tiny size."""
    import os

    from flatres.experiments.closed_loop import run_closed_loop
    from flatres.experiments.reproduce import run_open_loop

    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    cfg = with_overrides(plugin.config("mujoco"), {
        "data.n_trajectories": 300, "train.epochs": 20, "train.batch_size": 64, "train.lr": 0.01,
        "references": [{"name": "sines", "period": 8.0, "duration": 1.0, "params": {"amplitude": 0.8}}],
        "closed_loop.backend": "buffer", "closed_loop.fast_nmpc": False, "closed_loop.flat_mpc": False})
    ol = run_open_loop("manipulator", cfg, 1, tmp_path, progress=False)
    rows = {r.model: r for r in ol.rows}
    assert "true" not in rows and not ol.failures
    assert rows["learned"].error_mean < rows["nominal"].error_mean / 2
    assert ol.acceptance[0].accepted
    assert "MuJoCo" in (tmp_path / "open_loop.md").read_text()
    cl = run_closed_loop("manipulator", cfg, 1, 0, tmp_path, progress=False)
    c = {r.controller: r for r in cl.rows}
    assert np.isfinite(c["flat-learned"].error_mean) and c["flat-learned"].error_mean < c["flat-nominal"].error_mean
