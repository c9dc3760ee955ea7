"""The catalogue of bad inputs: what flatres refuses, and how.

Each case is a command line (run in-process through ``flatres.cli.main``) or a Python call, the exit
code or exception class it must give, and a fragment of the message.  ``tests/test_refusals.py`` runs
every case; ``docs/refusals.md`` is generated from this table::

    python -m tests.catalogue > docs/refusals.md

and a test checks that the page and the table agree.
"""

from __future__ import annotations

import json
import math
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np


@dataclass
class Case:
    """One refusal: ``what`` the user did, ``run`` it, and what must come out (``code`` or ``error``, ``fragment``)."""

    id: str
    topic: str
    what: str
    fragment: str
    argv: list[str] | None = None
    call: Callable[[Path], object] | None = None
    code: int | None = None
    error: type | str | None = None
    note: str = ""
    tags: list[str] = field(default_factory=list)


DROP = '[{"name": "polynomial", "period": 2.0, "params": {"c2_4": -1.5}}]'
UNI_STOP = '[{"name": "line", "period": 4.0, "params": {"v0": 1.0, "accel": -0.5}}]'
BIKE_REVERSE = '[{"name": "line", "period": 8.0, "params": {"v0": 1.0, "accel": -0.5}}]'


def _quad():
    from flatres.plugins import get_system

    p = get_system("quad2d")
    c = p.config()
    return p, c, p.build(c)


# ------------------------------------------------------------------ API calls
def _nan_jet(tmp):
    from flatres.flatmap import compose

    p, c, s = _quad()
    jet = p.references(c)[0].jet(1.0, s.r)
    jet[0, 3] = np.nan
    compose(s).state_and_input(jet)


def _nan_state(tmp):
    from flatres.flatmap import compose

    _, _, s = _quad()
    compose(s).jet_of_state(np.r_[np.zeros(7), np.inf])


def _nan_step_100(tmp):
    from flatres.experiments.closed_loop import run_flat
    from flatres.flatmap import compose

    p, c, s = _quad()
    true = p.true_residual(c)
    ref = p.references(c)[0]
    ref = type(ref)(ref.name, ref.m, 1.5, ref.expr, ref.description)
    xp0, _ = s.pf_to_plant()(*compose(s, true).flat(ref.jet(0.0, s.r)[0]))

    def sensor(k, meas):
        if k == 100:
            meas[0] = np.nan
        return meas

    run_flat(s, true, true, ref, c.closed_loop, np.asarray(xp0).ravel(), 0, plant=p.true_plant(c), sensor=sensor)


def _nmpc_nan(tmp):
    from flatres.control.nmpc import NMPC

    _, c, s = _quad()
    n = NMPC(s, None, c.closed_loop.nmpc, jit=False)
    n.reset(np.zeros(6), np.array([9.81, 0.0]))
    n(np.r_[np.nan, np.zeros(5)], np.zeros((c.closed_loop.nmpc.horizon + 1, 4)))


def _crafted_pickle(tmp):
    import torch

    from flatres.checkpoints import load_checkpoint

    marker = tmp / "payload-ran"

    class Payload:
        def __reduce__(self):
            import os

            return (os.mkdir, (str(marker),))

    path = tmp / "evil.pt"
    torch.save({"format": 2, "meta": Payload()}, path)
    try:
        load_checkpoint(path)
    finally:
        assert not marker.exists(), "the checkpoint's payload ran"


def _garbage_checkpoint(tmp):
    from flatres.checkpoints import load_checkpoint

    path = tmp / "garbage.pt"
    path.write_bytes(b"not a checkpoint" * 10)
    load_checkpoint(path)


def _old_pickle_checkpoint(tmp):
    from flatres.checkpoints import load_checkpoint

    path = tmp / "old.pt"
    path.write_bytes(pickle.dumps({"format": 1}))
    load_checkpoint(path)


def _later_substate(tmp):
    from flatres.residual import ResidualStructure

    ResidualStructure(r=4, blocks={2: (2, 3)})


def _periodic_unknown(tmp):
    import dataclasses

    _, _, s = _quad()
    dataclasses.replace(s, periodic={"heading": 2 * math.pi})


def _periodic_period(tmp):
    import dataclasses

    _, _, s = _quad()
    dataclasses.replace(s, periodic={"theta": -1.0})


def _singular_unknown(tmp):
    import dataclasses

    from flatres.system import SingularSet

    _, _, s = _quad()
    dataclasses.replace(s, singular_sets=(SingularSet({"thrust": 0.0}),))


def _periodic_position(tmp):
    from flatres.residual import BlockMLP

    BlockMLP(2, 2, [4], "tanh", periodic={5: 2 * math.pi})


def _rough_activation(tmp):
    from flatres.residual import BlockMLP

    BlockMLP(2, 2, [4], "relu")


def _override_unknown(tmp):
    from flatres.config import with_overrides

    with_overrides(_quad()[1], {"train.learning_rate": 1e-3})


def _poly_name(tmp):
    from flatres.reference import polynomial

    polynomial(2, 1.0, {"y2_4": 1.0})


def _ref_duration(tmp):
    import casadi as ca

    from flatres.reference import Reference

    Reference("bad", 1, -1.0, lambda t: ca.sin(t))


def _ref_m(tmp):
    from flatres.admission import check_reference
    from flatres.flatmap import compose
    from flatres.reference import polynomial

    _, _, s = _quad()
    check_reference(compose(s), polynomial(1, 1.0, {"c1_1": 1.0}))


def _region_unknown(tmp):
    from flatres.regularity import sample_region

    p, c, s = _quad()
    sample_region(s, {**p.check_region(c), "thrust": (0, 1)}, 10)


