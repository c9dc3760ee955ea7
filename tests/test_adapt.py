"""flatres.adapt: the adaptive residual is the trained one at θ_0, the estimator keeps its bounds, does not drift
without excitation, the compiled update is the interpreted one, and the exported C matches Python to 1e-12."""

from __future__ import annotations

import shutil

import casadi as ca
import numpy as np
import pytest

from flatres.adapt import AdaptationConfig, AdaptiveFlatnessController, AdaptiveResidual, DriftingPlant
from flatres.control.export import export_controller, init_function
from flatres.errors import UsageError
from flatres.experiments.closed_loop import flat_design, run_adaptive, simulate_closed_loop
from flatres.plugins import get_system
from flatres.reference import polynomial
from flatres.residual import ResidualStructure

from .conftest import random_residual

K = 1400
TOL = 1e-12


def _quad(residual=None, hidden=(8,)):
    plugin = get_system("quad2d")
    cfg = plugin.config(None)
    system = plugin.build(cfg)
    res = residual if residual is not None else _velocity_residual(system)
    cl = cfg.closed_loop
    d = flat_design(system, cl, kind="lqg", residual=res, references=plugin.references(cfg))
    return plugin, cfg, system, res, cl, d


def _velocity_residual(system, seed=0, scale=0.05):
    """A random learned residual on the velocity block only (the structure of quad2d's configurations)."""
    return random_residual(system, seed=seed, scale=scale, structure=ResidualStructure(r=system.r, blocks={2: (2,)}))


def _run(system, ctrl, ref, cl, plant, record):
    """The closed loop of ``ctrl`` on ``ref`` from the reference's state (flat map at θ_0), θ̂ appended to
    ``record`` after every update."""
    jet0 = ref.jet(0.0, system.r)[0]
    x0 = np.asarray(system.pf_to_plant()(*ctrl.flat_map.flat(jet0, ctrl.adaptive.theta0))[0]).ravel()
    return run_adaptive(system, ctrl, ref, cl, x0, 0, plant=plant, on_step=lambda c: record.append(c.theta))


def test_the_adaptive_residual_at_theta0_is_the_trained_one():
    """Δ̂(·; θ_0) is the trained residual exactly (the twin's formula with the last layers from θ), and a θ away
    from θ_0 changes only the blocks' outputs (Definition 1: block i still reads x_1 … x_i)."""
    _, _, system, res, _, _ = _quad()
    a = AdaptiveResidual(res)
    assert a.n_theta == system.m * (8 + 1)  # one learned block (the velocities), 8 features and a bias
    f0 = res.function(system.r)
    th = ca.SX.sym("th", a.n_theta)
    x = ca.SX.sym("x", system.r * system.m)
    m = system.m
    xs = [x[i * m: (i + 1) * m] for i in range(system.r)]
    par = a.parametric(th)
    delta = ca.vertcat(*[par.block(i, xs) if par.block(i, xs) is not None else ca.SX.zeros(m)
                         for i in range(1, system.r + 1)])
    fth = ca.Function("fth", [x, th], [delta])
    rng = np.random.default_rng(0)
    for _ in range(20):
        xv = rng.normal(0, 1, system.r * m)
        assert np.array_equal(np.asarray(fth(xv, a.theta0)), np.asarray(f0(xv)))
        assert not np.array_equal(np.asarray(fth(xv, a.theta0 + 0.1)), np.asarray(f0(xv)))
    jac = ca.jacobian(delta, x)
    for i in range(1, system.r + 1):  # block i's rows read no sub-state after x_i, for every θ
        assert jac[(i - 1) * m: i * m, i * m:].nnz() == 0


def test_an_adaptive_controller_needs_a_trained_network_and_the_lqg_design():
    """A residual that is not a NeuralResidual, or a design other than LQG, is refused with what was expected."""
    plugin, cfg, system, res, cl, d = _quad()
    with pytest.raises(UsageError, match="trained NeuralResidual"):
        AdaptiveResidual(plugin.true_residual(cfg))
    paper = flat_design(system, cl, kind="paper")
    with pytest.raises(UsageError, match="LQG design"):
        AdaptiveFlatnessController(system, res, paper)
    with pytest.raises(UsageError, match="noise_std"):
        AdaptiveFlatnessController(system, res, d, AdaptationConfig(noise_std=[1.0, 2.0]))


