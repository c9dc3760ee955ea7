"""Guard rails: non-finite values, saturations, singular references, angles (the findings of the guard-rails work)."""

import json

import numpy as np
import pytest

from flatres.angles import wrap
from flatres.cli import main
from flatres.config import ReferenceConfig, SensorFault
from flatres.errors import NonFiniteError
from flatres.experiments.closed_loop import run_closed_loop, run_flat, run_nmpc
from flatres.flatmap import compose
from flatres.plugins import get_system

DROP = '[{"name": "polynomial", "period": 2.0, "params": {"c2_4": -1.5}}]'


@pytest.fixture(scope="module")
def quad():
    plugin = get_system("quad2d")
    cfg = plugin.config("paper")
    return plugin, cfg, plugin.build(cfg)


def _start(system, fm, ref):
    xp0, up0 = system.pf_to_plant()(*fm.flat(ref.jet(0.0, system.r)[0]))
    return np.asarray(xp0).ravel(), np.asarray(up0).ravel()


def test_one_nan_sample_raises_naming_the_step_and_is_never_clipped(quad):
    """One NaN measurement at step 100 of the quad2d closed loop raises FloatingPointError naming step 100
    (before: clipped by fmin/fmax to thrust 0, torque −0.5 for the rest of the run, 0 saturations)."""
    plugin, cfg, system = quad
    true = plugin.true_residual(cfg)
    ref = plugin.reference(ReferenceConfig(name="circle", period=14.0, duration=2.0), cfg)
    fm = compose(system, true)
    x0, _ = _start(system, fm, ref)
    theta = system.plant_state_names.index("theta")

    def nan_at_100(k, meas):
        if k == 100:
            meas[theta] = np.nan
        return meas

    for backend in ("c", "buffer"):
        with pytest.raises(FloatingPointError, match=r"step 100 \(t = 1\.0000 s\).*measurement theta = nan"):
            run_flat(system, true, true, ref, cfg.closed_loop, x0, 0, backend=backend, plant=plugin.true_plant(cfg),
                     sensor=nan_at_100)
    hold = cfg.closed_loop.model_copy(update={"on_nonfinite": "hold"})
    run, _ = run_flat(system, true, true, ref, hold, x0, 0, plant=plugin.true_plant(cfg), sensor=nan_at_100)
    assert run.nonfinite_events == 1 and run.error < 5e-3 and run.saturations == 0
    assert np.all(np.isfinite(run.inputs))
    # the NMPC refuses the same sample, or holds its plan
    with pytest.raises(NonFiniteError, match="step 100.*NMPC: non-finite measurement theta = nan"):
        run_nmpc(system, true, true, ref, cfg.closed_loop, x0, _start(system, fm, ref)[1], 0,
                 plant=plugin.true_plant(cfg), sensor=nan_at_100)


def test_hold_is_recorded_as_nonfinite_events_in_the_closed_loop_json(quad, tmp_path):
    plugin, cfg, system = quad
    cl = cfg.closed_loop.model_copy(update={"on_nonfinite": "hold",
                                            "sensor_faults": [SensorFault(step=100, state="theta")]})
    small = cfg.model_copy(update={
        "data": cfg.data.model_copy(update={"n_trajectories": 40}),
        "train": cfg.train.model_copy(update={"epochs": 1}),
        "references": [r.model_copy(update={"duration": 1.5}) for r in cfg.references],
        "closed_loop": cl})
    run_closed_loop("quad2d", small, 1, 0, tmp_path, jobs=1)
    res = json.loads((tmp_path / "closed_loop.json").read_text())
    events = {(r["reference"], r["controller"]): r["nonfinite_events"] for r in res["rows"]}
    # the paper's design (flat-learned, flat-nominal) and the LQG design beside it (flat-lqg)
    assert events == {(ref, c): 1 for ref in ("circle", "lemniscate") for c in ("flat-learned", "flat-nominal",
                                                                                 "flat-lqg")}
    assert "non-finite events" in (tmp_path / "closed_loop.md").read_text()


def test_saturation_counts_every_kind_of_clipping(quad):
    """Commands beyond the limits and noise pushed past them both count; a NaN is a status, not a saturation."""
    from flatres.control.flat import FlatnessController
    from flatres.experiments.closed_loop import flat_design

    plugin, cfg, system = quad
    cl = cfg.closed_loop.model_copy(update={"flat_state": "forward-map"})
    ctrl = FlatnessController(system, None, flat_design(system, cl, kind="paper"), "forward-map", "buffer")
    ref = plugin.references(cfg)[0]
    jet = ref.jet(0.0, system.r)[0]
    ctrl.reset(jet)
    meas = np.zeros(6)
    meas[0] = -50.0  # 50 m beside the reference: the torque command exceeds 0.5 N m
    u = ctrl(meas, jet)
    assert ctrl.last_clipped and ctrl.saturations == 1 and abs(u[1]) == 0.5
    with pytest.raises(NonFiniteError, match="measurement px = nan"):
        ctrl(np.r_[np.nan, np.zeros(5)], jet)
    assert ctrl.saturations == 1


