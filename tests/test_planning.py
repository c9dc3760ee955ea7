"""Flat-space planning (flatres.planning) with the augmented model, and the python-control adapter."""

import json
import re

import numpy as np
import pytest

import flatres
from flatres.cli import main
from flatres.errors import AdmissionError
from flatres.experiments.open_loop import evaluate_open_loop
from flatres.planning import PlanRequest, Waypoint, endpoint, plan

from .conftest import random_residual


class _no_check:
    """scipy may warn about precision loss at python-control's optimum; the test checks the trajectory itself."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", UserWarning)

    def __exit__(self, *exc):
        return self._w.__exit__(*exc)


@pytest.fixture(scope="module")
def quad():
    return flatres.system("quad2d")


def _fine_violation(fm, result, n=2001):
    """The largest relative violation of the plant's input bounds along the plan, on an independent grid."""
    s = fm.system
    t = np.linspace(0.0, result.duration, n)
    x, u = fm.state_and_input(result.spline().jet(t, s.r))
    _, up = s.pf_to_plant().map(n)(x.T, u.T)
    up = np.asarray(up).T
    lo, hi = s.plant_input_bounds
    return float(np.max(np.maximum(lo - up, up - hi) / (1 + np.maximum(np.abs(lo), np.abs(hi)))))


@pytest.mark.parametrize("model", ["nominal", "true", "random"])
def test_rest_to_rest_plan_meets_the_bounds_and_the_augmented_model_follows_it(quad, model):
    """A rest-to-rest manoeuvre within the thrust and torque bounds: the plan satisfies the bounds on a fine grid to
    1e-6 relative, its endpoints are the requested rest states, and the model it was planned with follows it open
    loop (Theorem 3: y is a trajectory of f̄ + Δ̂ with u = Ψ̂)."""
    s = quad.model
    res = {"nominal": None, "true": quad.true_residual, "random": random_residual(s, seed=4, scale=0.3)}[model]
    fm = quad.compose(res)
    req = PlanRequest(start={"px": 0.1, "py": -0.2}, goal={"px": 1.2, "py": 0.4}, duration=2.0)
    result = plan(fm, req, model)
    assert result.fine_grid_points >= 10 * (req.segments * req.collocation_per_segment)
    assert result.max_relative_violation <= 1e-6 and _fine_violation(fm, result, result.fine_grid_points) <= 1e-6
    assert _fine_violation(fm, result, 4001) <= 1e-4  # and between the checked points too
    tau = next(m for m in result.margins if m.name == "tau")
    assert tau.max > 0.1  # the torque bound matters at this duration
    jets = result.spline().jet(np.array([0.0, 2.0]), s.r)
    assert np.allclose(jets[0], np.r_[0.1, -0.2, np.zeros(8)], atol=1e-9)
    assert np.allclose(jets[1], np.r_[1.2, 0.4, np.zeros(8)], atol=1e-9)
    # the plan's own model f̄ + Δ̂ (pure-feedback form) follows it open loop, to the RK4 error
    from flatres.simulate import rollout_staged

    ref, dt = result.reference(), 0.01
    K = int(round(ref.duration / dt))
    ts = (dt * np.arange(K)[:, None] + np.array([0, dt / 2, dt])[None, :]).ravel()
    x, u = fm.along(ref, ts)
    X = rollout_staged(s.dynamics(res), dt, x[0], u.reshape(K, 3, -1))
    assert np.max(np.linalg.norm(X[1:, :2] - ref.jet(dt * np.arange(1, K + 1), 0), axis=1)) < 1e-6


def test_a_tight_torque_bound_becomes_active_and_is_met(quad):
    """With τ ≤ 0.33 N m the minimum-snap plan (|τ| up to 0.37 N m) would exceed the bound; the planner keeps it
    active and met on the fine grid; with τ ≤ 0.15 N m no plan exists in 2 s, and the refusal names τ."""
    tight = flatres.system("quad2d", overrides={"params.tau_max": 0.33})
    fm2 = tight.compose("true")
    free = plan(fm2, PlanRequest(start={"px": 0}, goal={"px": 1.0}, duration=2.0, input_bounds=False), "true")
    assert _fine_violation(fm2, free) > 0.01
    result = plan(fm2, PlanRequest(start={"px": 0}, goal={"px": 1.0}, duration=2.0), "true")
    tau = next(m for m in result.margins if m.name == "tau")
    assert min(abs(tau.max - 0.33), abs(tau.min + 0.33)) < 1e-6  # active
    assert _fine_violation(fm2, result, result.fine_grid_points) <= 1e-6
    assert _fine_violation(fm2, result, 4001) <= 1e-4
    tighter = flatres.system("quad2d", overrides={"params.tau_max": 0.15}).compose("true")
    with pytest.raises(AdmissionError, match="tau reaches"):
        plan(tighter, PlanRequest(start={"px": 0}, goal={"px": 1.0}, duration=2.0), "true")


