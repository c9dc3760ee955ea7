"""quad3d end to end on RotorPy at a tiny size: flights recorded to a file, `flatres train quad3d --data FILE`, the
open loop and the closed loop of flat-learned against RotorPy's SE3Control, on the same plant."""

import json

import numpy as np
import pytest

pytest.importorskip("rotorpy")

from flatres.checkpoints import load_checkpoint  # noqa: E402
from flatres.cli import main  # noqa: E402
from flatres.data import Dataset  # noqa: E402
from flatres.experiments.closed_loop import flat_design, run_baseline, run_flat  # noqa: E402
from flatres.experiments.open_loop import evaluate_open_loop  # noqa: E402
from flatres.flatmap import compose  # noqa: E402
from flatres.plugins import get_system, real_plant  # noqa: E402


def test_quad3d_data_training_open_and_closed_loop_on_rotorpy(tmp_path, capsys):
    from flatres_quad3d.rotorpy_plant import collect_flights

    plugin = get_system("quad3d")
    cfg = plugin.config()
    system = plugin.build(cfg)
    plant = real_plant(plugin, cfg, "the test")
    # data as a user records it: SE3Control flying min-snap trajectories, saved to a file
    data = collect_flights(plant, 6, 4.0, seed=0, noise_std=1e-3)
    assert data.x.shape == (6, 401, 12) and data.u.shape == (6, 400, 4)
    path = data.save(tmp_path / "flights.npz")
    assert Dataset.load(path, system).n_transitions == 2400
    # trained from the file by the command line
    out = tmp_path / "model.pt"
    main(["train", "quad3d", "--data", str(path), "--epochs", "30", "--out", str(out), "--quiet"])
    summary = json.loads(capsys.readouterr().out)
    assert cfg.train.augment == 3  # every flight also rotated about the vertical three times (the yaw symmetry)
    assert summary["n_train"] + summary["n_val"] == 2400 * (1 + cfg.train.augment)
    res, _ = load_checkpoint(out)
    fm, nominal = compose(system, res), compose(system, None)
    circle = plugin.references(cfg)[0]
    # the open loop over its first 0.5 s (the configuration states 1 s): the drag is learned from the flights
    from dataclasses import replace

    short = replace(circle, duration=0.5, _jets={})
    ol_nom = evaluate_open_loop(system, nominal, None, short, 0.01, plant=plant.with_conditions({}, seed=0))
    ol_lrn = evaluate_open_loop(system, fm, None, short, 0.01, plant=plant.with_conditions({}, seed=0))
    assert np.isfinite(ol_lrn.error) and ol_lrn.error < ol_nom.error
    # the closed loop over 1 s: the flatness controller with the learned model against SE3Control
    ref = replace(circle, duration=1.0, _jets={})
    cl = cfg.closed_loop
    xp0, _ = system.pf_to_plant()(*nominal.flat(ref.jet(0.0, system.r)[0]))
    x0 = np.asarray(xp0).ravel()
    design = flat_design(system, cl, residual=res, references=[ref], flat_map=fm)
    assert design.info["bandwidth"] <= cl.bandwidth_max
    flat, _ = run_flat(system, res, None, ref, cl, x0, 0, plant=plant.with_conditions({}, seed=0), flat_map=fm,
                       design=design)
    se3 = run_baseline(system, plugin.baseline_controllers(cfg)["se3"], ref, cl, x0, 0,
                       plant=plant.with_conditions({}, seed=0))
    assert np.isfinite(flat.error) and np.isfinite(se3.error)
    assert flat.saturations == 0 and flat.error < se3.error
    assert se3.error < 0.2  # SE3Control flies it too (it is a real controller, not a strawman)


def test_the_yaw_symmetry_holds_on_rotorpy():
    """``flatres check quad3d``'s symmetry lines: a flight rotated about the vertical is a RotorPy flight, to the
    accuracy of its solve_ivp."""
    from flatres.cli.check import SYMMETRY_TOL_PLANT, _check_symmetries

    plugin = get_system("quad3d")
    cfg = plugin.config()
    report, ok = _check_symmetries(plugin, cfg, plugin.build(cfg), seed=0)
    assert ok, report
    line = next(ln for ln in report.splitlines() if ln.strip().startswith("yaw"))
    gap = float(line.split("real plant")[1].split()[0])
    assert 0 < gap < SYMMETRY_TOL_PLANT