def test_flat_maps_refuse_nonfinite_inputs_naming_the_entry(quad):
    plugin, cfg, system = quad
    fm = compose(system, plugin.true_residual(cfg))
    jet = plugin.references(cfg)[0].jet(0.5, system.r)
    jet[0, 5] = np.inf
    with pytest.raises(NonFiniteError, match=r"entry py\^\(2\) of point 0 is inf"):
        fm.state_and_input(jet)
    with pytest.raises(NonFiniteError, match="entry theta of point 0 is nan"):
        fm.jet_of_state(np.r_[np.zeros(5), np.nan, 0, 0])


@pytest.mark.parametrize("sets, condition, t_first", [
    (["--set", f"references={DROP}"], "branch-jump", 0.719),
    (["--set", "references.1.period=5"], "input-bounds", 0.0),
])
def test_quad2d_singular_and_infeasible_references_are_refused(sets, condition, t_first, capsys):
    """A drop accelerating downward faster than g (the thrust passes through 0 and θ jumps by π) and the
    lemniscate at a period of 5 s (torque beyond ±0.5 N m) are refused with exit code 3, naming the time."""
    code = main(["check", "quad2d", "--references", *sets])
    out = capsys.readouterr().out
    assert code == 3
    assert f"{condition} from t = {t_first:.3f}" in out
    if condition == "branch-jump":
        assert "theta jumps by 3.142" in out and "nearest declared singular set: F = 0" in out


def test_unicycle_line_through_rest_is_refused_by_the_framework(capsys):
    line = '[{"name": "line", "period": 4.0, "params": {"v0": 1.0, "accel": -0.5}}]'
    code = main(["check", "unicycle", "--references", "--set", f"references={line}"])
    out = capsys.readouterr().out
    assert code == 3 and "singular-set from t = 1.80" in out and "v = 0" in out


def test_default_references_are_admitted(capsys):
    for name in ("quad2d", "unicycle", "manipulator"):
        assert main(["check", name, "--references"]) == 0, capsys.readouterr().out


def test_unicycle_nmpc_tracks_the_heading_across_pi_without_a_2pi_spike():
    """The unrotated circle: the plant's heading winds from π/2 through π; the NMPC's heading reference is
    unwrapped onto the plant's branch and its cost is periodic, so the heading error stays small throughout."""
    plugin = get_system("unicycle")
    cfg = plugin.config()
    system = plugin.build(cfg)
    true = plugin.true_residual(cfg)
    ref = plugin.reference(ReferenceConfig(name="circle", period=7.0, duration=3.0), cfg)
    fm = compose(system, true)
    x0, u0 = _start(system, fm, ref)
    assert abs(x0[3] - np.pi / 2) < 1e-9
    cl = cfg.closed_loop.model_copy(update={"meas_noise_std": [], "input_noise_std": []})
    run = run_nmpc(system, true, true, ref, cl, x0, u0, 0, plant=plugin.true_plant(cfg))
    t = cl.dt * np.arange(run.states.shape[0])
    th_ref = fm.along(ref, t, start=np.r_[x0])[0][:, 3]
    assert run.states[:, 3].max() > np.pi + 0.5  # it did cross π
    assert np.max(np.abs(run.states[:, 3] - th_ref)) < 0.05  # no 2π offset, no spike
    assert run.error < 2e-3 and run.solver_failures == 0


def test_wrap_and_unwrap():
    from flatres.angles import unwrap

    P = np.array([2 * np.pi, 0.0])
    assert np.allclose(wrap(np.array([[3 * np.pi, 3 * np.pi]]), P), [[-np.pi, 3 * np.pi]])
    X = np.c_[np.angle(np.exp(1j * np.linspace(0, 10, 200))), np.linspace(0, 10, 200)]
    U = unwrap(X, P, start=np.array([2 * np.pi, 0.0]))
    assert np.allclose(U[:, 0], np.linspace(0, 10, 200) + 2 * np.pi) and np.allclose(U[:, 1], X[:, 1])


@pytest.mark.parametrize("name", ["unicycle", "testbike"])
@pytest.mark.parametrize("source", ["observer", "forward-map"])
def test_closed_loop_tracks_a_heading_through_pi_with_a_learned_block_reading_it(name, source):
    """Plant f̄ + Δ̂ and controller model f̄ + Δ̂, with Δ̂ a random network reading the heading through (cos, sin):
    the flatness controller tracks the circle through θ = π (no noise) to 1e-4 m, from both flat-state sources."""
    from .conftest import random_residual

    plugin = get_system(name)
    cfg = plugin.config()
    system = plugin.build(cfg)
    res = random_residual(system, seed=3, scale=0.05)
    assert res.periodic  # the heading enters through features
    ref = next(r for r in plugin.references(cfg) if r.name == "circle")
    cl = cfg.closed_loop.model_copy(update={"meas_noise_std": [], "input_noise_std": [], "flat_state": source})
    fm = compose(system, res)
    x0, _ = _start(system, fm, ref)
    run, _ = run_flat(system, res, res, ref, cl, x0, 0, backend="buffer")
    th = system.plant_state_names.index("theta")
    assert run.states[:, th].max() - run.states[:, th].min() > 2 * np.pi - 0.1  # a full turn, through π
    assert run.error < 1e-4 and run.saturations == 0