def test_infeasible_requests_are_refused_with_the_reason(quad):
    fm = quad.compose("true")
    with pytest.raises(AdmissionError, match=r"no plan of quad2d .* in 0\.5 s within the bounds.*(F|tau) reaches"):
        plan(fm, PlanRequest(start={"py": 0}, goal={"py": 3.0}, duration=0.5), "true")
    uni = flatres.system("unicycle")
    with pytest.raises(AdmissionError, match=r"start .* lies in the singular set v = 0"):
        plan(uni.compose(None), PlanRequest(start={"px": 0, "py": 0}, goal={"px": 1, "py": 0, "v": 1},
                                            duration=2.0), "nominal")
    with pytest.raises(AdmissionError, match="waypoint 0 has px = 2.* outside the state bounds"):
        plan(fm, PlanRequest(start={"px": 0}, goal={"px": 1}, duration=3.0, via=[Waypoint(point={"px": 2.0})],
                             state_bounds={"px": (-0.5, 1.5)}), "true")


def test_unicycle_state_to_state_and_waypoints_with_free_timing():
    uni = flatres.system("unicycle")
    fm = uni.compose("true")
    req = PlanRequest(start={"px": 0, "py": 0, "v": 1.0, "theta": 0.0},
                      goal={"px": 2.0, "py": 1.0, "v": 1.0, "theta": 0.0}, duration=3.0,
                      via=[Waypoint(point={"px": 1.0, "py": 1.0})])
    result = plan(fm, req, "true")
    x, _ = fm.state_and_input(result.spline().jet(np.linspace(0, result.duration, 301), 2))
    assert x[:, 2].min() > 0.1  # keeps v away from the singular set
    [tw] = result.waypoint_times
    assert 0 < tw < result.duration
    assert np.allclose(result.spline().jet(np.array([tw]), 0)[0], [1.0, 1.0], atol=1e-8)  # through the waypoint
    assert np.allclose(x[0, 2:], [1.0, 0.0], atol=1e-9)


def test_free_final_time_trades_time_against_smoothness(quad):
    fm = quad.compose(None)
    base = dict(start={"px": 0}, goal={"px": 1.0}, duration=2.0, free_time=True)
    slow = plan(fm, PlanRequest(**base, time_weight=1e-3), "nominal")
    fast = plan(fm, PlanRequest(**base, time_weight=10.0), "nominal")
    assert fast.duration < slow.duration and _fine_violation(fm, fast) <= 1e-6


def test_arm_joint_space_rest_to_rest_within_torque_limits():
    arm = flatres.system("manipulator")
    fm = arm.compose("true")
    q0 = {"q1": 0.1, "q2": -0.2, "q3": 0.3}
    q1 = {"q1": -0.3, "q2": 0.2, "q3": -0.1}
    result = plan(fm, PlanRequest(start=q0, goal=q1, duration=1.5), "true")
    assert _fine_violation(fm, result) <= 1e-6
    ol = evaluate_open_loop(arm.model, fm, arm.true_residual, result.reference(), 0.01,
                            plant=arm.model.plant_dynamics(arm.true_residual))
    assert ol.error < 1e-6


def test_python_control_gives_the_same_unconstrained_trajectory(quad):
    """python-control's point_to_point on the adapter, with a polynomial basis of 2(r+1) functions, and flatres'
    planner with one polynomial piece of degree 2r+1 solve the same rest-to-rest problem: the same trajectory to
    1e-6; solve_flat_optimal runs on the learned-like (random) model too."""
    fs = pytest.importorskip("control.flatsys")
    from flatres.interop.control import flag_of_jet, flat_system, jet_of_flag

    s = quad.model
    r = s.r
    for res in (quad.true_residual, random_residual(s, seed=5, scale=0.2)):
        fm = quad.compose(res)
        sysc = flat_system(fm)
        assert sysc.state_labels == s.state_names and sysc.input_labels == list(s.input_names)
        start, goal, T = {"px": 0.0, "py": 0.0}, {"px": 1.0, "py": 0.5}, 3.0
        _, x0, u0 = endpoint(fm, start)
        _, xT, uT = endpoint(fm, goal)
        traj = fs.point_to_point(sysc, T, x0, u0, xT, uT, basis=fs.PolyFamily(2 * (r + 1), T))
        ours = plan(fm, PlanRequest(start=start, goal=goal, duration=T, segments=1, degree=2 * r + 1,
                                    input_bounds=False), "model")
        t = np.linspace(0.0, T, 61)
        xp, up = traj.eval(t)
        xf, uf = fm.state_and_input(ours.spline().jet(t, r))
        assert np.max(np.abs(xp.T - xf)) < 1e-6 and np.max(np.abs(up.T - uf)) < 1e-6
    jet = np.arange(10.0)
    assert np.array_equal(jet_of_flag(flag_of_jet(jet, 2, 4), 2, 4), jet)
    # the optimal-control entry point of python-control on the same adapter: a quadratic cost towards a goal
    import control.optimal as copt

    _, xg, ug = endpoint(fm, {"px": 0.5, "py": 0.2})
    cost = copt.quadratic_cost(sysc, np.diag([10, 10] + [0.1] * 6), np.diag([1e-3, 1e-1]), x0=xg, u0=ug)
    term = copt.quadratic_cost(sysc, 100 * np.eye(8), None, x0=xg)
    with _no_check():
        opt = fs.solve_flat_optimal(sysc, np.linspace(0, 3.0, 11), x0, u0, trajectory_cost=cost, terminal_cost=term,
                                    basis=fs.PolyFamily(12, 3.0))
    xs, _ = opt.eval(np.array([0.0, 3.0]))
    assert np.allclose(xs[:, 0], x0, atol=1e-9) and np.linalg.norm(xs[:2, 1] - [0.5, 0.2]) < 0.02


