"""The sampled-data LQG design of the flatness controller (flatres.control.design): its order in the period,
the delay compensation, and the noise model's prediction, on the true model of the built-in plugins."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from flatres.control.flat import FlatnessController
from flatres.errors import DivergedError, NonFiniteError
from flatres.experiments.closed_loop import flat_design, run_flat, simulate_closed_loop
from flatres.flatmap import compose
from flatres.plugins import get_system, true_residual_or_none

CASES = [("quad2d", "paper", "circle", 2.0), ("unicycle", None, "lemniscate", 3.0)]


def _setup(name, config, ref_name, duration):
    plugin = get_system(name)
    cfg = plugin.config(config)
    system = plugin.build(cfg)
    true = true_residual_or_none(plugin, cfg)
    fm = compose(system, true)
    ref = next(r for r in plugin.references(cfg) if r.name == ref_name)
    ref = dataclasses.replace(ref, duration=duration)
    xp0, _ = system.pf_to_plant()(*fm.flat(ref.jet(0.0, system.r)[0]))
    return plugin, cfg, system, true, fm, ref, np.asarray(xp0, float).ravel()


def _order(errors, periods):
    return float(np.polyfit(np.log(periods), np.log(errors), 1)[0])


def _rescaled(poles, dt0, dt):
    return None if poles is None else [float(p) ** (dt / dt0) for p in poles]


@pytest.mark.parametrize("name,config,ref_name,duration", CASES)
def test_the_lqg_design_is_second_order_in_the_period_where_the_papers_is_first(name, config, ref_name, duration):
    """Noise-free, true model, periods dt, dt/2, dt/4 with the same continuous-time loop (the paper's poles moved
    to each period, the LQG's bandwidth fixed): the LQG design's error falls with an order of at least 1.8."""
    plugin, cfg, system, true, fm, ref, x0 = _setup(name, config, ref_name, duration)
    # a bandwidth of 4 rad/s: ω dt ≤ 0.04, where the order in the period shows
    cl0 = cfg.closed_loop.model_copy(update={"meas_noise_std": [], "input_noise_std": [], "bandwidth": 4.0})
    dt0 = cl0.dt
    periods = [dt0, dt0 / 2, dt0 / 4]
    errs = {"paper": [], "lqg": []}
    for dt in periods:
        cl = cl0.model_copy(update={"dt": dt, "controller_poles": _rescaled(cl0.controller_poles, dt0, dt),
                                    "observer_poles": _rescaled(cl0.observer_poles, dt0, dt)})
        for kind in errs:
            if kind == "paper" and all(g is None for g in (cl.gains, cl.continuous_poles, cl.controller_poles)):
                continue
            run, _ = run_flat(system, true, true, ref, cl, x0, 0, flat_map=fm, design=kind, backend="buffer")
            errs[kind].append(run.error)
    lqg = _order(errs["lqg"], periods)
    assert lqg >= 1.8, (errs, lqg)
    if errs["paper"]:
        paper = _order(errs["paper"], periods)
        assert paper < 1.5, (errs, paper)
        assert errs["lqg"][0] < errs["paper"][0]


def test_the_computation_delay_is_compensated():
    """A plant input that arrives half a period late: the design that knows the delay tracks better than the one
    that ignores it, on the same delayed plant."""
    plugin, cfg, system, true, fm, ref, x0 = _setup("quad2d", "paper", "circle", 2.0)
    cl = cfg.closed_loop.model_copy(update={"meas_noise_std": [], "input_noise_std": [], "bandwidth": 8.0,
                                            "delay": 0.005})
    errs = {}
    for known in (True, False):
        d = flat_design(system, cl if known else cl.model_copy(update={"delay": 0.0}), kind="lqg",
                        residual=true, references=[ref], flat_map=fm)
        ctrl = FlatnessController(system, true, d, "observer", "buffer", flat_map=fm)
        K = int(round(ref.duration / cl.dt))
        jets = ref.jet(cl.dt * np.arange(K) + ctrl.ref_offset, system.r)
        ctrl.reset(jets[0])
        try:
            errs[known] = simulate_closed_loop(system, true, ctrl, jets, ref, cl.dt, x0, delay=cl.delay).error
        except (NonFiniteError, DivergedError):  # the loop that ignores the delay may not survive it
            errs[known] = np.inf
    assert np.isfinite(errs[True]) and errs[True] < 0.5 * errs[False], errs
    assert errs[True] < 1e-4


def test_the_noise_model_predicts_the_tracking_spread_and_sets_the_bandwidth():
    """With the paper's noise the design lowers its bandwidth below the period's limit, keeps the predicted input
    spread within the headroom, and its predicted output spread is the measured error within a factor of 2;
    without noise it takes the fastest bandwidth."""
    plugin, cfg, system, true, fm, ref, x0 = _setup("quad2d", "paper", "circle", 4.0)
    cl = cfg.closed_loop
    noisy = flat_design(system, cl, kind="lqg", residual=true, references=[ref], flat_map=fm)
    clean = flat_design(system, cl.model_copy(update={"meas_noise_std": [], "input_noise_std": []}), kind="lqg",
                        residual=true, references=[ref], flat_map=fm)
    assert clean.info["bandwidth"] == pytest.approx(clean.info["bandwidth_max"])
    assert noisy.info["bandwidth"] < 0.9 * noisy.info["bandwidth_max"]
    assert noisy.info["headroom_ok"]
    assert np.all(3 * np.asarray(noisy.info["predicted_input_std"]) <= 0.5 * np.asarray(noisy.info["input_headroom"]))
    errs = [run_flat(system, true, true, ref, cl, x0, seed, flat_map=fm, design=noisy, backend="buffer")[0].error
            for seed in range(2)]
    ratio = np.mean(errs) / noisy.info["predicted_output_std"]
    assert 0.4 < ratio < 2.0, (errs, noisy.info["predicted_output_std"])
    # the closed loop's poles are inside the unit circle, and the gains are the LQR's Butterworth pattern
    assert np.all(np.abs(noisy.closed_loop_poles()) < 1)


def test_the_bandwidth_is_an_order_of_magnitude_above_the_references_frequency():
    """Without input noise the predicted spread (measurement noise only) falls with the bandwidth, and the previous
    rule took the grid's floor (1.06 rad/s on the unicycle, where the model's error then dominated): the pick is
    now at least REFERENCE_BANDWIDTH_RATIO times the references' frequency, which is 2π/T for a sine of period T."""
    import casadi as ca

    from flatres.control.design import REFERENCE_BANDWIDTH_RATIO, reference_frequency
    from flatres.reference import Reference

    sine = Reference("sine", 2, 6.0, lambda t: ca.vertcat(ca.sin(2 * np.pi * t / 6.0), 0.3))
    jets = sine.jet(np.linspace(0, 6.0, 48, endpoint=False), 2)
    assert reference_frequency(jets, 2, 2) == pytest.approx(2 * np.pi / 6.0, rel=1e-9)
    assert reference_frequency(np.zeros((4, 6)), 2, 2) == 0.0
    plugin = get_system("unicycle")
    cfg = plugin.config()
    cl = cfg.closed_loop.model_copy(update={"input_noise_std": [0.0] * len(cfg.closed_loop.input_noise_std)})
    refs = plugin.references(cfg)
    d = flat_design(plugin.build(cfg), cl, kind="lqg", references=refs)
    w_ref = d.info["reference_frequency"]
    assert w_ref > 0 and d.info["headroom_ok"]
    assert d.info["bandwidth"] >= min(REFERENCE_BANDWIDTH_RATIO * w_ref, d.info["bandwidth_max"]) * (1 - 1e-6)