def _policy(tmp):
    from flatres.control.flat import FlatnessController
    from flatres.experiments.closed_loop import flat_design

    _, c, s = _quad()
    FlatnessController(s, None, flat_design(s, c.closed_loop, kind="paper"), "observer", "buffer", on_nonfinite="maybe")


def _dataset_nan(tmp):
    from flatres.simulate import Dataset

    x = np.zeros((1, 3, 2))
    x[0, 1, 0] = np.nan
    Dataset(np.arange(3.0), x, np.zeros((1, 2, 1)))


def _fault_state(tmp):
    from flatres.config import SensorFault
    from flatres.experiments.closed_loop import fault_sensor

    _, c, s = _quad()
    fault_sensor(s, c.closed_loop.model_copy(update={"sensor_faults": [SensorFault(step=1, state="yaw")]}))


def _register_twice(tmp):
    from flatres.plugins import get_system, register

    register(get_system("quad2d"))


def _plant_view_bounds(tmp):
    from flatres.system import PlantView

    PlantView((0,), (("u", 0),), ("x",), ("u",), (1.0,), (-1.0,))


def _check_fails_on_wrong_h(tmp):
    from flatres.admission import admit_model

    from .test_refusals import wrong_h_plugin

    p = wrong_h_plugin()
    admit_model(p, p.config())


def _chain_poles(tmp):
    from flatres.control.linear import ChainDesign

    ChainDesign.build(2, 4, 0.01, continuous_poles=[1.0, -1.0, -2.0, -3.0])


def _bad_config_json(tmp):
    from flatres.config import ExperimentConfig

    ExperimentConfig.model_validate_json(json.dumps({"system": "x", "name": "y", "residual": {}, "data": {}}))


# ------------------------------------------------------------------ round 3 (A): recorded data files
QUAD_HEADER = "trajectory,t,px,py,vx,vy,theta,omega,F,tau"


def quad_rows(n: int, tid: str = "0", dt: float = 0.01) -> list[str]:
    """``n`` rows of one quad2d trajectory in the long ``.csv`` format, every column varying (rows 2 … n+1)."""
    out = []
    for k in range(n):
        u = f"{9.81 + 0.01 * k!r},{0.001 * k!r}" if k < n - 1 else ","
        out.append(f"{tid},{k * dt!r},{0.1 * k!r},{0.02 * k!r},{0.1 + 0.01 * k!r},{0.03 * k!r},{0.001 * k!r},"
                   f"{0.002 * k!r},{u}")
    return out


def write_quad_csv(path: Path, rows: list[str]) -> Path:
    """A quad2d ``.csv`` file: the header (row 1) and ``rows``."""
    path.write_text("\n".join([QUAD_HEADER, *rows]) + "\n")
    return path


def _load_quad(path: Path):
    from flatres.data import Dataset

    return Dataset.load(path, _quad()[2])


def _edited(tmp, row: int, old: str, new: str, name: str = "rec.csv") -> Path:
    """A 20-row quad2d file whose data row ``row`` (file row ``row + 2``) has ``old`` replaced by ``new`` once."""
    rows = quad_rows(20)
    assert old in rows[row]
    rows[row] = rows[row].replace(old, new, 1)
    return write_quad_csv(tmp / name, rows)


def _data_underscore(tmp):
    _load_quad(_edited(tmp, 3, ",0.13,", ",9_8,"))


def _data_complex_cell(tmp):
    _load_quad(_edited(tmp, 3, ",0.13,", ",1+2j,"))


def _data_complex_npz(tmp):
    from flatres.data import Dataset

    _, _, s = _quad()
    path = Dataset.load(write_quad_csv(tmp / "rec.csv", quad_rows(20)), s).save(tmp / "rec.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["vx"] = arrays["vx"] + 1e-3j
    np.savez(tmp / "complex.npz", **arrays)
    Dataset.load(tmp / "complex.npz", s)


def _data_huge_value(tmp):
    _load_quad(_edited(tmp, 4, ",0.14,", ",1e300,"))


def _data_long_field(tmp):
    _load_quad(_edited(tmp, 5, ",0.15,", ',"' + "1" * 200_000 + '",'))


def _data_constant(tmp):
    write_quad_csv(tmp / "still.csv", [f"0,{0.01 * k!r},0,0,0,0,0,0,9.81,0" for k in range(20)])
    _load_quad(tmp / "still.csv")


def _data_twice(tmp):
    from flatres.data import load_datasets

    path = write_quad_csv(tmp / "rec.csv", quad_rows(20))
    load_datasets([path, path], _quad()[2])


def _data_same_content(tmp):
    from flatres.data import load_datasets

    a = write_quad_csv(tmp / "a.csv", quad_rows(20))
    b = tmp / "b.csv"
    b.write_text("# a copy with a comment\n" + a.read_text())
    load_datasets([a, b], _quad()[2])


def _data_two_rows(tmp):
    from flatres.train import train_residual

    p, c, s = _quad()
    train_residual(s, _load_quad(write_quad_csv(tmp / "two.csv", quad_rows(2))), p.residual_structure(c), c.train, 0)


def _config_binary(tmp):
    from flatres.resolve import load_config_file

    path = tmp / "M.pt"
    path.write_bytes(bytes(range(256)) * 4)
    load_config_file(_quad()[0], path)


# ------------------------------------------------------------------ round 3 (C): the Python API and plans
def _api_overrides_string(tmp):
    import flatres

    flatres.system("quad2d", overrides="train.epochs=5")


def _api_compose_int(tmp):
    import flatres

    flatres.system("quad2d").compose(42)


def _api_fit_path(tmp):
    import flatres

    flatres.system("quad2d").fit("data.csv")


def _quad_dataset():
    """A tiny dataset with the quadrotor's plant columns (what quad2d.simulate() gives, in shape)."""
    from flatres.data import Dataset

    return Dataset(0.01 * np.arange(3.0), np.zeros((1, 3, 6)), np.zeros((1, 2, 2)),
                   state_names=["px", "py", "vx", "vy", "theta", "omega"], input_names=["F", "tau"])


def _api_fit_other_system(tmp):
    import flatres

    flatres.system("unicycle").fit(_quad_dataset())


def _api_fit_threads(tmp):
    import flatres

    flatres.system("quad2d").fit(_quad_dataset(), threads=0)


def _api_residual_other_config(tmp):
    import flatres

    body = flatres.system("quad2d", config="body-drag", overrides={"data.n_trajectories": 20, "train.epochs": 1})
    residual, _ = body.fit(body.simulate(0))
    flatres.system("quad2d").compose(residual)


def _api_flat_controller(reset: bool = True):
    import flatres

    quad = flatres.system("quad2d")
    ctrl = quad.flatness_controller(backend="buffer")
    jet = quad.reference().jet(0.0, 4)[0]
    if reset:
        ctrl.reset(jet)
    return ctrl, jet


def _api_controller_four_measurements(tmp):
    ctrl, jet = _api_flat_controller()
    ctrl(np.zeros(4), jet)


def _api_controller_before_reset(tmp):
    ctrl, jet = _api_flat_controller(reset=False)
    ctrl(np.zeros(6), jet)


def _api_controller_nonfinite_input(tmp):
    ctrl, jet = _api_flat_controller()
    bad = jet.copy()
    bad[[0, 8]] = 1e308  # finite, but the computed input overflows
    ctrl(np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], bad)


