"""The NMPC's solvers (``NMPCConfig.solver``): IPOPT, Fatrop and the real-time iteration on the same problem."""

import dataclasses

import numpy as np
import pytest
from pydantic import ValidationError

from flatres.config import NMPCConfig
from flatres.control.nmpc import NMPC, RTI_QP_FAILED, strong_config
from flatres.experiments.closed_loop import simulate_closed_loop
from flatres.flatmap import compose
from flatres.plugins import get_system

#: how much worse than IPOPT's the other solvers' mean tracking error may be
FACTOR = 1.2
STEPS = 100


@pytest.fixture(scope="module")
def quad():
    plugin = get_system("quad2d")
    cfg = plugin.config("paper")
    system = plugin.build(cfg)
    ref = plugin.references(cfg)[0]  # the circle
    strong = strong_config(system, cfg.closed_loop, [ref])  # the strong NMPC of the closed-loop experiment
    return system, cfg.closed_loop, strong, dataclasses.replace(ref, duration=STEPS * cfg.closed_loop.dt)


def _closed_loop(quad, solver: str, hessian: str = "exact"):
    """``STEPS`` steps of the circle on the nominal plant, from 7 cm beside the reference, with the strong NMPC of
    the nominal model."""
    system, cl, strong, ref = quad
    cfg = strong.model_copy(update={"solver": solver, "hessian": hessian})
    ctrl = NMPC(system, None, cfg, jit=False)
    x0, u0 = (np.asarray(a).ravel() for a in system.pf_to_plant()(*compose(system, None).flat(ref.jet(0.0, 4)[0])))
    x0 = x0 + np.r_[0.05, -0.05, 0, 0, 0, 0]
    t = np.arange(STEPS)[:, None] * cl.dt + np.arange(cfg.horizon + 1)[None, :] * cfg.dt
    windows = ctrl.reference_windows(ref, t, start=x0)
    ctrl.reset(x0, u0, windows[0])
    run = simulate_closed_loop(system, None, ctrl, windows, ref, cl.dt, x0)
    return run, ctrl


def test_fatrop_and_rti_track_as_well_as_ipopt_and_record_their_solves(quad):
    base, ipopt = _closed_loop(quad, "ipopt")
    assert ipopt.failures == 0 and set(ipopt.statuses) == {"Solve_Succeeded"}
    assert ipopt.build_info["solver"] == "ipopt" and ipopt.backend.startswith("IPOPT,")
    for solver, hessian in (("fatrop", "exact"), ("sqp-rti", "exact"), ("sqp-rti", "gauss-newton")):
        run, ctrl = _closed_loop(quad, solver, hessian)
        assert run.error <= FACTOR * base.error, (solver, hessian, run.error, base.error)
        assert len(ctrl.statuses) == len(ctrl.iterations) == STEPS
        assert ctrl.failures == 0 and ctrl.build_info["solver"] == solver
        if solver == "fatrop":
            assert set(ctrl.statuses) == {"SOLVER_RET_SUCCESS"} and ctrl.backend.startswith("Fatrop,")
        else:  # one SQP step per update, one QP each
            assert set(ctrl.iterations) == {1} and ctrl.build_info["qpsol"] == "qrqp"
            assert ctrl.backend.startswith("SQP-RTI (qrqp QP),")
    # the errors compared are a tracking's: from 7 cm beside the reference, the loop closes in on it
    ref = quad[-1]
    miss = np.linalg.norm(base.path[[0, -1]] - ref.jet(np.array([0.0, ref.duration]), 0), axis=1)
    assert miss[-1] < 0.8 * miss[0], miss


@pytest.mark.parametrize("solver", ["fatrop", "sqp-rti"])
def test_an_infeasible_problem_is_a_recorded_failure_and_the_shifted_plan_is_applied(quad, solver):
    """The measured attitude violates a state bound: no plan exists; the solve is counted as failed (for the real-time
    iteration, its QP fails), and the input applied is the previous plan's next one, within the limits."""
    system = quad[0]
    ctrl = NMPC(system, None, NMPCConfig(horizon=8, track=[1.0], state_bounds={"theta": (-0.1, 0.1)}, solver=solver),
                jit=False)
    x0, u0 = np.zeros(6), np.array([9.81, 0.0])
    ctrl.reset(x0, u0)
    win = np.tile(x0[:2], (9, 1))
    ctrl(x0, win)
    assert ctrl.failures == 0
    plan_next = ctrl._w0[ctrl.nx : ctrl.nx + ctrl.nu].copy()
    bad = x0.copy()
    bad[4] = 0.5
    u = ctrl(bad, win)
    assert ctrl.failures == 1 and len(ctrl.statuses) == 2
    if solver == "sqp-rti":
        assert ctrl.statuses[-1] == RTI_QP_FAILED
    else:
        assert ctrl.statuses[-1] != "SOLVER_RET_SUCCESS"
    lo, hi = system.plant_input_bounds
    assert np.allclose(u, np.clip(plan_next, lo, hi))


def test_a_bad_solver_name_or_hessian_is_refused_by_the_config():
    with pytest.raises(ValidationError, match=r"(?s)solver.*'ipopt', 'fatrop' or 'sqp-rti'.*snopt"):
        NMPCConfig(solver="snopt")
    with pytest.raises(ValidationError, match="solver = 'fatrop' needs hessian 'exact', got 'gauss-newton'"):
        NMPCConfig(solver="fatrop", hessian="gauss-newton")
    with pytest.raises(ValidationError, match="solver = 'sqp-rti' needs hessian 'exact' or 'gauss-newton'"):
        NMPCConfig(solver="sqp-rti", hessian="limited-memory")
    assert NMPCConfig().solver == "ipopt"