def test_a_plan_is_a_reference_for_the_controllers(quad, monkeypatch):
    monkeypatch.setenv("FLATRES_NMPC_JIT", "0")
    fm = quad.compose("true")
    result = plan(fm, PlanRequest(start={"px": 0, "py": 0}, goal={"px": 0.8, "py": 0.3}, duration=2.5), "true")
    ref = result.reference()
    assert ref.duration == 2.5 and ref.m == 2
    from flatres.admission import check_reference

    assert check_reference(fm, ref).ok
    from flatres.experiments.closed_loop import run_flat, run_nmpc

    xp0, up0 = quad.model.pf_to_plant()(*fm.flat(ref.jet(0.0, 4)[0]))
    cl = quad.config.closed_loop.model_copy(update={"meas_noise_std": [], "input_noise_std": []})
    run, _ = run_flat(quad.model, quad.true_residual, quad.true_residual, ref, cl, np.asarray(xp0).ravel(), 0,
                      plant=quad.true_plant())
    assert run.error < 1e-3
    run = run_nmpc(quad.model, quad.true_residual, quad.true_residual, ref, cl, np.asarray(xp0).ravel(),
                   np.asarray(up0).ravel(), 0, plant=quad.true_plant())
    assert run.error < 0.05 and run.solver_failures == 0


def test_cli_plan_writes_the_plan_and_tracks_it(tmp_path, capsys):
    out = tmp_path / "p"
    assert main(["plan", "quad2d", "--from", "px=0,py=0", "--to", "px=1,py=0.5", "--duration", "3", "--model",
                 "true", "--track", "--out", str(out)]) == 0
    res = json.loads((out / "plan.json").read_text())
    assert res["model"] == "true" and res["duration"] == 3.0 and res["max_relative_violation"] <= 1e-6
    assert {"coefficients", "cost", "solve_time_s", "margins", "knots"} <= set(res)
    assert (out / "plan.png").read_bytes()[:4] == b"\x89PNG"
    cl = json.loads((out / "closed_loop.json").read_text())
    assert cl["part"] == "closed-loop" and cl["rows"][0]["reference"] == "plan"
    assert cl["rows"][0]["controller"] == "flat-true" and cl["rows"][0]["error_mean"] < 0.01
    capsys.readouterr()
    assert main(["plan", "unicycle", "--from", "px=0,py=0", "--to", "px=1,py=0", "--duration", "3",
                 "--out", str(tmp_path / "u")]) == 3
    assert "singular set v = 0" in capsys.readouterr().err
    assert main(["plan", "quad2d", "--from", "px=0,zz=1", "--to", "px=1", "--duration", "3",
                 "--out", str(tmp_path / "z")]) == 2


def test_planning_experiment_at_a_small_size(tmp_path, capsys):
    out = tmp_path / "pl"
    assert main(["reproduce", "quad2d", "--part", "planning", "--seeds", "1", "--n-trajectories", "300",
                 "--epochs", "2", "--set", "planning.pairs=2", "--jobs", "1", "--out", str(out)]) == 0
    res = json.loads((out / "planning.json").read_text())
    rows = {(r["model"], r["mode"]): r for r in res["rows"]}
    assert rows[("true", "open-loop")]["final_error_mean"] < 1e-6
    assert rows[("learned", "open-loop")]["final_error_mean"] < rows[("nominal", "open-loop")]["final_error_mean"]
    assert {"nominal", "true", "learned"} == set(res["plan_time_s"])
    assert (out / "planning.png").read_bytes()[:4] == b"\x89PNG" and "# Planning" in (out / "planning.md").read_text()