def _api_nmpc(reset: bool = True):
    from flatres.control.nmpc import NMPC

    _, c, s = _quad()
    n = NMPC(s, None, c.closed_loop.nmpc, jit=False)
    if reset:
        n.reset(np.zeros(6), np.array([9.81, 0.0]))
    return n, np.zeros((c.closed_loop.nmpc.horizon + 1, 4))


def _api_nmpc_four_measurements(tmp):
    n, window = _api_nmpc()
    n(np.zeros(4), window)


def _api_nmpc_before_reset(tmp):
    n, window = _api_nmpc(reset=False)
    n(np.zeros(6), window)


def _api_flat_map_other_residual(tmp):
    from flatres.control.flat import FlatnessController
    from flatres.experiments.closed_loop import flat_design
    from flatres.flatmap import compose

    p, c, s = _quad()
    FlatnessController(s, None, flat_design(s, c.closed_loop, kind="paper"), flat_map=compose(s, p.true_residual(c)))


def _api_tiny_dt(tmp):
    import flatres

    flatres.system("quad2d", overrides={"closed_loop.dt": 1e-6}).flatness_controller(backend="buffer")


def _plan_free_time_api(tmp):
    from flatres.planning import PlanRequest

    PlanRequest(start={"px": 0.0}, goal={"px": 1.0}, duration=3.0, free_time=True)


def _full_turn_not_periodic(tmp):
    import dataclasses

    import flatres
    from flatres.admission import check_reference, require_admitted
    from flatres.flatmap import compose

    uni = flatres.system("unicycle")
    heading_not_declared = dataclasses.replace(uni.model, periodic={})
    require_admitted([check_reference(compose(heading_not_declared), uni.reference("circle"))])


PLAN = ["plan", "quad2d", "--from", "px=0,py=0", "--to", "px=1,py=0", "--duration", "3", "--out", "{tmp}/p"]