def test_at_hover_with_nothing_to_learn_theta_does_not_drift():
    """Poor excitation: the plant is the model itself (nothing to learn) and the reference a hover, so the data
    excite θ in few directions for 14 s under noise.  θ stays near θ_0 (well inside its bounds) and the covariance
    does not wind up: its trace never exceeds the initial one."""
    plugin, cfg, system, _, cl, _ = _quad()
    res = _velocity_residual(system)
    d = flat_design(system, cl, kind="lqg", residual=res, references=plugin.references(cfg))
    ctrl = AdaptiveFlatnessController(system, res, d, AdaptationConfig(), cl.meas_noise_std, backend="function")
    hover = polynomial(system.m, 14.0, {"c2_0": 1.0}, name="hover")
    traces: list = []
    rec: list = []

    class Recorder(list):
        def append(self, th):
            traces.append(np.trace(ctrl.covariance))
            super().append(th)

    rec = Recorder()
    _run(system, ctrl, hover, cl, system.plant_dynamics(res), record=rec)
    P0 = np.trace(ctrl.estimator.covariance(ctrl.estimator.P0))
    assert max(traces) <= P0 * (1 + 1e-12)
    moved = np.max(np.abs(np.array(rec) - ctrl.adaptive.theta0) / ctrl.adaptive.scales)
    assert moved < 0.1 * ctrl.adaptation.bound, f"θ drifted by {moved:.3g} scales at hover"


def test_theta_stays_within_its_bounds_under_a_drift_it_cannot_follow():
    """A 4 m/s wind step with a tight box (bound 0.2): the estimate runs into its box and every update is
    projected onto it."""
    plugin, cfg, system, _, cl, _ = _quad()
    res = _velocity_residual(system)
    d = flat_design(system, cl, kind="lqg", residual=res, references=plugin.references(cfg))
    ctrl = AdaptiveFlatnessController(system, res, d, AdaptationConfig(bound=0.2), cl.meas_noise_std,
                                      backend="function")
    windy = cfg.model_copy(update={"params": {**cfg.params, "wind_x": 4.0}})
    plant = DriftingPlant(system, plugin.true_plant(cfg), plugin.true_plant(windy), 1.0, 1.0)
    ref = next(r for r in plugin.references(cfg) if r.name == "circle")
    import dataclasses

    ref = dataclasses.replace(ref, duration=4.0)
    rec: list = []
    _run(system, ctrl, ref, cl, plant, record=rec)
    lo, hi = ctrl.theta_bounds
    th = np.array(rec)
    assert np.all(th >= lo - 1e-15) and np.all(th <= hi + 1e-15)
    assert np.any(np.isclose(th[-1], lo) | np.isclose(th[-1], hi)), "the drift should push θ onto its box"