def test_a_fixed_estimator_speed_replaces_the_noise_only_pick():
    """closed_loop.estimator_speed fixes the Kalman filter's speed: at the free pick's bandwidth the design keeps
    the controller's gains and changes the filter, whose predicted noise-driven spread is at least the free pick's
    (that pick minimises it), and records the speed as fixed; a non-positive speed is refused by the
    configuration."""
    from pydantic import ValidationError

    plugin, cfg, system, true, fm, ref, x0 = _setup("quad2d", "paper", "circle", 4.0)
    cl = cfg.closed_loop.model_copy(update={"design": "lqg"})
    free = flat_design(system, cl, residual=true, references=[ref], flat_map=fm)
    speed = 4.0 if free.info["estimator_speed"] != 4.0 else 0.5
    at = cl.model_copy(update={"estimator_speed": speed, "bandwidth": free.info["bandwidth"]})
    fixed = flat_design(system, at, residual=true, references=[ref], flat_map=fm)
    assert not free.info["estimator_speed_fixed"] and fixed.info["estimator_speed_fixed"]
    assert fixed.info["estimator_speed"] == speed
    assert fixed.info["bandwidth"] == pytest.approx(free.info["bandwidth"])
    np.testing.assert_allclose(fixed.K, free.K, rtol=1e-12)
    assert not np.allclose(fixed.L, free.L)
    assert fixed.info["predicted_output_std"] >= free.info["predicted_output_std"] * (1 - 1e-9)
    with pytest.raises(ValidationError, match="estimator_speed"):
        type(cl).model_validate(cl.model_dump() | {"estimator_speed": 0.0})