CASES: list[Case] = [
    # ---------------------------------------------------------------- the command line: usage, exit code 2
    Case("unknown-system", "command line", "an unknown system", "no system 'nosuch' is registered",
         argv=["check", "nosuch"], code=2),
    Case("unknown-config", "command line", "an unknown configuration", "has no configuration 'nope'",
         argv=["check", "quad2d", "--config", "nope"], code=2),
    Case("points-zero", "command line", "`--points 0`", "expected a whole number >= 1",
         argv=["check", "quad2d", "--points", "0"], code=2),
    Case("points-text", "command line", "`--points` that is not a number", "expected a whole number >= 1",
         argv=["check", "quad2d", "--points", "many"], code=2),
    Case("points-huge", "command line", "`--points 3e8` (more memory than the budget)", "above the budget of 8 GiB",
         argv=["check", "quad2d", "--points", "3e8"], code=2),
    Case("box-form", "command line", "a `--box` without a range", "--box expects NAME=LO:HI",
         argv=["check", "quad2d", "--box", "F"], code=2),
    Case("box-order", "command line", "a `--box` with LO > HI", "need finite LO <= HI",
         argv=["check", "quad2d", "--box", "F=2:1"], code=2),
    Case("box-twice", "command line", "a `--box` name given twice", "--box gives 'F' twice",
         argv=["check", "quad2d", "--box", "F=1:20", "--box", "F=0:30"], code=2),
    Case("box-unknown", "command line", "a `--box` name that is not a coordinate", "coordinates of quad2d are",
         argv=["check", "quad2d", "--box", "thrust=0:1"], code=2),
    Case("seeds-zero", "command line", "`--seeds 0`", "expected a whole number >= 1",
         argv=["reproduce", "quad2d", "--part", "open-loop", "--seeds", "0", "--out", "{tmp}/o"], code=2),
    Case("jobs-zero", "command line", "`--jobs 0`", "expected a whole number >= 1",
         argv=["reproduce", "quad2d", "--part", "open-loop", "--jobs", "0", "--out", "{tmp}/o"], code=2),
    Case("threads-zero", "command line", "`--threads 0`", "expected a whole number >= 1",
         argv=["train", "quad2d", "--threads", "0"], code=2),
    Case("nmpc-seeds", "command line", "`--nmpc-seeds` above `--seeds`", "--nmpc-seeds must be between 0 and",
         argv=["reproduce", "quad2d", "--part", "closed-loop", "--seeds", "1", "--nmpc-seeds", "3",
               "--out", "{tmp}/o"], code=2),
    Case("part-unknown", "command line", "an unknown `--part`", "invalid choice: 'everything'",
         argv=["reproduce", "quad2d", "--part", "everything", "--out", "{tmp}/o"], code=2),
    Case("duration-huge", "command line", "`--duration 1e7` (more memory than the budget)",
         "the reference evaluations needs about",
         argv=["reproduce", "quad2d", "--part", "open-loop", "--duration", "1e7", "--out", "{tmp}/o"], code=2),
    Case("duration-steps", "command line", "a `--duration` that is not a whole number of steps",
         "is not a whole number of steps of open_loop.dt = 0.01 s",
         argv=["reproduce", "quad2d", "--part", "open-loop", "--duration", "1.005", "--out", "{tmp}/o"], code=2),
    Case("duration-negative", "command line", "a negative `--duration`", "expected a positive finite number",
         argv=["reproduce", "quad2d", "--part", "open-loop", "--duration", "-1", "--out", "{tmp}/o"], code=2),
    Case("data-huge", "command line", "`--n-trajectories 3e8` (more memory than the budget)",
         "the data of quad2d (300000000 trajectories",
         argv=["train", "quad2d", "--n-trajectories", "3e8", "--out", "{tmp}/m.pt"], code=2),
    Case("out-file", "command line", "an `--out` that is a file", "--out {tmp}/afile: cannot create or write",
         argv=["reproduce", "quad2d", "--part", "open-loop", "--out", "{tmp}/afile"], code=2,
         note="checked before any training, so no trained model is lost"),
    Case("train-out-dir", "command line", "`train --out` naming a folder",
         "is a folder; give the checkpoint's file name",
         argv=["train", "quad2d", "--out", "{tmp}"], code=2),
    Case("set-unknown", "command line", "`--set` with an unknown key", "unknown key 'train.lrr'",
         argv=["check", "quad2d", "--set", "train.lrr=1e-3"], code=2),
    Case("set-type", "command line", "`--set` with a value of the wrong type", "invalid configuration: train.lr",
         argv=["check", "quad2d", "--set", "train.lr=fast"], code=2),
    Case("set-index", "command line", "`--set` with a list index out of range", "references has 2 entries, no index 7",
         argv=["check", "quad2d", "--set", "references.7.period=1"], code=2),
    Case("set-form", "command line", "`--set` without `=`", "--set expects KEY=VALUE",
         argv=["check", "quad2d", "--set", "train.lr"], code=2),
    Case("urdf-not-arm", "command line", "`--urdf` for a system not built from one", "takes no URDF",
         argv=["check", "quad2d", "--urdf", "{tmp}/afile"], code=2),
    Case("urdf-missing", "command line", "`--urdf` naming no file", "no such file",
         argv=["check", "manipulator", "--urdf", "{tmp}/nothing.urdf"], code=2),
    Case("no-closed-loop", "command line", "`--part closed-loop` for a configuration without closed-loop settings",
         "has no closed_loop settings", argv=["reproduce", "quad2d", "--part", "closed-loop",
                                             "--set", "closed_loop=null", "--out", "{tmp}/o"], code=2),
    # ---------------------------------------------------------------- checks: exit code 3
    Case("singular-box", "model and reference checks", "`check` on a box through the quadrotor's F = 0",
         "F <= ", argv=["check", "quad2d", "--box", "F=-2:15", "--points", "300"], code=3),
    Case("singular-two-sided", "model and reference checks", "`check` on a box with v = 0 inside (two-sided)",
         "v = 0", argv=["check", "unicycle", "--box", "v=-1:1", "--points", "300"], code=3,
         note="the zero of a range is sampled, so a singular set inside the box is found"),
    Case("reference-thrust-zero", "model and reference checks",
         "a quadrotor reference accelerating downward faster than g (F passes through 0)",
         "branch-jump from t = 0.719", argv=["check", "quad2d", "--references", "--set", f"references={DROP}"],
         code=3),
    Case("reference-input-bounds", "model and reference checks", "the quadrotor lemniscate at a period of 5 s",
         "input-bounds from t = 0.0000 s: plant input tau",
         argv=["check", "quad2d", "--references", "--set", "references.1.period=5"], code=3),
    Case("reference-unicycle-stop", "model and reference checks", "a unicycle line through v = 0",
         "singular-set from t = 1.80", argv=["check", "unicycle", "--references", "--set", f"references={UNI_STOP}"],
         code=3),
    Case("reference-bike-reverse", "model and reference checks", "a bicycle line that stops and reverses",
         "singular-set from t = 1.90", argv=["check", "testbike", "--references", "--set",
                                             f"references={BIKE_REVERSE}"], code=3),
    Case("reproduce-refuses-reference", "model and reference checks",
         "`reproduce` with a reference that fails its admission", "give --allow-infeasible to run it anyway",
         argv=["reproduce", "quad2d", "--part", "open-loop", "--set", "references.1.period=5",
               "--out", "{tmp}/o"], code=3, note="refused before any training"),
    Case("reproduce-wrong-h", "model and reference checks", "`reproduce` of a plugin with a wrong h_k",
         "block 2: h_2 does not invert f̄_2", argv=["reproduce", "dintbad", "--part", "open-loop", "--seeds", "1",
                                                  "--out", "{tmp}/o"], code=3, note="refused before any training",
         tags=["wrong-h"]),
    Case("true-tolerance", "model and reference checks", "a true-residual open-loop error above its tolerance",
         "above open_loop.true_tolerance", argv=["reproduce", "dint", "--part", "open-loop", "--seeds", "1",
                                                 "--epochs", "1", "--set", "open_loop.true_tolerance=1e-30",
                                                 "--out", "{tmp}/o"], code=3, tags=["dint"]),
    Case("admit-model-api", "model and reference checks", "`admit_model` on a plugin with a wrong h_k",
         "h_2 does not invert f̄_2 (Assumption 3)", call=_check_fails_on_wrong_h, error="AdmissionError"),
    # ---------------------------------------------------------------- non-finite values: exit code 4 / NonFiniteError
    Case("flatmap-nan", "non-finite values", "a NaN in a jet given to the flat map", "entry py^(1) of point 0 is nan",
         call=_nan_jet, error="NonFiniteError"),
    Case("forward-nan", "non-finite values", "an infinite state given to the forward map",
         "entry omega of point 0 is inf",
         call=_nan_state, error="NonFiniteError"),
    Case("closed-loop-nan", "non-finite values", "one NaN measurement at step 100 of the closed loop",
         "step 100 (t = 1.0000 s)", call=_nan_step_100, error="NonFiniteError",
         note="never clipped to an actuator limit; on_nonfinite='hold' keeps the last finite input"),
    Case("nmpc-nan", "non-finite values", "a NaN measurement given to the NMPC",
         "NMPC: non-finite measurement px = nan",
         call=_nmpc_nan, error="NonFiniteError"),
    Case("dataset-nan", "non-finite values", "a dataset with a NaN", "NaN", call=_dataset_nan, error=ValueError),
    # ---------------------------------------------------------------- files
    Case("checkpoint-pickle", "files", "a checkpoint whose pickle would run code", "checkpoint",
         call=_crafted_pickle, error="CheckpointError", note="the payload never runs"),
    Case("checkpoint-garbage", "files", "a checkpoint that is not a torch file", "garbage.pt",
         call=_garbage_checkpoint, error="CheckpointError"),
    Case("checkpoint-old", "files", "a checkpoint of the old pickle format", "old.pt",
         call=_old_pickle_checkpoint, error="CheckpointError"),
    Case("out-locked", "files", "a second run on an output folder in use", "is in use by another flatres run (PID",
         argv=["reproduce", "quad2d", "--part", "open-loop", "--seeds", "1", "--out", "{tmp}/locked"], code=1,
         tags=["locked"]),
    # ---------------------------------------------------------------- the Python API
    Case("structure-upper", "Python API", "a residual block reading a later sub-state", "cannot depend on x_3",
         call=_later_substate, error=ValueError),
    Case("periodic-name", "Python API", "a periodic coordinate that does not exist", "periodic coordinate 'heading'",
         call=_periodic_unknown, error=ValueError),
    Case("periodic-period", "Python API", "a non-positive period", "must be positive and finite",
         call=_periodic_period, error=ValueError),
    Case("singular-name", "Python API", "a singular set on an unknown coordinate", "names unknown coordinates",
         call=_singular_unknown, error=ValueError),
    Case("feature-position", "Python API", "a periodic feature outside a block's inputs",
         "periodic input position 5 is outside", call=_periodic_position, error=ValueError),
    Case("activation-rough", "Python API", "a non-smooth activation", "is not smooth or not known",
         call=_rough_activation, error=ValueError),
    Case("override-unknown", "Python API", "`with_overrides` with an unknown key", "unknown key 'train.learning_rate'",
         call=_override_unknown, error=ValueError),
    Case("polynomial-name", "Python API", "a polynomial coefficient named wrongly", "is not c<axis>_<power>",
         call=_poly_name, error=ValueError),
    Case("reference-duration", "Python API", "a reference with a negative duration", "duration must be positive",
         call=_ref_duration, error=ValueError),
    Case("reference-m", "Python API", "a reference of the wrong dimension", "has m=1, system quad2d has m=2",
         call=_ref_m, error=ValueError),
    Case("region-unknown", "Python API", "a region with an unknown coordinate", "unknown coordinates ['thrust']",
         call=_region_unknown, error=KeyError),
    Case("policy-unknown", "Python API", "an unknown non-finite policy", "unknown non-finite policy 'maybe'",
         call=_policy, error=ValueError),
    Case("fault-state", "Python API", "a sensor fault on an unknown state", "sensor fault on 'yaw'",
         call=_fault_state, error=ValueError),
    Case("register-twice", "Python API", "registering a system name twice", "already registered",
         call=_register_twice, error=ValueError),
    Case("plant-bounds", "Python API", "a plant input with lower bound above upper bound",
         "lower bound 1.0 above upper bound -1.0", call=_plant_view_bounds, error=ValueError),
    Case("chain-poles", "Python API", "unstable continuous controller poles", "must have negative real parts",
         call=_chain_poles, error=ValueError),
    Case("config-json", "Python API", "a configuration file with missing sections", "validation error",
         call=_bad_config_json, error="ValidationError"),
    # ---- round 3 (A): data files and configuration values
    Case("set-underscore", "configuration values", "`--set train.lr=1_0` (Python's `float` reads 10)",
         "train.lr: expected a number, got the text '1_0' (digit separators '_' are not read",
         argv=["check", "quad2d", "--set", "train.lr=1_0"], code=2),
    Case("count-underscore", "configuration values", "`--points 1_0`", "expected a whole number >= 1, got '1_0'",
         argv=["check", "quad2d", "--points", "1_0"], code=2),
    Case("set-boolean-count", "configuration values", "`--set train.epochs=true` (was 1 epoch)",
         "train.epochs: expected a whole number, got true (a boolean)",
         argv=["check", "quad2d", "--set", "train.epochs=true"], code=2),
    Case("set-infinite", "configuration values", "`--set train.lr=Infinity`",
         "train.lr: Input should be a finite number", argv=["check", "quad2d", "--set", "train.lr=Infinity"], code=2,
         note="refused before training"),
    Case("weight-decay-huge", "configuration values", "`--set train.weight_decay=1e308`",
         "train.weight_decay: weight_decay must be between 0 and 1",
         argv=["check", "quad2d", "--set", "train.weight_decay=1e308"], code=2),
    Case("hidden-huge", "configuration values", "`--set train.hidden=[1e9]` (40 GB were allocated)",
         "the network of train.hidden = [1000000000] needs about",
         argv=["check", "quad2d", "--set", "train.hidden=[1e9]"], code=2, note="before any network exists"),
    Case("seed-huge", "configuration values", "`train --seed 1e30`", "expected a seed, a whole number 0 … 4294967295",
         argv=["train", "quad2d", "--seed", "1e30", "--out", "{tmp}/m.pt"], code=2, note="before any simulation"),
    Case("box-length", "configuration values", "`--set data.x0_low=[0] --set data.x0_high=[1]`",
         "data.x0_low = [0.0] has 1 entry; the plant state of quad2d has 6 (px, py, vx, vy, theta, omega)",
         argv=["check", "quad2d", "--set", "data.x0_low=[0]", "--set", "data.x0_high=[1]"], code=2),
    Case("references-empty", "configuration values", "`--set references=[]`", "at least one reference is needed",
         argv=["check", "quad2d", "--set", "references=[]"], code=2),
    Case("noise-infinite", "configuration values", "`--set data.measurement_noise=Infinity`",
         "data.measurement_noise: Input should be a finite number",
         argv=["train", "quad2d", "--set", "data.measurement_noise=Infinity", "--out", "{tmp}/m.pt"], code=2,
         note="before any simulation"),
    Case("reference-parameter", "configuration values", "`--set references.1.name=circle` (the lemniscate's a, b)",
         "references.1 (circle): system quad2d: reference 'circle' takes no parameter 'a'; circle takes radius, "
         "rotation", argv=["check", "quad2d", "--set", "references.1.name=circle"], code=2),
    Case("params-unknown", "configuration values", "`--set params.kk=3` on a plugin without `params_model`",
         "params.kk: unknown parameter 'kk'; the configurations of dint define: none",
         argv=["check", "dint", "--set", "params.kk=3"], code=2),
    Case("config-file-binary", "configuration values", "`--config-file M.pt` (a binary file)",
         "M.pt: not a text file (invalid UTF-8 at byte 128)", call=_config_binary, error="UsageError"),
    Case("data-underscore", "data files", "a `.csv` cell `9_8` (Python's `float` reads 98)",
         "row 5, column vx: '9_8' is not a number: digit separators '_' are not read", call=_data_underscore,
         error="UsageError"),
    Case("data-complex-cell", "data files", "a `.csv` cell `1+2j`", "row 5, column vx: '1+2j' is a complex number",
         call=_data_complex_cell, error="UsageError"),
    Case("data-complex-npz", "data files", "a complex `.npz` array", "column vx: complex values (type complex128",
         call=_data_complex_npz, error="UsageError"),
    Case("data-huge-value", "data files", "a value of 1e300 (its square overflows)",
         "row 6, column vx: 1e+300 is too large: its square overflows float64", call=_data_huge_value,
         error="UsageError"),
    Case("data-long-field", "data files", "a field longer than the csv module's limit",
         "row 7: not readable as CSV (field larger than field limit", call=_data_long_field, error="UsageError"),
    Case("data-constant", "data files", "a file whose every state and input column is constant",
         "is constant over the file; the data show no motion", call=_data_constant, error="UsageError",
         note="one constant column gives a FlatresDataQualityWarning naming it"),
    Case("data-twice", "data files", "the same file given twice (`--data F --data F`)", "the same file as --data",
         call=_data_twice, error="UsageError"),
    Case("data-same-content", "data files", "two files with the same data", "the same data (times, states and inputs)",
         call=_data_same_content, error="UsageError"),
    Case("data-two-rows", "data files", "two rows (one transition)", "training needs at least 3",
         call=_data_two_rows, error="UsageError", note="before any training"),
    # ---- end of round 3 (A)

    # ---- round 3 (B): files, checkpoints and runs
    Case("plan-checkpoint-params", "files, checkpoints and runs",
         "`plan --checkpoint` of a model trained with `--set params.mass=3`",
         "was trained on the nominal model with mass=3.0; configuration paper has mass=1.0",
         call=lambda tmp: __import__("tests.test_runs", fromlist=["_"]).plan_with_other_params(tmp),
         error="CheckpointError", note="export, plan, reproduce's reuse and the Python API make the same check"),
    Case("plan-checkpoint-config", "files, checkpoints and runs",
         "`plan --checkpoint` of a model of configuration `paper-text`",
         "was trained with configuration 'paper-text', not 'paper'",
         call=lambda tmp: __import__("tests.test_runs", fromlist=["_"]).plan_with_other_configuration(tmp),
         error="CheckpointError"),
    Case("api-checkpoint-config", "files, checkpoints and runs",
         "`Experiment.compose(PATH)` with a checkpoint of another configuration",
         "was trained with configuration 'paper-text', not 'paper'",
         call=lambda tmp: __import__("tests.test_runs", fromlist=["_"]).compose_with_other_configuration(tmp),
         error="CheckpointError"),
    Case("reproduce-seeds-huge", "files, checkpoints and runs", "`reproduce --seeds 1e12`",
         "--seeds 1000000000000 needs about",
         argv=["reproduce", "quad2d", "--part", "open-loop", "--seeds", "1e12", "--out", "{tmp}/o"], code=2,
         note="budgeted before any work, like trajectories"),
    Case("sweep-seeds-huge", "files, checkpoints and runs", "`sweep --seeds 1000000000`",
         "--seeds 1000000000 × 2 grid setting(s) needs about",
         argv=["sweep", "quad2d", "--part", "open-loop", "--grid", "train.epochs=1,2", "--seeds", "1000000000",
               "--out", "{tmp}/o"], code=2),
    Case("ray-address-dead", "files, checkpoints and runs",
         "`--executor ray --address 127.0.0.1:1` (nothing listening there)",
         "--address 127.0.0.1:1: nothing is listening at 127.0.0.1:1",
         argv=["reproduce", "quad2d", "--part", "open-loop", "--executor", "ray", "--address", "127.0.0.1:1",
               "--out", "{tmp}/o"], code=2,
         note="probed within 5 s before Ray starts; an address that accepts connections but does not answer as Ray "
              "is given up after 60 s"),
    Case("train-out-fifo", "files, checkpoints and runs", "`train --out FIFO`",
         "it is a FIFO (named pipe), not a regular file",
         call=lambda tmp: __import__("tests.test_runs", fromlist=["_"]).train_out_fifo(tmp), error="UsageError",
         note="refused before training; every file flatres writes must be new or a regular file"),
    Case("out-device", "files, checkpoints and runs", "an output file that is a device, e.g. `/dev/null`",
         "--out /dev/null: it is a character device, not a regular file",
         call=lambda tmp: __import__("tests.test_runs", fromlist=["_"]).out_device(tmp), error="UsageError"),
    Case("export-foreign-files", "files, checkpoints and runs",
         "`export --out DIR` where DIR holds the user's own `main.c`",
         "holds files that flatres did not write (main.c)",
         call=lambda tmp: __import__("tests.test_runs", fromlist=["_"]).export_over_user_files(tmp),
         error="UsageError",
         note="--force writes beside them; the files of an earlier export (its export.json) are replaced"),
    Case("train-disk-full", "files, checkpoints and runs", "`train` on a full disk",
         "m.pt: no space left on device (ENOSPC); nothing of it was written",
         call=lambda tmp: __import__("tests.test_runs", fromlist=["_"]).train_disk_full(tmp), error="FlatresError",
         note="a part's result files are written all or none"),
    Case("checkpoint-std-zero", "files, checkpoints and runs", "a checkpoint with a normalisation std of 0",
         "its normalisation entry '2.in_std' holds 0, expected a standard deviation > 0",
         call=lambda tmp: __import__("tests.test_runs", fromlist=["_"]).checkpoint_std_zero(tmp),
         error="CheckpointError", note="on load, so it is never exported"),
    Case("checkpoint-huge-hidden", "files, checkpoints and runs", "a checkpoint declaring hidden sizes of 10⁹",
         "hidden [1000000000]) needs about",
         call=lambda tmp: __import__("tests.test_runs", fromlist=["_"]).checkpoint_huge_hidden(tmp),
         error="CheckpointError", note="before the network is built"),
    # ---- end of round 3 (B)

    # ---- round 3 (C): the Python API and plans
    Case("api-overrides-string", "Python API", "`flatres.system(..., overrides=\"train.epochs=5\")` (a string)",
         "overrides must be a mapping of dotted keys to values", call=_api_overrides_string, error="UsageError"),
    Case("api-compose-int", "Python API", "`quad.compose(42)`", "residual: expected None, 'nominal', 'true'",
         call=_api_compose_int, error="UsageError"),
    Case("api-fit-path", "Python API", "`quad.fit(\"data.csv\")` (a path instead of a Dataset)",
         "read the file with quad2d.load_data('data.csv') first", call=_api_fit_path, error="UsageError"),
    Case("api-fit-other-system", "Python API", "`fit` on another system's data",
         "the plant of unicycle has 4 states ['px', 'py', 'v', 'theta']", call=_api_fit_other_system,
         error="UsageError", note="checked before CasADi sees the data"),
    Case("api-fit-threads", "Python API", "`fit(data, threads=0)`", "threads must be a whole number >= 1",
         call=_api_fit_threads, error="UsageError"),
    Case("api-residual-other-config", "Python API", "a residual trained with another configuration",
         "trained with configuration 'body-drag' of quad2d, not 'paper'", call=_api_residual_other_config,
         error="UsageError"),
    Case("api-controller-measurements", "Python API", "a flatness controller given 4 of its 6 measurements",
         "meas has 4 entries, expected the 6 plant states", call=_api_controller_four_measurements,
         error="UsageError", note="a size test per update, a few tens of nanoseconds"),
    Case("api-controller-reset", "Python API", "a flatness controller called before `reset()`",
         "call reset(jet_ref(0)) before the first update", call=_api_controller_before_reset, error="UsageError",
         note="the exported C returns status 8"),
    Case("api-controller-nonfinite", "Python API", "a computed input that overflows",
         "non-finite computed input (before clipping) tau = -inf", call=_api_controller_nonfinite_input,
         error="NonFiniteError", note="the entries that are not finite, not the clipped input"),
    Case("api-nmpc-measurements", "Python API", "an NMPC given 4 of its 6 measurements",
         "NMPC: meas has 4 entries, expected the 6 plant states", call=_api_nmpc_four_measurements,
         error="UsageError"),
    Case("api-nmpc-reset", "Python API", "an NMPC called before `reset()`",
         "NMPC: call reset(x0, u0) before the first solve", call=_api_nmpc_before_reset, error="UsageError"),
    Case("api-flat-map-residual", "Python API", "`flat_map=` composed with another residual than the controller's",
         "flat_map was composed with another residual", call=_api_flat_map_other_residual, error="UsageError"),
    Case("api-tiny-dt", "Python API", "`closed_loop.dt=1e-6` with discrete poles meant for 0.01 s",
         "closed_loop.dt = 1e-06 s: the flatness controller's gains reach 3.96e+16", call=_api_tiny_dt,
         error="UsageError", note="refused before any simulation"),
    Case("plan-via-negative", "plans", "`--via …@-1`", "--via 'px=0.5@-1': the time after @ must be a number of "
         "seconds inside (0, --duration = 3)", argv=[*PLAN, "--via", "px=0.5@-1"], code=2),
    Case("plan-via-nan", "plans", "`--via …@nan`", "--via 'px=0.5@nan': the time after @ must be",
         argv=[*PLAN, "--via", "px=0.5@nan"], code=2),
    Case("plan-time-weight-negative", "plans", "`--time-weight -1`",
         "plan --time-weight: expected a positive finite number, got '-1'",
         argv=[*PLAN, "--free-time", "--time-weight", "-1"], code=2),
    Case("plan-time-weight-nan", "plans", "`--time-weight nan`",
         "plan --time-weight: expected a positive finite number, got 'nan'",
         argv=[*PLAN, "--free-time", "--time-weight", "nan"], code=2),
    Case("plan-segments-huge", "plans", "`--segments 1000`", "plan --segments: expected a whole number in 1 … 64",
         argv=[*PLAN, "--segments", "1000"], code=2),
    Case("plan-free-time-weight", "plans", "`--free-time` without a time weight",
         "--free-time needs --time-weight W > 0", argv=[*PLAN, "--free-time"], code=2,
         note="with a weight of 0 the duration grew to 24198 s"),
    Case("plan-weight-fixed-time", "plans", "`--time-weight` without `--free-time`",
         "--time-weight 1 applies only with --free-time", argv=[*PLAN, "--time-weight", "1"], code=2),
    Case("plan-free-time-api", "plans", "`PlanRequest(free_time=True)` with the default weight 0",
         "a free final time needs a positive cost per second of duration", call=_plan_free_time_api,
         error="ValidationError"),
    Case("plan-endpoint-singular", "plans", "a unicycle plan from rest (its singular set v = 0)",
         "lies in the singular set v = 0", argv=["plan", "unicycle", "--from", "px=0,py=0", "--to", "px=1,py=0",
                                                 "--duration", "3", "--out", "{tmp}/pu"], code=3,
         note="refused before the --out folder is created"),
    Case("full-turn-not-periodic", "model and reference checks",
         "an atan2 heading that the system does not declare periodic, on a circle",
         "one full turn (2π), so theta is an angle (from atan2)", call=_full_turn_not_periodic,
         error="AdmissionError", note="the message shows PureFeedbackSystem(periodic=…)"),
    # ---- end of round 3 (C)

    # ---- round 3 (D): the command line
    # ---- end of round 3 (D)
]


