"""The Python API and what it shares with the command line: threads, checks of its arguments, one flat map per
model, plans, and the registry-wide composer checks at other scales (issue 17, §2, §3, §4, §6)."""

from __future__ import annotations

import inspect
import json
import types

import numpy as np
import pytest
import torch

import flatres
from flatres.cli import main
from flatres.plugins import get_system
from flatres.testing.registry_checks import (
    composer_vs_finite_differences,
    coordinate_scales,
    relative_residual,
    round_trip_against_nominal,
)
from flatres.testing.scaling import ScaledResidual, scaled_box, scaled_reference, scaled_system

from .catalogue import CASES
from .conftest import random_residual


# --------------------------------------------------------------------------- §3: threads
def test_fit_and_reproduce_use_one_thread_and_restore_the_callers_setting(monkeypatch):
    seen = {}

    def fake_train(system, data, structure, config, seed, progress=None):
        seen["fit"] = torch.get_num_threads()
        return types.SimpleNamespace(), None

    def fake_open_loop(name, config, seeds, out, jobs=1, progress=None, admitted=False, threads=None):
        seen["reproduce"] = (torch.get_num_threads(), threads)
        raise RuntimeError("stop here")

    monkeypatch.setattr("flatres.train.train_residual", fake_train)
    monkeypatch.setattr("flatres.admission.admit_experiment", lambda *a, **k: [])
    monkeypatch.setattr("flatres.experiments.reproduce.run_open_loop", fake_open_loop)
    quad = flatres.system("quad2d")
    data = _quad_dataset()
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        quad.fit(data)
        assert seen["fit"] == 1 and torch.get_num_threads() == 2
        quad.fit(data, threads=2)
        assert seen["fit"] == 2
        with pytest.raises(RuntimeError, match="stop here"):
            quad.reproduce("open-loop", seeds=1, out="unused")
        assert seen["reproduce"] == (1, 1) and torch.get_num_threads() == 2  # restored after a failure too
    finally:
        torch.set_num_threads(before)


def _quad_dataset():
    from flatres.data import Dataset

    return Dataset(0.01 * np.arange(3.0), np.zeros((1, 3, 6)), np.zeros((1, 2, 2)),
                   state_names=["px", "py", "vx", "vy", "theta", "omega"], input_names=["F", "tau"])


# --------------------------------------------------------------------------- §4: one-line, typed errors
# (a pydantic model built directly, as PlanRequest(...), says what pydantic says: one error per block)
MY_CASES = [c for c in CASES if c.call is not None and c.error != "ValidationError" and
            (c.id.startswith(("api-", "plan-")) or c.id == "full-turn-not-periodic")]


@pytest.mark.parametrize("case", MY_CASES, ids=[c.id for c in MY_CASES])
def test_the_api_refusals_are_one_line(case, tmp_path, monkeypatch):
    monkeypatch.setenv("FLATRES_NMPC_JIT", "0")
    with pytest.raises(Exception) as info:
        case.call(tmp_path)
    text = str(info.value)
    assert "\n" not in text.strip() and case.fragment in text, text


def test_a_fitted_residual_belongs_to_its_system_configuration_and_parameters():
    quad = flatres.system("quad2d", overrides={"data.n_trajectories": 20, "train.epochs": 1})
    residual, _ = quad.fit(quad.simulate(0))
    assert residual.trained_for == {"system": "quad2d", "config": "paper", "params": dict(quad.config.params)}
    quad.compose(residual)  # its own experiment, and one with other training settings, take it
    quad.with_overrides({"train.epochs": 3}).compose(residual)
    heavy = quad.with_overrides({"params.mass": 3.0})
    with pytest.raises(flatres.errors.UsageError, match=r"trained for params.mass = 1.0, this experiment has "
                                                        r"params.mass = 3.0"):
        heavy.compose(residual)
    with pytest.raises(flatres.errors.UsageError, match="trained for params.mass"):
        heavy.flatness_controller(residual, backend="buffer")
    # a hand-made residual of another structure (no training record) still composes: only m and r must fit
    quad.compose(random_residual(quad.model, seed=0))