def test_the_biases_have_their_own_prior_and_box():
    """``is_bias`` marks exactly the last layer's biases b_L; ``bias_std`` and ``bias_bound`` set their prior and
    box. With the weights held (a box of 1e-6 scales) a wind step moves only the biases, each within its own
    box, and farther than the weights' box allows."""
    plugin, cfg, system, res, cl, d = _quad()
    a = AdaptiveResidual(res)
    last = res.module["2"].layers[-1]
    assert a.is_bias.sum() == system.m
    assert np.array_equal(a.theta0[a.is_bias], last.bias.detach().double().numpy())
    std, half = a.prior(AdaptationConfig(initial_std=1.0, bound=3.0, bias_std=7.0, bias_bound=40.0))
    assert np.allclose(std / a.scales, np.where(a.is_bias, 7.0, 1.0))
    assert np.allclose(half / a.scales, np.where(a.is_bias, 40.0, 3.0))
    same = a.prior(AdaptationConfig(initial_std=1.0, bound=3.0))  # None: as the weights
    assert np.allclose(same[0] / a.scales, 1.0) and np.allclose(same[1] / a.scales, 3.0)
    ac = AdaptationConfig(initial_std=1e-6, bound=1e-6, bias_std=10.0, bias_bound=30.0)
    ctrl = AdaptiveFlatnessController(system, res, d, ac, cl.meas_noise_std, backend="function")
    windy = cfg.model_copy(update={"params": {**cfg.params, "wind_x": 1.0}})
    plant = DriftingPlant(system, plugin.true_plant(cfg), plugin.true_plant(windy), 0.5, 0.5)
    import dataclasses

    ref = dataclasses.replace(next(r for r in plugin.references(cfg) if r.name == "circle"), duration=3.0)
    rec: list = []
    _run(system, ctrl, ref, cl, plant, record=rec)
    dev = np.abs(np.array(rec) - a.theta0) / a.scales
    assert dev[:, ~a.is_bias].max() <= 1e-6 * (1 + 1e-9)
    assert dev[:, a.is_bias].max() <= 30.0 * (1 + 1e-12)
    assert dev[-1, a.is_bias].max() > 1.0, "the wind should move a bias beyond the weights' box"


def test_a_drifting_plant_blends_its_two_dynamics():
    """α(t) = 0 before t_start, 1 after t_end, linear between; a step when they coincide; bad times refused."""
    plugin, cfg, system, *_ = _quad()
    f = plugin.true_plant(cfg)
    p = DriftingPlant(system, f, f, 2.0, 4.0)
    assert [p.alpha(t) for t in (0.0, 2.0, 3.0, 4.0, 9.0)] == [0.0, 0.0, 0.5, 1.0, 1.0]
    assert DriftingPlant(system, f, f, 5.0, 5.0).alpha(4.999) == 0.0
    with pytest.raises(UsageError, match="t_start"):
        DriftingPlant(system, f, f, 3.0, 1.0)


@pytest.fixture(scope="module")
def adaptive_case():
    """An adaptive controller on quad2d's circle under a wind step at 5 s, recorded over K updates."""
    plugin, cfg, system, _, cl, _ = _quad()
    res = _velocity_residual(system)
    d = flat_design(system, cl, kind="lqg", residual=res, references=plugin.references(cfg))
    ctrl = AdaptiveFlatnessController(system, res, d, AdaptationConfig(), cl.meas_noise_std, backend="function",
                                      on_nonfinite="hold")
    windy = cfg.model_copy(update={"params": {**cfg.params, "wind_x": 1.0}})
    plant = DriftingPlant(system, plugin.true_plant(cfg), plugin.true_plant(windy), 5.0, 5.0)
    ref = next(r for r in plugin.references(cfg) if r.name == "circle")
    meas: list = []
    jets = ref.jet(cl.dt * np.arange(K) + ctrl.ref_offset, system.r)

    def recording(m, jet):
        meas.append(np.array(m, float))
        return ctrl(m, jet)

    ctrl.reset(jets[0])
    x0 = np.asarray(system.pf_to_plant()(*ctrl.flat_map.flat(ref.jet(0.0, system.r)[0],
                                                             ctrl.adaptive.theta0))[0]).ravel()
    simulate_closed_loop(system, None, recording, jets, ref, cl.dt, x0, meas_noise_std=cl.meas_noise_std,
                         input_noise_std=cl.input_noise_std, seed=0, plant=plant)
    return system, res, d, cl, ctrl, jets, np.array(meas)


def _replay(ctrl, jets, meas, state0=None):
    ctrl.reset(jets[0])
    if state0 is not None:  # the exported init's state (its arithmetic is CasADi's, the reset's numpy's)
        ctrl.state[:] = state0
    U, S = [], []
    for k in range(len(jets)):
        U.append(ctrl(meas[k], jets[k]).copy())
        S.append(ctrl.state.copy())
    return np.array(U), np.array(S)


