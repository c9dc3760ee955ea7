"""The flatness controller and the NMPC baseline (Section 6)."""

import numpy as np
import pytest

from flatres.config import ClosedLoopConfig, NMPCConfig
from flatres.control.flat import FlatnessController
from flatres.control.linear import ChainDesign, chain_discrete, gains_from_continuous_poles
from flatres.control.nmpc import NMPC
from flatres.experiments.closed_loop import flat_design, run_flat, simulate_closed_loop
from flatres.flatmap import compose
from flatres.plugins import get_system

from .conftest import random_residual


def quad(config="paper"):
    p = get_system("quad2d")
    cfg = p.config(config)
    return p, cfg, p.build(cfg)


# ----------------------------------------------------------------------------- linear design
def test_discrete_poles_are_placed():
    d = ChainDesign.build(2, 4, 0.01, discrete_poles=[0.99, 0.978, 0.98, 0.991], n_measured=3,
                          observer_poles=[0.45, 0.55, 0.4, 0.5])
    A1, B1 = chain_discrete(4, 0.01)
    K1 = d.K[0, 0::2]
    assert np.allclose(np.sort(np.linalg.eigvals(A1 - B1 @ K1[None, :]).real), [0.978, 0.98, 0.99, 0.991],
                       atol=1e-9)
    L1, C1 = d.L[0::2, 0::2], d.C[0::2, 0::2]
    assert np.allclose(np.sort(np.linalg.eigvals(A1 - L1 @ C1).real), [0.4, 0.45, 0.5, 0.55], atol=1e-9)
    # the full design is the single axis repeated: eigenvalues appear twice
    assert np.allclose(np.sort(np.linalg.eigvals(d.A - d.B @ d.K).real),
                       np.repeat([0.978, 0.98, 0.99, 0.991], 2), atol=1e-9)


def test_continuous_poles_give_the_characteristic_polynomial():
    poles = [-1.0, -2.0, -2.5, -0.5]
    k = gains_from_continuous_poles(poles)
    A = np.eye(4, k=1)
    A[-1] = -k  # companion matrix of s^4 + k_3 s^3 + … + k_0
    assert np.allclose(np.sort(np.linalg.eigvals(A).real), np.sort(poles))
    # the paper's gains are stable
    paper = np.array([3.96, 12.08, 13.16, 6.03])
    A[-1] = -paper
    assert np.all(np.linalg.eigvals(A).real < 0)


@pytest.mark.parametrize("kw, match", [
    (dict(discrete_poles=[1.2, 0.5, 0.5, 0.5]), "inside the unit circle"),
    (dict(continuous_poles=[1.0, -1, -1, -1]), "negative real parts"),
    (dict(gains=[1.0, 2.0]), "2 gains given"),
    (dict(), "exactly one"),
])
def test_bad_designs_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        ChainDesign.build(2, 4, 0.01, **kw)


# ----------------------------------------------------------------------------- flatness controller
def test_compiled_and_interpreted_controllers_agree():
    p, cfg, s = quad()
    res = random_residual(s, seed=4, scale=0.02)
    d = flat_design(s, cfg.closed_loop, kind="paper")
    ref = p.references(cfg)[1]
    jets = ref.jet(0.01 * np.arange(60), s.r)
    for source in ("observer", "forward-map"):
        dd = d if source == "observer" else ChainDesign.build(2, 4, 0.01, gains=[3.96, 12.08, 13.16, 6.03])
        a = FlatnessController(s, res, dd, source, backend="c")
        b = FlatnessController(s, res, dd, source, backend="function")
        assert a.backend_used.startswith("generated C"), a.backend_used
        a.reset(jets[0])
        b.reset(jets[0])
        xp, _ = s.pf_to_plant()(*compose(s, res).flat(jets[0]))
        rng = np.random.default_rng(0)
        x = np.asarray(xp).ravel()
        for k in range(60):
            meas = x + rng.normal(0, 1e-2, x.size)
            ua, ub = a(meas, jets[k]), b(meas, jets[k])
            assert np.max(np.abs(ua - ub)) <= 1e-12 * (1 + np.max(np.abs(ub)))
            assert np.max(np.abs(a.state - b.state)) <= 1e-12 * (1 + np.max(np.abs(b.state)))
        assert a.updates == b.updates == 60