# --------------------------------------------------------------------------- §6: one flat map per model
def _count_compose(monkeypatch) -> list:
    import flatres.control.flat as flat
    import flatres.control.nmpc as nmpc
    import flatres.experiments.closed_loop as cl
    import flatres.flatmap as fmod

    calls, real = [], fmod.compose

    def counting(system, residual=None, *a, **k):
        calls.append(residual)
        return real(system, residual, *a, **k)

    for mod in (fmod, flat, nmpc, cl):
        monkeypatch.setattr(mod, "compose", counting)
    return calls


@pytest.mark.parametrize("controller", ["flat", "nmpc"])
def test_a_closed_loop_of_the_api_composes_its_flat_map_once(controller, monkeypatch):
    monkeypatch.setenv("FLATRES_NMPC_JIT", "0")
    quad = flatres.system("quad2d", overrides={"references.0.duration": 0.05})
    true = quad.true_residual
    calls = _count_compose(monkeypatch)
    run = quad.closed_loop(true, controller=controller)
    assert np.isfinite(run.error) and len(calls) == 1 and calls[0] is true


def test_the_closed_loop_seed_job_composes_each_model_once(monkeypatch):
    import flatres.experiments.closed_loop as cl

    monkeypatch.setenv("FLATRES_NMPC_JIT", "0")
    plugin = get_system("quad2d")
    cfg = flatres.system("quad2d", overrides={"references.0.duration": 0.05, "references.1.duration": 0.05}).config
    true = plugin.true_residual(cfg)
    monkeypatch.setattr(cl, "trained_model", lambda *a, **k: (true, None, None))  # the "learned" model: Δ itself
    monkeypatch.setattr(cl, "accept_model", lambda *a, **k: None)
    monkeypatch.setattr(cl, "closed_loop_substeps", lambda *a, **k: 1)  # the plant's stiffness: not under test
    calls = _count_compose(monkeypatch)
    _, out, _ = cl._seed_job(("quad2d", cfg.model_dump_json(), 0, True, "", 1))
    assert set(out) == {"circle", "lemniscate"}
    assert {"flat-learned", "flat-nominal", "nmpc-paper", "true:nmpc-paper", "true:flat"} <= set(out["circle"])
    assert len(calls) == 3  # the learned, the nominal and the true model's, for 2 references and 5 controllers each


def test_a_controller_refuses_a_flat_map_of_another_model():
    from flatres.control.flat import FlatnessController
    from flatres.experiments.closed_loop import flat_design

    quad, uni = flatres.system("quad2d"), flatres.system("unicycle")
    design = flat_design(quad.model, quad.config.closed_loop, kind="paper")
    with pytest.raises(flatres.errors.UsageError, match="the flat map of another model"):
        FlatnessController(quad.model, None, design, backend="buffer", flat_map=uni.compose())
    fm = quad.compose()
    ctrl = FlatnessController(quad.model, None, design, backend="buffer", flat_map=fm)
    assert ctrl.flat_map is fm


def test_controller_size_checks_accept_lists_and_columns():
    quad = flatres.system("quad2d")
    ctrl = quad.flatness_controller(backend="buffer")
    jets = quad.reference().jet(0.01 * np.arange(3), 4)
    ctrl.reset(jets[0])
    x = np.asarray(quad.model.pf_to_plant()(*quad.compose().flat(jets[0]))[0]).ravel()
    a = ctrl(x, jets[1])
    ctrl.reset(jets[0])
    b = ctrl(list(x), jets[1][:, None])  # a list and a column of the right sizes are the same update
    assert np.array_equal(a, b)


# --------------------------------------------------------------------------- §4: plans
def test_a_refused_plan_leaves_no_out_folder(tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["plan", "unicycle", "--from", "px=0,py=0", "--to", "px=1,py=0", "--duration", "3",
                 "--out", str(out)]) == 3
    assert "singular set v = 0" in capsys.readouterr().err and not out.exists()


def test_plan_prints_bounds_and_errors_with_units(tmp_path, capsys):
    assert main(["plan", "quad2d", "--from", "px=0,py=0", "--to", "px=1,py=0", "--duration", "3",
                 "--out", str(tmp_path / "p")]) == 0
    text = capsys.readouterr().out
    assert "bounds [0, 25] N" in text and "bounds > 0 N" in text and "None" not in text, text