def test_the_compiled_update_is_the_interpreted_one(adaptive_case):
    """The generated C of the controller-plus-estimator update gives the interpreted Function's inputs and states
    (θ and P included) to 1e-12 over the run, and θ did move under the wind."""
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    system, res, d, cl, ctrl, jets, meas = adaptive_case
    c = AdaptiveFlatnessController(system, res, d, AdaptationConfig(), cl.meas_noise_std, backend="c")
    assert c.backend_used.startswith("generated C")
    U0, S0 = _replay(ctrl, jets[:300], meas[:300])
    U1, S1 = _replay(c, jets[:300], meas[:300])
    assert np.max(np.abs(U0 - U1)) <= TOL and np.max(np.abs(S0 - S1)) <= TOL
    assert np.max(np.abs(ctrl.theta - ctrl.adaptive.theta0)) > 0


def test_the_export_init_is_the_reset(adaptive_case):
    """``init_function`` of an adaptive controller gives the state and the held input that its reset sets (θ_0,
    P_0, no previous measurement)."""
    *_, ctrl, jets, _ = adaptive_case
    st0, u_hold, status = init_function(ctrl)(jets[0])
    ctrl.reset(jets[0])
    assert int(status) == 0
    assert np.max(np.abs(np.asarray(st0).ravel() - ctrl.state)) <= TOL
    assert np.max(np.abs(np.asarray(u_hold).ravel() - ctrl._u_last)) <= TOL


def test_the_exported_adaptive_controller_matches_python(adaptive_case, tmp_path):
    """``flatres export`` of an adaptive controller: θ and P are part of the exported state, and the C harness
    reproduces the Python controller over 1400 updates to 1e-12, every input and every state entry, θ and P
    included, from the same initial state (the estimator's gain ``P J / S`` amplifies a last-bit difference of the
    initial state, so the init is compared on its own, :func:`test_the_export_init_is_the_reset`)."""
    if shutil.which("cc") is None:
        pytest.skip("no C compiler")
    system, res, d, cl, ctrl, jets, meas = adaptive_case
    c = AdaptiveFlatnessController(system, res, d, AdaptationConfig(), cl.meas_noise_std, backend="c",
                                   on_nonfinite="hold")
    ex = export_controller(c, tmp_path / "exp")
    ex.build()
    out = ex.run(jets[0], meas, jets)
    U, S = _replay(ctrl, jets, meas, np.asarray(out.init_state))  # the interpreted Function
    assert np.max(np.abs(S[-1, c._layout[0]: c._layout[0] + c._layout[1]] - c.adaptive.theta0)) > 0
    for what, a, b in (("u", out.u, U), ("state", out.state, S)):
        diff = np.abs(np.asarray(a) - b)
        k, j = np.unravel_index(diff.argmax(), diff.shape)
        assert diff.max() <= TOL, (f"{what}: max difference {diff.max():.3g} at update {k}, entry {j} "
                                   f"({c.state_names[j] if what == 'state' else j})")