def test_a_learned_model_plans_with_compiled_constraints_and_reaches_the_exact_hessians_plan(quad, tmp_path,
                                                                                            monkeypatch):
    """hessian="auto" with a learned (parametric) residual: IPOPT's limited-memory Hessian, with the per-point
    constraints and their Jacobian as C (cached on disk: a second build compiles nothing).  The plan is the one
    of the exact Hessian (cost to 1e-6 relative, the spline to 1e-4) and meets the bounds; compiled=False
    expands the NLP instead."""
    import flatres.planning as planning

    monkeypatch.setenv("FLATRES_CACHE", str(tmp_path))
    monkeypatch.setattr(planning, "_SOLVERS", {})  # this process's solvers of the architecture are not reused
    fm = quad.compose(random_residual(quad.model, seed=7, scale=0.3))
    req = PlanRequest(start={"px": 0.0, "py": 0.0}, goal={"px": 1.0, "py": -0.5}, duration=2.5)
    auto = plan(fm, req, "random")
    assert "limited-memory Hessian, per-point constraints and their Jacobian compiled to C" in auto.backend
    assert list((tmp_path / "plan").glob("plan_g_*.so"))
    exact = plan(fm, req.model_copy(update={"hessian": "exact"}), "random")
    assert exact.backend == "IPOPT, exact Hessian, NLP expanded to SX"
    assert abs(auto.cost - exact.cost) <= 1e-6 * abs(exact.cost)
    t = np.linspace(0.0, 2.5, 201)
    assert np.max(np.abs(auto.spline().jet(t, 0) - exact.spline().jet(t, 0))) <= 1e-4
    assert auto.max_relative_violation <= 1e-6 and _fine_violation(fm, auto, auto.fine_grid_points) <= 1e-6
    plain = plan(fm, req.model_copy(update={"compiled": False}), "random")
    assert plain.backend == "IPOPT, limited-memory Hessian, NLP expanded to SX"
    planning._SOLVERS.clear()  # a fresh build of the same architecture takes the library from the cache
    libs = sorted((tmp_path / "plan").glob("*.so"))
    again = plan(fm, req, "random")
    assert sorted((tmp_path / "plan").glob("*.so")) == libs and abs(again.cost - auto.cost) <= 1e-9 * auto.cost


def test_a_plan_on_a_plant_faster_than_the_control_rate_is_tracked_with_its_substeps(tmp_path, capsys):
    """``flatres plan --track`` and the plan's execution step the true plant in the sub-steps its stiffness along
    the plan needs, as the closed-loop part does (it diverged at the third step with one RK4 step per period)."""
    from flatres.plugins import register, unregister

    from .systems.stiffservo import StiffServo

    plugin = register(StiffServo())
    try:
        out = tmp_path / "p"
        assert main(["plan", plugin.name, "--from", "q=0", "--to", "q=1", "--duration", "4", "--model", "true",
                     "--track", "--out", str(out)]) == 0
        printed = capsys.readouterr().out
        assert "closed-loop  on the true plant" in printed
        cl = json.loads((out / "closed_loop.json").read_text())
        e = cl["rows"][0]["error_mean"]
        assert e is not None and np.isfinite(e) and e < 0.01  # a diverged run is written as null
    finally:
        unregister(plugin.name)


def test_large_per_point_constraints_are_compiled_at_O0_and_say_so(quad, tmp_path, monkeypatch):
    """Above ``PLAN_FULL_OPT_MAX`` SX instructions (function and Jacobian) the per-point constraints are built with
    ``-O0`` (quad3d's 64×64 network: 370 thousand, which -O1 had not built in 20 minutes), and the backend says so;
    the plan is the same."""
    import flatres.planning as planning

    monkeypatch.setenv("FLATRES_CACHE", str(tmp_path))
    monkeypatch.setattr(planning, "_SOLVERS", {})
    fm = quad.compose(random_residual(quad.model, seed=3, scale=0.3))
    req = PlanRequest(start={"px": 0.0, "py": 0.0}, goal={"px": 0.8, "py": 0.3}, duration=2.0)
    small = plan(fm, req, "random")
    assert "compiled to C" in small.backend and "-O0" not in small.backend
    monkeypatch.setattr(planning, "PLAN_FULL_OPT_MAX", 1)
    planning._SOLVERS.clear()
    large = plan(fm, req, "random")
    assert re.search(r"compiled to C \(-O0: \d+ SX instructions\)", large.backend), large.backend
    assert abs(large.cost - small.cost) <= 1e-9 * abs(small.cost)