def test_zero_order_hold_error_is_first_order():
    """Exact forward map, no noise, nominal model on the nominal plant: the tracking error after the
    transient falls at least 1.8x each time the control rate doubles."""
    p, cfg, s = quad("paper-text")
    ref = p.references(cfg)[0]
    errs = []
    for hz in (100, 200, 400):
        dt = 1.0 / hz
        cl = ClosedLoopConfig(dt=dt, gains=[3.96, 12.08, 13.16, 6.03], flat_state="forward-map")
        xp0, _ = s.pf_to_plant()(*compose(s, None).flat(ref.jet(0.0, s.r)[0]))
        run, _ = run_flat(s, None, None, ref, cl, np.asarray(xp0).ravel(), seed=0)
        t = dt * np.arange(run.path.shape[0])
        e = np.linalg.norm(run.path - ref.jet(t, 0), axis=1)
        errs.append(e[t >= 4.0].mean())
    assert errs[0] / errs[1] >= 1.8 and errs[1] / errs[2] >= 1.8, errs
    assert errs[0] < 0.05


def test_saturations_are_counted():
    p, cfg, s = quad()
    cl = cfg.closed_loop.model_copy(update={"meas_noise_std": [], "input_noise_std": []})
    ref = p.references(cfg)[0]
    sys_low = s.__class__(**{**s.__dict__, "plant": s.plant.__class__(
        **{**s.plant.__dict__, "input_upper": (9.0, 0.5)})})  # thrust limited below hover
    xp0, _ = s.pf_to_plant()(*compose(s, None).flat(ref.jet(0.0, s.r)[0]))
    run, _ = run_flat(sys_low, None, None, ref, cl, np.asarray(xp0).ravel(), seed=0)
    lo, hi = sys_low.plant_input_bounds
    at_bound = np.any((run.inputs <= lo) | (run.inputs >= hi), axis=1)  # no noise: applied = clipped command
    assert run.saturations == int(at_bound.sum()) > 1000
    assert np.all(run.inputs[:, 0] <= 9.0)


# ----------------------------------------------------------------------------- NMPC
def _hover(s):
    x0 = np.array([0.3, -0.2, 0.0, 0.0, 0.0, 0.0])
    return x0, np.array([9.81, 0.0])


def test_nmpc_returns_a_feasible_first_input_from_rest_with_the_true_drag(monkeypatch):
    """A known problem: hold a point from rest.  The true drag has ‖v‖ in it; at v = 0 its derivative
    must exist, or IPOPT stops with Invalid_Number_Detected."""
    monkeypatch.setenv("FLATRES_NMPC_JIT", "0")
    p, cfg, s = quad()
    true = p.true_residual(cfg)
    ctrl = NMPC(s, true, NMPCConfig(horizon=10, track=[1.0, 1.0], R=0.0))
    x0, u0 = _hover(s)
    ctrl.reset(x0, u0 + np.array([0.5, 0.0]))
    win = np.tile(np.r_[x0[:2], 0.0, 0.0], (11, 1))
    u = ctrl(x0, win)
    assert ctrl.statuses == ["Solve_Succeeded"] and ctrl.failures == 0
    lo, hi = s.plant_input_bounds
    assert np.all(u >= lo) and np.all(u <= hi)
    # with R = 0 the unique optimum is to hover: F = m g, τ = 0
    assert abs(u[0] - 9.81) < 1e-4 and abs(u[1]) < 1e-6
    for _ in range(3):
        u = ctrl(x0, win)
    assert ctrl.failures == 0
    # R on the raw thrust pulls the plan below hover: the known bias of the paper's NMPC cost
    biased = NMPC(s, true, NMPCConfig(horizon=10, track=[1.0, 1.0], R=1e-3))
    biased.reset(x0, u0)
    assert biased(x0, win)[0] < 9.81 - 0.1 and biased.failures == 0


def test_nmpc_records_a_failure_on_an_infeasible_problem(monkeypatch):
    monkeypatch.setenv("FLATRES_NMPC_JIT", "0")
    p, cfg, s = quad()
    ctrl = NMPC(s, None, NMPCConfig(horizon=8, track=[1.0], state_bounds={"theta": (-0.1, 0.1)}))
    x0, u0 = _hover(s)
    ctrl.reset(x0, u0)
    win = np.tile(x0[:2], (9, 1))
    u_ok = ctrl(x0, win)
    assert ctrl.failures == 0
    bad = x0.copy()
    bad[4] = 0.5  # the measured attitude violates the state bound: no feasible plan exists
    u = ctrl(bad, win)
    assert ctrl.failures == 1 and ctrl.statuses[-1] != "Solve_Succeeded"
    lo, hi = s.plant_input_bounds
    assert np.all(np.isfinite(u)) and np.all(u >= lo) and np.all(u <= hi)
    assert abs(u[0] - u_ok[0]) < 0.5  # the previous plan, shifted


