"""``flatres export``: the flatness controller of Section 6 as standalone C equals the Python controller.

The sequences are 1400 updates of the circle (a closed loop of the Python controller records the
measurements); the C harness and the Python controller replay the same sequence and must agree to
1e-12 on every input, every controller state and every status, with the non-finite policy "hold"
and "raise" applied in C as :meth:`FlatnessController.__call__` applies it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess

import numpy as np
import pytest

from flatres.checkpoints import load_checkpoint, save_checkpoint
from flatres.cli import main
from flatres.config import with_overrides
from flatres.control.export import (
    ExportedController,
    export_controller,
    init_function,
    read_output,
    write_sequence,
)
from flatres.control.flat import FlatnessController
from flatres.errors import FlatresError, NonFiniteError
from flatres.experiments.closed_loop import flat_design, simulate_closed_loop
from flatres.plugins import get_system
from flatres.train import TrainReport

from .conftest import random_residual

CC = os.environ.get("CC") or "cc"
needs_cc = pytest.mark.skipif(shutil.which(CC) is None, reason=f"no C compiler {CC!r}")
K = 1400
TOL = 1e-12


@dataclasses.dataclass
class Case:
    plugin: object
    cfg: object
    system: object
    residual: object
    jets: np.ndarray
    meas: np.ndarray
    kind: str = "paper"

    def controller(self, backend: str = "function", on_nonfinite: str = "hold") -> FlatnessController:
        cl = self.cfg.closed_loop
        d = flat_design(self.system, cl, kind=self.kind, residual=self.residual,
                        references=self.plugin.references(self.cfg))
        return FlatnessController(self.system, self.residual, d, "observer" if d.kind == "lqg" else cl.flat_state,
                                  backend, on_nonfinite=on_nonfinite)


def _case(name: str, config: str | None = None, sets: dict | None = None, residual=None, kind: str = "paper") -> Case:
    """The circle of ``name`` for ``K`` updates, measured in a closed loop of the Python controller (noise and
    the true plant of the configuration), with a random residual of seed 0."""
    plugin = get_system(name)
    cfg = plugin.config(config)
    if sets:
        cfg = with_overrides(cfg, sets)
    system = plugin.build(cfg)
    res = residual if residual is not None else random_residual(system)
    cl = cfg.closed_loop
    ref = next(r for r in plugin.references(cfg) if r.name == "circle")
    ref = dataclasses.replace(ref, duration=K * cl.dt)
    jets = ref.jet(cl.dt * np.arange(K), system.r)
    case = Case(plugin, cfg, system, res, jets, np.empty(0), kind)
    rec = case.controller()
    rec.reset(jets[0])
    xp0, _ = system.pf_to_plant()(*rec.flat_map.flat(jets[0]))
    meas = []

    def recording(m, jet):
        meas.append(np.array(m, float))
        return rec(m, jet)

    simulate_closed_loop(system, plugin.true_residual(cfg), recording, jets, ref, cl.dt, np.asarray(xp0).ravel(),
                         meas_noise_std=cl.meas_noise_std, input_noise_std=cl.input_noise_std, seed=0)
    case.meas = np.array(meas)
    return case


def _python(ctrl: FlatnessController, jets: np.ndarray, meas: np.ndarray):
    """Replay on the Python controller: inputs (NaN where it raised), states, the non-finite updates, clipped flags."""
    ctrl.reset(jets[0])
    init = (ctrl._u_last.copy(), ctrl.state.copy())  # the held input and the state that reset sets
    U, S, raised, clipped = [], [], [], []
    for k in range(len(jets)):
        try:
            U.append(ctrl(meas[k], jets[k]))
            raised.append(False)
        except NonFiniteError:
            U.append(np.full(ctrl.system.plant.n_u if ctrl.system.plant else ctrl.system.m, np.nan))
            raised.append(True)
        S.append(ctrl.state.copy())
        clipped.append(ctrl.last_clipped)
    return init, np.array(U), np.array(S), np.array(raised), np.array(clipped)


def _assert_close(a, b, what):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape, what
    same_nan = np.isnan(a) == np.isnan(b)
    assert same_nan.all(), f"{what}: NaN at different places"
    d = np.abs(np.where(np.isnan(a), 0.0, a - b))
    assert d.max(initial=0.0) <= TOL, f"{what}: max difference {d.max():.3g} at {np.unravel_index(d.argmax(), d.shape)}"


@pytest.fixture(scope="module")
def quad():
    return _case("quad2d", "paper")


@pytest.fixture(scope="module")
def quad_export(quad, tmp_path_factory):
    if shutil.which(CC) is None:
        pytest.skip(f"no C compiler {CC!r}")
    ex = export_controller(quad.controller(on_nonfinite="hold"), tmp_path_factory.mktemp("quad2d"))
    ex.build()
    return ex


# --------------------------------------------------------------------------- no compiler needed
@pytest.mark.parametrize("name,sets", [("quad2d", None), ("quad2d", {"closed_loop.flat_state": "forward-map"}),
                                       ("unicycle", {"closed_loop.flat_state": "forward-map"})])
def test_the_init_function_is_reset(name, sets):
    """``init_function`` gives the state and the held input that ``FlatnessController.reset`` sets."""
    plugin = get_system(name)
    cfg = with_overrides(plugin.config(None), sets) if sets else plugin.config(None)
    system = plugin.build(cfg)
    cl = cfg.closed_loop
    ctrl = FlatnessController(system, random_residual(system), flat_design(system, cl, kind="paper"), cl.flat_state,
                              "function")
    jet0 = plugin.references(cfg)[0].jet(0.7, system.r)[0]
    ctrl.reset(jet0)
    st0, u_hold, status = init_function(ctrl)(jet0)
    assert int(status) == 0
    np.testing.assert_allclose(np.asarray(st0).ravel(), ctrl.state, rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(u_hold).ravel(), ctrl._u_last, rtol=0, atol=1e-13)
    bad = jet0.copy()
    bad[-1] = np.nan
    assert int(init_function(ctrl)(bad)[2]) & 2


def test_the_sequence_file_format(tmp_path):
    """The sequence file is the documented little-endian layout; a mismatched one is refused."""
    p = write_sequence(tmp_path / "s.bin", np.arange(3.0), np.ones((2, 4)), np.full((2, 3), 2.0))
    raw = p.read_bytes()
    assert raw[:8] == b"FLATRSEQ" and len(raw) == 32 + 8 * (3 + 2 * (4 + 3))
    assert np.frombuffer(raw[8:24], "<u4").tolist() == [1, 4, 3, 0] and np.frombuffer(raw[24:32], "<u8")[0] == 2
    assert np.frombuffer(raw, "<f8", offset=32)[:5].tolist() == [0, 1, 2, 1, 1]
    with pytest.raises(ValueError, match="ref_jet0 has 2 entries"):
        write_sequence(tmp_path / "t.bin", np.zeros(2), np.ones((2, 4)), np.ones((2, 3)))
    (tmp_path / "o.bin").write_bytes(b"FLATROUT" + b"\0" * 4)
    with pytest.raises(FlatresError, match="shorter than"):
        read_output(tmp_path / "o.bin")


# --------------------------------------------------------------------------- C against Python
@needs_cc
def test_c_equals_python_on_the_circle(quad, quad_export):
    """1400 updates of the quadrotor's circle: every input, state, status and clipped flag as in Python
    (generated C through the buffer API, and the interpreted Function)."""
    out = quad_export.run(quad.jets[0], quad.meas, quad.jets)
    assert out.init_status == 0 and out.u.shape == (K, 2) and out.state.shape == (K, 8)
    assert not out.status.any()
    for backend in ("c", "function"):
        ctrl = quad.controller(backend)
        (u0, s0), U, S, raised, clipped = _python(ctrl, quad.jets, quad.meas)
        _assert_close(out.init_u, u0, f"{backend}: held input after init")
        _assert_close(out.init_state, s0, f"{backend}: state after init")
        _assert_close(out.u, U, f"{backend}: inputs")
        _assert_close(out.state, S, f"{backend}: controller states")
        assert not raised.any() and np.array_equal(out.clipped, clipped)
    assert np.ptp(out.u[:, 1]) > 1e-3  # the sequence exercises the controller (the torque varies)


@needs_cc
def test_hold_in_c_is_the_python_hold(quad, quad_export):
    """One NaN measurement: the C update reports status bit 1, applies the last finite input again and keeps
    its state, exactly as the Python controller with on_nonfinite='hold'."""
    meas = quad.meas.copy()
    meas[700, 2] = np.nan
    out = quad_export.run(quad.jets[0], meas, quad.jets, policy="hold")
    ctrl = quad.controller(on_nonfinite="hold")
    _, U, S, _, clipped = _python(ctrl, quad.jets, meas)
    assert ctrl.nonfinite_events == 1
    assert out.status[700] & 1 and not np.delete(out.status, 700).any()
    assert np.array_equal(out.u[700], out.u[699]) and np.array_equal(out.state[700], out.state[699])
    _assert_close(out.u, U, "inputs")
    _assert_close(out.state, S, "controller states")
    assert np.array_equal(out.clipped, clipped)


@needs_cc
def test_raise_in_c_gives_nan_never_a_limit(quad, quad_export):
    """With on_nonfinite='raise' the C update returns the status with NaN inputs (never the actuator limit that
    fmin/fmax make of a NaN) and an unchanged state, where Python raises NonFiniteError; later updates agree."""
    meas = quad.meas.copy()
    meas[700, 0] = np.nan
    out = quad_export.run(quad.jets[0], meas, quad.jets, policy="raise")
    _, U, S, raised, _ = _python(quad.controller(on_nonfinite="raise"), quad.jets, meas)
    assert np.flatnonzero(raised).tolist() == [700] == np.flatnonzero(out.status).tolist()
    assert out.status[700] & 1 and np.isnan(out.u[700]).all()
    assert np.array_equal(out.state[700], out.state[699])
    _assert_close(out.u, U, "inputs")
    _assert_close(out.state, S, "controller states")


@needs_cc
@pytest.mark.parametrize("name,config", [("unicycle", None), ("quad2d", "paper")])
def test_forward_map_source(name, config, tmp_path):
    """The forward-map flat state: no controller state (unicycle, n_state = 0) or the thrust's extension states
    integrated and clipped by the controller (quadrotor); C equals Python on the 1400 updates."""
    case = _case(name, config, {"closed_loop.flat_state": "forward-map"})
    ex = export_controller(case.controller(), tmp_path)
    assert ex.n_state == (0 if name == "unicycle" else 2)
    out = ex.run(case.jets[0], case.meas, case.jets)
    _, U, S, raised, clipped = _python(case.controller(), case.jets, case.meas)
    assert not raised.any() and not out.status.any()
    _assert_close(out.u, U, "inputs")
    _assert_close(out.state, S, "controller states")
    assert np.array_equal(out.clipped, clipped)


DRIVER = r"""
#include <math.h>
#include <stdio.h>
#include "P.h"
int main(void) {
    static P_t c;
    double ref[PU_N_REF], meas[PU_N_MEAS], u[PU_N_U];
    int i, s;
    for (i = 0; i < PU_N_REF; ++i) ref[i] = 0.5 + 0.1 * i;
    for (i = 0; i < PU_N_MEAS; ++i) meas[i] = 0.3;
    c.initialised = 0;
    s = P_update(&c, meas, ref, u);
    printf("%d %d\n", s, isnan(u[0]) != 0);
    ref[0] = NAN;
    s = P_init(&c, ref);
    printf("%d %d\n", s, P_update(&c, meas, ref, u));
    ref[0] = 0.5;
    printf("%d %d\n", P_init(&c, ref), c.on_nonfinite);
    ref[PU_N_REF - 1] = INFINITY;
    s = P_update(&c, meas, ref, u);
    printf("%d %d %ld\n", s, isnan(u[0]) != 0, c.updates);
    c.on_nonfinite = PU_HOLD;
    s = P_update(&c, meas, ref, u);
    printf("%d %d %ld %ld\n", s, u[0] == c.u_last[0], c.updates, c.nonfinite_events);
    return 0;
}
"""


@needs_cc
def test_the_c_interface(tmp_path):
    """A program written against the header: update before init (8, NaN), init on a NaN jet (bit 2, stays
    uninitialised), an infinite reference (bit 2) under the exported 'raise' and then under 'hold'."""
    case = get_system("unicycle")
    cfg = with_overrides(case.config(None), {"closed_loop.flat_state": "forward-map"})
    system = case.build(cfg)
    cl = cfg.closed_loop
    ctrl = FlatnessController(system, random_residual(system), flat_design(system, cl, kind="paper"), cl.flat_state,
                              "function")
    ex = export_controller(ctrl, tmp_path, prefix="uni")
    ex.build()
    export_controller(ctrl, tmp_path, prefix="uni")  # again: the harness built from the first is stale
    assert not (tmp_path / "harness").exists()
    (tmp_path / "driver.c").write_text(DRIVER.replace("PU_", "UNI_").replace("P_", "uni_").replace("P.h", "uni.h"))
    subprocess.run([CC, "-std=c99", "-O1", "-o", "driver", "driver.c", "uni.c", "-lm"], cwd=tmp_path, check=True)
    lines = subprocess.run([str(tmp_path / "driver")], capture_output=True, text=True, check=True).stdout.split("\n")
    # 6 = 2 (the reference) + 4 (the state and input computed from it)
    assert lines[:5] == ["8 1", "6 8", "0 0", "6 1 0", "6 1 1 1"]
    assert ex.prefix == "uni" and "uni_update" in ex.header.read_text()


@needs_cc
def test_the_harness_refuses_a_sequence_of_another_controller(quad_export, tmp_path):
    with pytest.raises(FlatresError, match="this controller takes 6 and 10"):
        quad_export.run(np.zeros(10), np.zeros((3, 4)), np.zeros((3, 10)))
    seq = write_sequence(tmp_path / "s.bin", np.zeros(10), np.zeros((3, 6)), np.zeros((3, 10)))
    seq.write_bytes(seq.read_bytes()[:-8])
    proc = subprocess.run([str(quad_export.out_dir / "harness"), "run", str(seq), str(tmp_path / "o.bin")],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "truncated" in proc.stderr and not (tmp_path / "o.bin").exists()


# --------------------------------------------------------------------------- the command
def _checkpoint(tmp_path, name, residual, cfg):
    rep = TrainReport(seed=0, n_train=10, n_val=2, epochs=1, train_loss=[0.5], val_loss=[0.5], wall_time_s=1.0,
                      targets="rk4")
    return save_checkpoint(tmp_path / f"{name}.pt", residual, system=name, config=cfg.model_dump(mode="json"),
                           report=rep)


def test_export_command_refuses_bad_arguments(tmp_path, capsys):
    plugin = get_system("unicycle")
    cfg = plugin.config(None)
    ckpt = _checkpoint(tmp_path, "unicycle", random_residual(plugin.build(cfg)), cfg)
    out = tmp_path / "out"
    assert main(["export", "quad2d", "--checkpoint", str(ckpt), "--out", str(out)]) == 2
    assert "a model of system 'unicycle', not 'quad2d'" in capsys.readouterr().err
    assert main(["export", "unicycle", "--checkpoint", str(ckpt), "--set", "params.a_max=9", "--out", str(out)]) == 2
    assert "trained on the nominal model with a_max=" in capsys.readouterr().err
    assert main(["export", "unicycle", "--checkpoint", str(ckpt), "--prefix", "2x", "--out", str(out)]) == 2
    assert "--prefix" in capsys.readouterr().err
    assert main(["export", "unicycle", "--checkpoint", str(tmp_path / "no.pt"), "--out", str(out)]) == 2
    assert "no such file" in capsys.readouterr().err
    assert not out.exists()


@needs_cc
@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_export_command_writes_a_folder_that_make_builds(tmp_path, capsys):
    plugin = get_system("unicycle")
    cfg = plugin.config(None)
    ckpt = _checkpoint(tmp_path, "unicycle", random_residual(plugin.build(cfg), seed=3), cfg)
    out = tmp_path / "c"
    # the random residual is full lower-triangular: the configuration declares that structure too
    assert main(["export", "unicycle", "--checkpoint", str(ckpt), "--set", "closed_loop.on_nonfinite=hold",
                 "--set", 'residual={"1": [1], "2": [1, 2]}', "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["compile"] == "cc -O2 -fno-math-errno -o harness main.c flatres_unicycle.c -lm"
    assert sorted(p.name for p in out.iterdir()) == ["Makefile", "README.txt", "export.json", "flatres_unicycle.c",
                                                    "flatres_unicycle.h", "main.c"]
    assert printed["compile"] in (out / "README.txt").read_text()
    header = (out / "flatres_unicycle.h").read_text()
    assert "#define FLATRES_UNICYCLE_ON_NONFINITE_DEFAULT FLATRES_UNICYCLE_HOLD" in header
    subprocess.run(["make", "-s", f"CC={CC}"], cwd=out, check=True, capture_output=True)
    ex = ExportedController.load(out)
    # the LQG design (the default): the predicted flat state (4), the held chain input (2) and plant input (2), the
    # integral of the flat output's error (2)
    assert (ex.n_meas, ex.n_ref, ex.n_u, ex.n_state, ex.on_nonfinite) == (4, 6, 2, 10, "hold")
    res, _ = load_checkpoint(ckpt)
    case = _case("unicycle", None, {"closed_loop.on_nonfinite": "hold"}, residual=res, kind="lqg")
    case.meas[5, 3] = np.inf
    out_c = ex.run(case.jets[0], case.meas, case.jets)  # the exported default: hold
    _, U, S, _, _ = _python(case.controller(on_nonfinite="hold"), case.jets, case.meas)
    assert out_c.status[5] & 1 and np.array_equal(out_c.u[5], out_c.u[4])
    _assert_close(out_c.u, U, "inputs")
    _assert_close(out_c.state, S, "controller states")