def test_planning_pairs_keep_their_plans_inside_the_datas_box():
    from flatres.experiments.planning import _within_data, planning_pairs

    quad = flatres.system("quad2d", overrides={"planning.pairs": 6})
    inside, names = _within_data(quad.plugin, quad.config, quad.model)
    assert names == ["vx", "vy"]  # what the learned Δ̂_2(v) reads, bounded by data.x0_low … x0_high
    pairs = planning_pairs(quad.plugin, quad.config)
    assert len(pairs) == 6 and all(inside(a, b) for a, b in pairs)
    anywhere = planning_pairs(quad.plugin, quad.config, within_data=False)
    assert not all(inside(a, b) for a, b in anywhere)  # the check can fail: the default draw differs


def test_a_learned_plan_outside_its_training_data_is_flagged(tmp_path, capsys):
    from flatres.checkpoints import save_checkpoint

    quad = flatres.system("quad2d", overrides={"data.n_trajectories": 100, "train.epochs": 1})
    residual, report = quad.fit(quad.simulate(0))
    path = tmp_path / "m.pt"
    save_checkpoint(path, residual, system="quad2d", config=quad.config.model_dump(mode="json"), report=report)
    capsys.readouterr()
    # 2 m in 2.5 s: about 1.5 m/s at mid-course, where the data's speeds stay below 0.7 m/s
    assert main(["plan", "quad2d", "--checkpoint", str(path), "--from", "px=-1,py=0", "--to", "px=1,py=0",
                 "--duration", "2.5", "--set", "data.n_trajectories=100", "--set", "train.epochs=1",
                 "--out", str(tmp_path / "p")]) == 0
    err = capsys.readouterr().err
    plan = json.loads((tmp_path / "p" / "plan.json").read_text())
    assert plan["ood_fraction"] > 0.3 and "leaves the learned model's training data" in err, err


# --------------------------------------------------------------------------- §2: other scales
#: unit factors (None: the inputs 100 times smaller, a small-inertia copy) and how many times faster
FACTORS = {"inputs / 100": (None, 1.0), "all × 100": (100.0, 1.0), "all / 100": (0.01, 1.0),
           "100 × faster": (1.0, 100.0)}


def _scaled(plugin, label):
    cfg = plugin.config()
    s, ref, box = plugin.build(cfg), plugin.references(cfg)[0], plugin.check_region(cfg)
    f, c = FACTORS[label]
    factors = {n: 0.01 for n in s.input_names} if f is None else f
    return s, ref, box, scaled_system(s, factors, time_factor=c), \
        scaled_reference(ref, 1.0 if f is None else f, time_factor=c), scaled_box(s, box, factors), factors


@pytest.mark.parametrize("label", list(FACTORS))
@pytest.mark.parametrize("name", ["quad2d", "manipulator"])
def test_the_composer_checks_hold_for_a_system_at_100x_scales(name, label):
    """A system 100 times off the built-ins' (a small-inertia copy: inputs 100 times smaller; every coordinate
    scaled; or 100 times faster) passes the registry-wide composer checks; in other units with the same numbers."""
    s, ref, box, s2, ref2, box2, _ = _scaled(get_system(name), label)
    for check, seed in ((composer_vs_finite_differences, 1), (round_trip_against_nominal, 2)):
        a = check(s, ref, relative_residual(s, box, seed=seed), box).require()
        b = check(s2, ref2, relative_residual(s2, box2, seed=seed), box2).require()
        if FACTORS[label][1] == 1.0:  # a change of units only: the same relative numbers
            assert b.nominal_error == pytest.approx(a.nominal_error, rel=1e-6)
            assert abs(b.error - a.error) < a.tolerance / 10  # both at the level of rounding and truncation


def test_a_fast_system_gets_a_finer_stencil_and_fails_without_it(monkeypatch):
    """The 100 times faster arm (modes of about 1000 rad/s) is resolved by a stencil of 0.15 ms; with the fixed
    25 ms of the slow systems the same correct model fails, so the adaptation is what makes it pass."""
    import flatres.testing.registry_checks as rc

    s, ref, box, s2, ref2, box2, _ = _scaled(get_system("manipulator"), "100 × faster")
    res = relative_residual(s2, box2, seed=1)
    assert rc.stencil_spacing(s2, ref2, res) < rc.stencil_spacing(s, ref, relative_residual(s, box, seed=1)) / 50
    assert rc.composer_vs_finite_differences(s2, ref2, res, box2).ok
    monkeypatch.setattr(rc, "STENCIL_FRACTION", float("inf"))
    assert not rc.composer_vs_finite_differences(s2, ref2, res, box2).ok