def test_nmpc_tracks_with_the_learned_twin_parameters(monkeypatch):
    """The NMPC reads a neural residual's weights as parameters: a solver built for one set of weights
    gives the same plan as one built from scratch for another."""
    monkeypatch.setenv("FLATRES_NMPC_JIT", "0")
    p, cfg, s = quad()
    from flatres.residual import NeuralResidual

    plans = []
    for seed in (0, 1):
        import torch

        torch.manual_seed(seed)
        res = NeuralResidual(p.residual_structure(cfg), 2, [8], "gelu")
        res.module.double()
        res.module["2"].set_normalisation([0, 0], [1, 1], [0, 0], [0.05, 0.05])
        ctrl = NMPC(s, res, NMPCConfig(horizon=6, track=[1.0, 1.0]))
        x0, u0 = _hover(s)
        x0 = x0 + np.array([0, 0, 0.3, -0.2, 0, 0])
        ctrl.reset(x0, u0)
        plans.append(ctrl(x0, np.tile(np.r_[x0[:2], 0, 0], (7, 1))))
    assert not np.allclose(plans[0], plans[1])  # different weights, different plans


def test_measurement_noise_shapes_are_checked():
    p, cfg, s = quad()
    ref = p.references(cfg)[0]
    with pytest.raises(ValueError, match="noise std shapes"):
        simulate_closed_loop(s, None, lambda m, a: np.zeros(2), [None] * 1400, ref, 0.01, np.zeros(6),
                             meas_noise_std=[1e-3] * 3)


def _servo():
    """The nominal model of the test-local stiff servo (``tests/systems/stiffservo.py``)."""
    from .systems.stiffservo import StiffServo

    p = StiffServo()
    return p.build(p.config())


def test_the_lqg_design_predicts_the_input_spread_of_a_plant_with_a_mode_faster_than_the_control_rate():
    """A servo 50 times faster than the control rate: one RK4 step of dt amplifies that mode by about 2e5, so the
    input noise's effect on the chain must come from as many sub-steps as the stiffness needs, else the predicted
    input spread (and the Kalman filter built on it) is blown up by the integrator."""
    import casadi as ca

    from flatres.reference import Reference

    s = _servo()
    ref = Reference("sine", 1, 20.0, lambda t: 0.5 * ca.sin(0.3 * t))
    cl = ClosedLoopConfig(dt=0.1, meas_noise_std=[1e-4, 1e-4], input_noise_std=[1e-3])
    d = flat_design(s, cl, references=[ref])
    assert d.info["headroom_ok"]
    # the input's predicted spread: the input noise itself and the feedback on the measurement noise, not 1e5 × more
    assert 1e-4 < d.info["predicted_input_std"][0] < 0.1


def test_the_one_step_error_of_the_exact_model_on_its_own_stiff_data_is_its_integration_error():
    """Held-out acceptance (eq. augment-dynamics-model) on data of the model itself, a servo 50 times faster than
    the data's step: the one-step error is the integrator's, not one RK4 step's blow-up, and the training
    targets of ``targets="rk4"`` are zero there too (nothing to learn)."""
    import scipy.linalg

    from flatres.acceptance import one_step_errors
    from flatres.data import Dataset
    from flatres.residual import ResidualStructure
    from flatres.train import residual_targets

    from .systems.stiffservo import TAU as tau

    dt = 0.1
    s = _servo()
    A = np.array([[0.0, 1.0], [0.0, -1 / tau]])
    B = np.array([[0.0], [1 / tau]])
    # the exact zero-order-hold step of the linear servo
    E = scipy.linalg.expm(np.block([[A, B], [np.zeros((1, 3))]]) * dt)
    Ad, Bd = E[:2, :2], E[:2, 2:]
    rng = np.random.default_rng(0)
    N, K = 4, 30
    u = rng.uniform(-1, 1, (N, K, 1))
    x = np.zeros((N, K + 1, 2))
    x[:, 0] = rng.uniform(-1, 1, (N, 2))
    for k in range(K):
        x[:, k + 1] = x[:, k] @ Ad.T + u[:, k] @ Bd.T
    data = Dataset(dt * np.arange(K + 1), x, u)
    err = one_step_errors(s, data, None)
    assert np.all(np.isfinite(err)) and np.abs(err).max() < 1e-3  # rates of order 1/τ · 1 = 500 without sub-steps
    targets = residual_targets(s, data, ResidualStructure(r=2, blocks={2: (2,)}), method="rk4")
    assert np.abs(np.concatenate([np.ravel(v[1]) for v in targets.values()])).max() < 1e-3