def render() -> str:
    """The docs page: one table per topic, generated from :data:`CASES`."""
    lines = [
        "# What flatres refuses, and how",
        "",
        "<!-- generated by `python -m tests.catalogue > docs/refusals.md`; a test keeps it equal to the catalogue -->",
        "",
        "flatres checks its inputs before it starts work and refuses what would give a silently wrong",
        "result. Every row below is a case of the test suite (`tests/catalogue.py`): the test runs it and",
        "checks the exit code (or the exception) and a fragment of the message.",
        "",
        "Exit codes of the `flatres` command: **0** ok, **1** runtime failure (a solver, a file system, a lock",
        "held), **2** usage (an argument, option, configuration key or input file is bad), **3** the model",
        "(Assumptions 2 and 3) or a reference failed its check, **4** a NaN or an infinity reached a result.",
        "Errors are one line, `flatres: error: …`; `--debug` shows the traceback.",
        "",
    ]
    topics: list[str] = []
    for c in CASES:
        if c.topic not in topics:
            topics.append(c.topic)
    for topic in topics:
        lines += [f"## {topic[0].upper() + topic[1:]}", "", "| what | how it is refused | the message says |",
                  "|---|---|---|"]
        for c in (c for c in CASES if c.topic == topic):
            if c.argv is not None:
                how = f"exit code {c.code}"
            else:
                err = c.error if isinstance(c.error, str) else c.error.__name__
                how = f"`{err}`"
            frag = c.fragment.replace("{tmp}", "DIR").replace("|", "\\|")
            note = f" ({c.note})" if c.note else ""
            lines.append(f"| {c.what}{note} | {how} | `{frag}` |")
        lines.append("")
    lines.append(f"{len(CASES)} cases in all.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(render(), end="")