def test_open_loop_table_counts_rollouts_that_diverged_before_a_horizon():
    """A non-finite e(T) (the rollout diverged before T) is counted in the table, never printed as nan."""
    from flatres.experiments.report import _horizon_cell

    assert _horizon_cell(np.array([np.nan])) == "diverged"
    assert _horizon_cell(np.array([np.nan, np.inf])) == "diverged (2 of 2)"
    cell = _horizon_cell(np.array([1.0, 3.0, np.nan]))
    assert cell.startswith("2 ± ") and cell.endswith("(1 of 3 diverged)") and "nan" not in cell
    assert _horizon_cell(np.array([])) == ""


def test_a_diverged_error_is_null_in_the_results_json_and_nan_when_read_back():
    """The results' JSON has no NaN literal (which strict JSON readers refuse): a diverged error is ``null``."""
    import json

    from flatres.experiments.closed_loop import ClosedLoopRow, TimingStats
    from flatres.experiments.results import OpenLoopRow

    row = OpenLoopRow(reference="sines", model="learned", error_mean=np.nan, error_std=0.1, n_seeds=2,
                      errors=[1.0, np.inf], saturations=0, errors_at={"2": [np.nan, 3.0]})
    text = json.dumps(row.model_dump(mode="json"), allow_nan=False)   # raises if a NaN were left
    assert json.loads(text)["errors_at"] == {"2": [None, 3.0]} and json.loads(text)["error_mean"] is None
    back = OpenLoopRow.model_validate_json(text)
    assert np.isnan(back.error_mean) and back.errors[0] == 1.0 and np.isnan(back.errors[1])
    assert np.isnan(back.errors_at["2"][0]) and back.errors_at["2"][1] == 3.0
    t = TimingStats(median=1e-6, p95=2e-6, mean=1e-6, std=0.0)
    cl = ClosedLoopRow(reference="circle", controller="nmpc", error_mean=np.nan, error_std=np.nan, n_seeds=1,
                       errors=[np.nan], time_per_update_s=t, saturations=0)
    assert json.loads(json.dumps(cl.model_dump(mode="json"), allow_nan=False))["errors"] == [None]


def test_a_diverging_closed_loop_is_reported_in_its_row_and_the_others_go_on():
    """A plant state that becomes non-finite raises :class:`DivergedError` with what was simulated up to then; the
    experiment keeps it as the seed's run (error null in the JSON, the time in ``diverged_at_s``), and the table
    counts it instead of printing nan."""
    import casadi as ca

    from flatres.errors import DivergedError
    from flatres.experiments.closed_loop import ClosedLoopResults, _row, simulate_closed_loop
    from flatres.experiments.report import closed_loop_markdown
    from flatres.plugins import get_system

    plugin = get_system("quad2d")
    cfg = plugin.config()
    system = plugin.build(cfg)
    ref = plugin.references(cfg)[0]
    x, u = ca.SX.sym("x", 6), ca.SX.sym("u", 2)
    blow_up = ca.Function("blow_up", [x, u], [1e3 * x**2 + 0 * ca.sum1(u)])   # ẋ = 1000 x²: finite escape time
    hover = np.array([9.81 * 0.5, 0.0])
    with pytest.raises(DivergedError) as e:
        simulate_closed_loop(system, None, lambda meas, arg: hover, [None] * 1400, ref, 0.01, np.ones(6),
                             plant=blow_up)
    run = e.value.run
    assert e.value.t is not None and 0 < e.value.t < 1 and run.diverged_at == e.value.t
    assert np.isnan(run.error) and np.all(np.isfinite(run.path)) and run.path.shape[1] == 2
    ok = (0.002, np.zeros((3, 2)).tolist(), [1000, 1200], 0, None, "", 0, None, None)
    gone = (run.error, None, run.times_ns.tolist(), run.saturations, None, "", 0, None, run.diverged_at)
    row = _row("circle", "flat-nominal", [ok, gone], "buffer")
    assert row.diverged == 1 and row.diverged_at_s == [e.value.t] and np.isnan(row.error_mean)
    res = ClosedLoopResults(system="quad2d", config=cfg, seeds=[0, 1], nmpc_seeds=[], flat_output=["px", "py"],
                            flat_output_units=["m", "m"], rows=[row], true_model_rows=[], command="test")
    md = closed_loop_markdown(res)
    line = [ln for ln in md.splitlines() if ln.startswith("| circle | flat-nominal")][0]
    assert "0.002 (1 of 2 diverged)" in line and "nan" not in line
    assert f"circle/flat-nominal: 1 of 2 seeds, at t = {e.value.t:.2f} s" in md
    assert json.loads(json.dumps(res.model_dump(mode="json"), allow_nan=False))["rows"][0]["errors"][1] is None