def test_the_adaptation_part_writes_its_rows(tmp_path, capsys):
    """``flatres reproduce quad2d --part adaptation`` at a tiny size (the wind step moved to 1 s of a 2 s run): the
    rows of every controller under every drift, the ratios measured in the same runs, θ within its bound, the
    figure; a drift that starts after the run ends is refused before any training, naming it."""
    import json

    from flatres.cli import main

    out = tmp_path / "ad"
    # interpreted updates (closed_loop.backend=buffer): the C build is the other tests' concern, not this one's
    small = ["--seeds", "1", "--nmpc-seeds", "0", "--n-trajectories", "50", "--epochs", "1", "--jobs", "1",
             "--set", "closed_loop.backend=buffer"]
    assert main(["reproduce", "quad2d", "--part", "adaptation", "--duration", "0.5", *small,
                 "--out", str(tmp_path / "refused")]) == 2
    assert "drift wind-step starts at t = 5 s" in capsys.readouterr().err
    assert not (tmp_path / "refused" / "adaptation.json").exists()
    assert main(["reproduce", "quad2d", "--part", "adaptation", "--duration", "2", *small,
                 "--set", "adaptation.drifts.1.t_start=1", "--set", "adaptation.drifts.1.t_end=1",
                 "--set", "adaptation.estimator.bias_bound=20", "--out", str(out)]) == 0
    res = json.loads((out / "adaptation.json").read_text())
    assert res["part"] == "adaptation"
    keys = {(r["reference"], r["drift"], r["controller"]) for r in res["rows"]}
    for ref in ("circle", "lemniscate"):
        for drift in ("drag-ramp", "wind-step", "no-drift"):
            assert {(ref, drift, c) for c in ("flat-nominal", "flat-learned", "flat-adaptive")} <= keys
            ratio = res["ratios"][f"{ref}/{drift}"]
            rows = {r["controller"]: r for r in res["rows"] if r["reference"] == ref and r["drift"] == drift}
            assert ratio["per_seed"][0] == pytest.approx(rows["flat-learned"]["errors_after"][0]
                                                         / rows["flat-adaptive"]["errors_after"][0])
            a = rows["flat-adaptive"]
            assert 0 < a["theta_moved_max"] <= max(a["theta_bound"], a["theta_bias_bound"] or 0.0)
            assert all(r["diverged"] == 0 for r in rows.values())
    md = (out / "adaptation.md").read_text()
    assert md.startswith("# quad2d (paper): online adaptation under drift") and "flat-adaptive" in md
    assert "(bound 5, biases 20)" in md and all(r["theta_bias_bound"] == 20 for r in res["rows"]
                                                if r["controller"] == "flat-adaptive")
    assert (out / "adaptation.png").stat().st_size > 10_000


def test_flatres_export_adaptive_writes_theta_and_p_into_the_state(tmp_path, capsys):
    """``flatres export quad2d --adaptive``: the exported state is the LQG state, θ, the covariance blocks, the
    previous measurement and the start flag; a checkpoint saved before quad2d had its wind parameters is still
    quad2d's model (a parameter it does not record counts at its default)."""
    import json

    from flatres.checkpoints import compatibility_difference, save_checkpoint
    from flatres.cli import main

    plugin, cfg, system, res, cl, d = _quad()
    path = save_checkpoint(tmp_path / "m.pt", res, system="quad2d", config=cfg.model_dump(mode="json"))
    meta = {"system": "quad2d", "config": cfg.model_dump(mode="json"), "structure": res.structure.model_dump(),
            "m": system.m}
    old = {k: v for k, v in meta["config"]["params"].items() if not k.startswith("wind")}
    assert compatibility_difference({**meta, "config": {**meta["config"], "params": old}}, plugin, cfg) is None
    assert main(["export", "quad2d", "--checkpoint", str(path), "--adaptive", "--out", str(tmp_path / "c")]) == 0
    info = json.loads(capsys.readouterr().out)
    ctrl = AdaptiveFlatnessController(system, res, d, cfg.adaptation.estimator, cl.meas_noise_std,
                                      backend="function")
    assert info["n_state"] == len(ctrl.state_names) == sum(ctrl._layout) + 1 + ctrl.adaptive.n_theta
    assert "theta" in (tmp_path / "c" / "README.txt").read_text()


def test_the_closed_loop_part_has_a_flat_adaptive_row_on_request(tmp_path):
    """``adaptation.closed_loop_row``: the closed-loop part flies ``flat-adaptive`` on the configuration's own plant,
    a row of ``closed_loop.json`` beside ``flat-learned``, with the same seeds."""
    import json

    from flatres.cli import main

    out = tmp_path / "cl"
    assert main(["reproduce", "quad2d", "--part", "closed-loop", "--seeds", "1", "--nmpc-seeds", "0",
                 "--n-trajectories", "50", "--epochs", "1", "--duration", "0.5", "--jobs", "1",
                 "--set", "adaptation.closed_loop_row=true", "--set", "closed_loop.backend=buffer",
                 "--out", str(out)]) == 0
    rows = {(r["reference"], r["controller"]): r for r in json.loads((out / "closed_loop.json").read_text())["rows"]}
    for ref in ("circle", "lemniscate"):
        row = rows[(ref, "flat-adaptive")]
        assert np.isfinite(row["error_mean"]) and row["n_seeds"] == 1 and row["diverged"] == 0
        assert (ref, "flat-learned") in rows