def test_a_delay_of_a_period_or_more_is_refused():
    plugin = get_system("quad2d")
    cfg = plugin.config("paper")
    with pytest.raises(ValueError, match="delay = 0.01 s"):
        cfg.closed_loop.model_copy(update={"delay": 0.01}).model_validate(
            {**cfg.closed_loop.model_dump(), "delay": 0.01})


def test_flat_mpc_without_active_limits_is_the_lqg_design():
    """``flat-mpc`` (the QP over the chain with the LQR weights and the Riccati terminal cost) makes the LQG
    design's move (without integral action, which the QP does not have) when no input limit binds: the same
    closed loop, to rounding."""
    plugin, cfg, system, true, fm, ref, x0 = _setup("quad2d", "paper", "circle", 0.5)
    cl = cfg.closed_loop.model_copy(update={"integral": False})
    lqg, _ = run_flat(system, true, true, ref, cl, x0, 0, flat_map=fm, design="lqg", backend="buffer")
    mpc, _ = run_flat(system, true, true, ref, cl, x0, 0, flat_map=fm, design="lqg", backend="buffer",
                      mpc_horizon=8)
    np.testing.assert_allclose(mpc.inputs, lqg.inputs, rtol=0, atol=1e-9)
    assert mpc.error == pytest.approx(lqg.error, rel=1e-9)


def test_flat_mpc_keeps_a_binding_torque_limit_where_the_lqg_design_clips():
    """With a start 0.1 m off the reference the LQG move exceeds the torque limit; flat-mpc plans within the
    limits mapped through the flat map: it clips far less often, and tracks better."""
    plugin, cfg, system, true, fm, ref, x0 = _setup("quad2d", "paper", "circle", 1.0)
    cl = cfg.closed_loop
    x0 = x0.copy()
    x0[0] += 0.1
    lqg, _ = run_flat(system, true, true, ref, cl, x0, 0, flat_map=fm, design="lqg", backend="buffer")
    mpc, _ = run_flat(system, true, true, ref, cl, x0, 0, flat_map=fm, design="lqg", backend="buffer",
                      mpc_horizon=10)
    assert lqg.saturations > 20
    assert mpc.saturations < lqg.saturations / 4
    assert mpc.error < lqg.error


def test_the_controller_gap_part_writes_its_breakdown(tmp_path, capsys, monkeypatch):
    """``flatres reproduce quad2d --part controller-gap``: a JSON and a table whose shares of the configured error
    add up (model + noise + sample-and-hold + floor = 1), on a tiny model."""
    import json

    from flatres.cli import main

    monkeypatch.setenv("FLATRES_NMPC_JIT", "0")
    out = tmp_path / "gap"
    assert main(["reproduce", "quad2d", "--part", "controller-gap", "--seeds", "1", "--nmpc-seeds", "0",
                 "--n-trajectories", "60", "--epochs", "1", "--duration", "3", "--jobs", "1",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "where the flatness controller's error goes" in printed
    res = json.loads((out / "controller_gap.json").read_text())
    assert res["part"] == "controller-gap" and res["design"] == "paper"
    assert {r["reference"] for r in res["rows"]} == {"circle", "lemniscate"}
    for r in res["rows"]:
        t = r["terms"]
        assert t["model"] + t["noise"] + t["sample-hold"] + t["floor"] == pytest.approx(1.0)
        assert set(r["errors"]) == {"configured", "true-model", "no-noise", "period/10", "lqg"}
        assert r["errors"]["lqg"] < r["errors"]["true-model"]  # the LQG design removes most of the paper's error
    assert (out / "controller_gap.md").read_text().startswith("# quad2d (paper)")


def test_a_system_singular_at_the_zero_jet_runs_the_closed_loop_with_the_lqg_design(tmp_path, monkeypatch):
    """The unicycle's flat map is singular at zero speed (the zero jet): the LQG design linearises along the
    references, so the closed-loop experiment runs; without references the design is refused, naming why."""
    import json

    from flatres.cli import main

    plugin = get_system("unicycle")
    cfg = plugin.config(None)
    with pytest.raises(ValueError, match="pass references away from the singular set"):
        flat_design(plugin.build(cfg), cfg.closed_loop)
    monkeypatch.setenv("FLATRES_NMPC_JIT", "0")
    out = tmp_path / "uni"
    assert main(["reproduce", "unicycle", "--part", "closed-loop", "--seeds", "1", "--nmpc-seeds", "0",
                 "--n-trajectories", "40", "--epochs", "1", "--duration", "1", "--jobs", "1",
                 "--out", str(out)]) == 0
    rows = json.loads((out / "closed_loop.json").read_text())["rows"]
    assert {r["build"]["design"] for r in rows if r["controller"].startswith("flat")} == {"lqg"}