def test_an_absolute_threshold_fails_the_small_inertia_copy():
    """The premise of the test above: with the fixed residual of the old tests (0.05 in units of ẋ) and their
    threshold |Δu| / (1 + |u|) > 1e-3, the arm with 100 times smaller inputs "fails" although it is correct."""
    from flatres.flatmap import compose

    _, _, _, s2, ref2, box2, _ = _scaled(get_system("manipulator"), "inputs / 100")
    res = random_residual(s2, seed=1)
    jet = ref2.jet(0.3, s2.r)[0]
    u_hat = np.asarray(compose(s2, res).flat(jet)[1]).ravel()
    u_bar = np.asarray(compose(s2, None).flat(jet)[1]).ravel()
    absolute = np.max(np.abs(u_hat - u_bar) / (1 + np.abs(u_hat)))
    relative = np.max(np.abs(u_hat - u_bar) / (np.abs(u_hat) + 0.1 * coordinate_scales(s2, box2)[s2.n:]))
    assert absolute < 1e-3 < relative


def test_a_scaled_copy_is_the_same_physics_in_other_units():
    """Φ̂'(D jet) = D Φ̂(jet), Ψ̂'(D jet) = E Ψ̂(jet) for the scaled system and residual (Theorem 3 in new units)."""
    from flatres.flatmap import compose
    from flatres.testing.scaling import unit_factors

    plugin = get_system("quad2d")
    cfg = plugin.config()
    s, ref = plugin.build(cfg), plugin.references(cfg)[0]
    factors = {"px": 100.0, "py": 100.0, "vx": 100.0, "vy": 100.0, "F": 1e-2, "Fdot": 1e-2, "Fddot": 1e-2,
               "tau": 0.5}
    s2, res = scaled_system(s, factors), random_residual(s, seed=3)
    d = unit_factors(s, factors)
    jets = ref.jet(np.linspace(0.0, 5.0, 7), s.r)
    x, u = compose(s, res).state_and_input(jets)
    jets2 = jets * np.tile(d[: s.m], s.r + 1)
    x2, u2 = compose(s2, ScaledResidual(res, s, factors)).state_and_input(jets2)
    np.testing.assert_allclose(x2, x * d[: s.n], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(u2, u * d[s.n :], rtol=1e-10, atol=1e-12)
    lo, hi = s2.plant_input_bounds
    assert hi[0] == pytest.approx(0.25) and s2.singular_sets[0].where == {"F": 0.0}


# --------------------------------------------------------------------------- §7: API docstrings
def test_public_api_docstrings_are_numpy_style_and_name_the_paper():
    from flatres.api import Experiment, system

    methods = {n: getattr(Experiment, n) for n in ("fit", "reproduce", "flatness_controller", "nmpc",
                                                   "closed_loop", "open_loop", "compose", "simulate")}
    methods["system"] = system
    paper = ("Section", "Theorem", "Definition", "Assumption", "eq.")
    for name, fn in methods.items():
        doc = inspect.getdoc(fn)
        assert any(p in doc.splitlines()[0] for p in paper), name
        assert "Parameters\n----------" in doc and "Returns\n-------" in doc, name
        params = [p for p in inspect.signature(fn).parameters if p != "self"]
        missing = [p for p in params if f"\n{p}" not in doc and f"\n*{p}" not in doc and f"\n**{p}" not in doc]
        assert not missing, (name, missing)


def test_the_api_closed_loop_steps_a_stiff_plant_in_its_substeps():
    """``Experiment.closed_loop`` takes the true plant's sub-steps from its stiffness along the reference, as the
    closed-loop part does: the servo 50 times faster than the control rate diverged at the third step with one."""
    import numpy as np

    from flatres.plugins import register, unregister

    from .systems.stiffservo import StiffServo

    plugin = register(StiffServo())
    try:
        e = flatres.system(plugin.name)
        run = e.closed_loop(residual=e.true_residual)
        assert np.isfinite(run.error) and run.error < 0.05 and run.saturations == 0  # amplitude 0.5
    finally:
        unregister(plugin.name)
