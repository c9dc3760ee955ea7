"""Honest baselines: the strong NMPC, the structure-agnostic model, a disturbance beyond Definition 1."""

import json

import numpy as np
import pytest

import flatres
from flatres.baselines import AgnosticResidual
from flatres.cli import main
from flatres.experiments.closed_loop import run_flat, run_nmpc, with_strong_nmpc
from flatres.flatmap import NotFlatError


def _strong(ex):
    cfg = with_strong_nmpc(ex.model, ex.config, ex.references())
    return cfg.closed_loop.model_copy(update={"nmpc": cfg.closed_loop.nmpc_strong}), cfg.closed_loop


def _start(ex, ref):
    fm = ex.compose(ex.true_residual)
    xp0, up0 = ex.model.pf_to_plant()(*fm.flat(ref.jet(0.0, ex.model.r)[0]))
    return np.asarray(xp0).ravel(), np.asarray(up0).ravel()


def test_strong_nmpc_with_the_true_model_beats_the_papers_on_quad2d_paper_text():
    """paper-text circle, true model, the configuration's noise: the paper's NMPC (R on the raw thrust) tracks at
    about 0.0156 m; the strong one (input cost relative to the flat feed-forward, 2 s horizon) at ≤ 0.005 m."""
    ex = flatres.system("quad2d", config="paper-text")
    strong, cl = _strong(ex)
    assert strong.nmpc.input_reference and strong.nmpc.warm_start == "flat"
    assert strong.nmpc.horizon * strong.nmpc.dt == pytest.approx(2.0)
    ref = ex.reference("circle")
    x0, u0 = _start(ex, ref)
    run = run_nmpc(ex.model, ex.true_residual, ex.true_residual, ref, strong, x0, u0, 0, plant=ex.true_plant())
    assert run.error <= 0.005 and run.solver_failures == 0
    flat, _ = run_flat(ex.model, ex.true_residual, ex.true_residual, ref, cl, x0, 0, plant=ex.true_plant())
    assert run.error <= flat.error  # at least as accurate as the flatness controller with the true model


def test_strong_nmpc_tracks_the_test_bicycle_on_default_settings():
    """The test-local bicycle has no hand-tuned strong NMPC: the derived defaults track a circle of radius 2 m
    with a period of 12 s to 0.01 m (the paper-style defaults of 20 steps of 10 ms tracked a bicycle at 0.30 m)."""
    ex = flatres.system("testbike")
    strong, _ = _strong(ex)
    ref = ex.reference("circle")
    x0, u0 = _start(ex, ref)
    run = run_nmpc(ex.model, ex.true_residual, ex.true_residual, ref, strong, x0, u0, 0, plant=ex.true_plant())
    assert run.error <= 0.01 and run.solver_failures == 0


def test_body_drag_is_simulated_but_has_no_flat_map_and_the_agnostic_model_drives_only_the_nmpc():
    ex = flatres.system("quad2d", config="body-drag", overrides={"data.n_trajectories": 60, "train.epochs": 1})
    true = ex.true_residual
    assert not true.structure.lower_triangular
    with pytest.raises(NotFlatError, match="not lower-triangular .*Δ_2 reads x_2, x_3"):
        ex.compose(true)
    assert all(r.ok for r in ex.check_references())  # admission uses the nominal map only
    ag = AgnosticResidual(ex.model, [2], [8], "tanh")
    with pytest.raises(NotFlatError, match="every plant state and input"):
        ex.compose(ag)
    with pytest.raises(ValueError, match="must be lower-triangular"):
        flatres.NeuralResidual(true.structure, 2)
    strong, _ = _strong(ex)
    ref = ex.reference("circle")
    ref = type(ref)(ref.name, ref.m, 1.0, ref.expr, ref.description)
    x0, u0 = _start(flatres.system("quad2d"), ref)
    run = run_nmpc(ex.model, ag, true, ref, strong, x0, u0, 0, plant=ex.true_plant())
    assert np.isfinite(run.error) and run.solver_failures == 0


def test_baselines_part_at_a_small_size(tmp_path, capsys):
    out = tmp_path / "b"
    assert main(["reproduce", "quad2d", "--config", "body-drag", "--part", "baselines", "--seeds", "1",
                 "--n-trajectories", "80", "--epochs", "1", "--duration", "1", "--jobs", "1", "--out", str(out)]) == 0
    res = json.loads((out / "baselines.json").read_text())
    assert res["true_lower_triangular"] is False
    got = {(r["quantity"], r["model"], r["controller"]) for r in res["rows"]}
    for model in ("nominal", "lower-triangular", "agnostic", "true"):
        assert ("one-step error", model, "") in got
    assert ("closed-loop error", "agnostic", "strong NMPC") in got
    assert ("closed-loop error", "lower-triangular", "flatness controller") in got
    one = {r["model"]: r["mean"] for r in res["rows"] if r["quantity"] == "one-step error"}
    assert one["true"] < 1e-9 < one["lower-triangular"] < one["nominal"]
    assert (out / "baselines.png").read_bytes()[:4] == b"\x89PNG"
