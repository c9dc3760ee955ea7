"""Files, checkpoints and runs (issue 17, §1.2–§1.9 and §4): what a checkpoint may be used for, reuse by seed,
huge seed counts, a Ray address with nothing behind it, SIGTERM and Ctrl-C with worker processes, the run lock
while workers live, ``--out`` over a device or FIFO, the export manifest, stale results, a full disk, and
checkpoints with a bad normalisation or a huge architecture.

The functions without a ``test_`` prefix are cases of the refusal catalogue (``tests/catalogue.py``)."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from flatres.checkpoints import check_compatible, compatibility_difference, load_checkpoint, save_checkpoint
from flatres.cli import build_parser, main
from flatres.errors import CheckpointError, FlatresError, UsageError
from flatres.files import (
    LOCK_NAME,
    RUN_LOCK_ENV,
    RunLock,
    all_or_none,
    atomic_file,
    check_output_file,
    retire_stale,
    write_atomic,
)
from flatres.plugins import get_system
from flatres.residual import NeuralResidual, ResidualStructure
from flatres.resolve import resolve_config
from flatres.train import TrainReport, residual_skeleton

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- helpers
def _report(seed: int = 0) -> TrainReport:
    return TrainReport(seed=seed, n_train=10, n_val=2, epochs=1, train_loss=[0.5], val_loss=[0.5], wall_time_s=1.0,
                       targets="rk4")


def _checkpoint(path: Path, config: str | None = None, sets: dict | None = None, system: str = "quad2d",
                seed: int = 0) -> Path:
    """An untrained checkpoint of ``system`` written as ``flatres train`` writes one, for configuration ``config``
    with the overrides ``sets`` (no training: only what it records matters here)."""
    plugin = get_system(system)
    cfg = resolve_config(plugin, config, overrides=sets or None)
    res = residual_skeleton(plugin.build(cfg), plugin.residual_structure(cfg), cfg.train)
    res.module.double()
    return save_checkpoint(path, res, system=system, config=cfg.model_dump(mode="json"), report=_report(seed))


def _cli(argv: list[str]):
    """Run a command as ``flatres`` does, but let its error propagate (the catalogue checks the class)."""
    args = build_parser().parse_args(argv)
    return args.fn(args)


def _crafted(path: Path, meta: dict, state: dict) -> Path:
    torch.save({"format": 2, "meta": json.dumps(meta), "state_dict": state}, path)
    return path


def _tiny_meta(hidden=(4,)) -> tuple[dict, dict]:
    res = NeuralResidual(ResidualStructure(r=4, blocks={2: (2,)}), 2, list(hidden), "gelu")
    res.module.double()
    state = {k: v.detach().clone() for k, v in res.state_dict().items()}
    meta = {"system": "quad2d", "structure": res.structure.model_dump(mode="json"), "m": 2, "hidden": list(hidden),
            "activation": "gelu", "periodic": None, "layout": {k: list(v.shape) for k, v in state.items()},
            "config": {}, "report": None, "flatres_version": "test"}
    return meta, state


# --------------------------------------------------------------------------- catalogue cases (§1.2, §1.4, §1.7, §4)
def plan_with_other_params(tmp):
    """§1.2: ``plan --checkpoint`` of a model trained with ``params.mass=3``."""
    ckpt = _checkpoint(tmp / "mass3.pt", sets={"params.mass": 3})
    _cli(["plan", "quad2d", "--from", "px=0,py=0", "--to", "px=1,py=0", "--duration", "3", "--checkpoint", str(ckpt),
          "--out", str(tmp / "p")])


def plan_with_other_configuration(tmp):
    """§1.2: ``plan --checkpoint`` of a model of configuration ``paper-text``."""
    ckpt = _checkpoint(tmp / "text.pt", config="paper-text")
    _cli(["plan", "quad2d", "--from", "px=0,py=0", "--to", "px=1,py=0", "--duration", "3", "--checkpoint", str(ckpt),
          "--out", str(tmp / "p")])


def compose_with_other_configuration(tmp):
    """§1.2: the Python API composing a checkpoint path of another configuration."""
    import flatres

    flatres.system("quad2d").compose(str(_checkpoint(tmp / "text.pt", config="paper-text")))


def train_out_fifo(tmp):
    """§1.7: ``train --out`` naming a FIFO (it would be replaced by a regular file)."""
    fifo = tmp / "fifo"
    os.mkfifo(fifo)
    _cli(["train", "quad2d", "--n-trajectories", "4", "--epochs", "1", "--set", "data.duration=0.05",
          "--out", str(fifo)])


def out_device(tmp):
    """§1.7: an output file that is a device (only checked: nothing is written)."""
    check_output_file("/dev/null")


def export_over_user_files(tmp):
    """§1.8: ``export --out DIR`` where DIR holds the user's own ``main.c``."""
    ckpt = _checkpoint(tmp / "u.pt", system="unicycle")
    out = tmp / "c"
    out.mkdir()
    (out / "main.c").write_text("int main(void) { return 0; }  /* mine */\n")
    try:
        _cli(["export", "unicycle", "--checkpoint", str(ckpt), "--out", str(out)])
    finally:
        assert (out / "main.c").read_text().endswith("/* mine */\n")


def train_disk_full(tmp):
    """§4: ``train`` on a full disk (the checkpoint's write fails with ENOSPC)."""
    import flatres.files as files

    real = files.os.fsync

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    files.os.fsync = full
    try:
        _cli(["train", "quad2d", "--n-trajectories", "4", "--epochs", "1", "--set", "data.duration=0.05", "--quiet",
              "--out", str(tmp / "m.pt")])
    finally:
        files.os.fsync = real
        assert not (tmp / "m.pt").exists() and not list(tmp.glob(".m.pt.*"))


def checkpoint_std_zero(tmp):
    """§4: a checkpoint whose normalisation standard deviation is 0."""
    meta, state = _tiny_meta()
    state["2.in_std"][1] = 0.0
    load_checkpoint(_crafted(tmp / "std0.pt", meta, state))


def checkpoint_huge_hidden(tmp):
    """§4: a checkpoint declaring hidden sizes of 10⁹ (refused before the network is built)."""
    meta, state = _tiny_meta()
    meta["hidden"] = [10**9]
    load_checkpoint(_crafted(tmp / "huge.pt", meta, state))


# --------------------------------------------------------------------------- §1.2 one check for every command
def test_export_plan_and_the_api_refuse_a_checkpoint_of_other_params_or_configuration(tmp_path, capsys):
    mass3 = _checkpoint(tmp_path / "mass3.pt", sets={"params.mass": 3})
    text = _checkpoint(tmp_path / "text.pt", config="paper-text")
    plan = ["plan", "quad2d", "--from", "px=0,py=0", "--to", "px=1,py=0", "--duration", "3", "--out",
            str(tmp_path / "p")]
    for argv in (plan, ["export", "quad2d", "--out", str(tmp_path / "c")]):
        assert main([*argv, "--checkpoint", str(mass3)]) == 2
        assert f"--checkpoint {mass3} was trained on the nominal model with mass=3.0; configuration paper has " \
               "mass=1.0" in capsys.readouterr().err
        assert main([*argv, "--checkpoint", str(text)]) == 2
        assert f"--checkpoint {text} was trained with configuration 'paper-text', not 'paper'" in \
               capsys.readouterr().err
    assert not (tmp_path / "p").exists() and not (tmp_path / "c").exists()  # refused before any output
    # the same checkpoint with the configuration it was trained for passes the check
    plugin = get_system("quad2d")
    check_compatible(load_checkpoint(text)[1], plugin, resolve_config(plugin, "paper-text"))
    check_compatible(load_checkpoint(mass3)[1], plugin, resolve_config(plugin, None, overrides={"params.mass": 3}))


def test_the_check_compares_system_record_structure_and_inputs():
    plugin = get_system("quad2d")
    cfg = plugin.config()
    meta = {"system": "quad2d", "config": cfg.model_dump(mode="json"),
            "structure": plugin.residual_structure(cfg).model_dump(mode="json"), "m": 2}
    assert compatibility_difference(meta, plugin, cfg) is None
    assert "is a model of system 'unicycle', not 'quad2d'" in compatibility_difference(
        {**meta, "system": "unicycle"}, plugin, cfg)
    assert "records no configuration" in compatibility_difference({**meta, "config": {}}, plugin, cfg)
    other = ResidualStructure(r=4, blocks={2: (1, 2)}).model_dump(mode="json")
    assert "has the residual structure {2: [1, 2]} (r = 4); configuration paper has {2: [2]}" in \
           compatibility_difference({**meta, "structure": other}, plugin, cfg)
    assert "has m = 3 inputs" in compatibility_difference({**meta, "m": 3}, plugin, cfg)
    with pytest.raises(CheckpointError, match="^--checkpoint M.pt is a model of system 'unicycle'"):
        check_compatible({**meta, "system": "unicycle"}, plugin, cfg, "--checkpoint M.pt")


def test_evaluation_params_do_not_make_a_model_incompatible():
    """The manipulator's closed-loop noise and controller rates set only the evaluation: a model trained beside one
    noise level is a model of the configuration at another; a parameter of the nominal model still refuses it."""
    plugin = get_system("manipulator")
    cfg = plugin.config()
    meta = {"system": "manipulator", "config": cfg.model_dump(mode="json"),
            "structure": plugin.residual_structure(cfg).model_dump(mode="json"), "m": plugin.build(cfg).m}
    quiet = resolve_config(plugin, None, overrides={"params.noise_q": 1e-5, "params.noise_dq": 1e-4,
                                                     "params.controller_rates": "100, 80"})
    assert quiet.params["derived_meas_noise_std"] != cfg.params["derived_meas_noise_std"]
    assert compatibility_difference(meta, plugin, quiet) is None
    lighter = resolve_config(plugin, None, overrides={"params.payload_mass": 0.1})
    assert "payload_mass=0.3" in compatibility_difference(meta, plugin, lighter)
    assert "noise_q" in plugin.evaluation_params and "payload_mass" not in plugin.evaluation_params
    # a run's models are reused (and a sweep's cache shared) across evaluation settings, not across a model's
    from flatres.experiments.reproduce import training_key_hash

    assert training_key_hash(quiet) == training_key_hash(cfg) != training_key_hash(lighter)


# --------------------------------------------------------------------------- §1.3 reuse checks the seed
@pytest.fixture(scope="module")
def tiny():
    """quad2d's paper configuration shrunk to a one-second training: 4 trajectories of 5 steps, 1 epoch."""
    return resolve_config(get_system("quad2d"), None, overrides={"data.n_trajectories": 4, "data.duration": 0.05,
                                                                 "train.epochs": 1, "train.hidden": [8]})


def test_a_copy_of_another_seeds_model_is_retrained(tmp_path, tiny, capsys):
    from flatres.experiments.reproduce import trained_model

    res0, _, reused = trained_model("quad2d", tiny, 0, tmp_path)
    assert not reused
    shutil.copy(tmp_path / "paper-seed0.pt", tmp_path / "paper-seed1.pt")
    capsys.readouterr()
    res1, _, reused = trained_model("quad2d", tiny, 1, tmp_path)
    err = capsys.readouterr().err.strip().splitlines()
    assert not reused and err == [f"checkpoint {tmp_path / 'paper-seed1.pt'} differs from the configuration (seed 0 in "
                                  "the checkpoint, 1 wanted (a copy of another seed's model)); retraining"]
    assert load_checkpoint(tmp_path / "paper-seed1.pt")[1]["report"]["seed"] == 1  # overwritten by seed 1's model
    w0, w1 = (r.module["2"].layers[0].weight for r in (res0, res1))
    assert not torch.equal(w0, w1)
    # seed 1's own checkpoint is reused from now on, silently
    _, _, reused = trained_model("quad2d", tiny, 1, tmp_path)
    assert reused and capsys.readouterr().err == ""


def test_reuse_checks_the_configuration_name_except_by_training_key(tmp_path, tiny, capsys):
    from flatres.experiments.reproduce import reusable_model

    save_checkpoint(tmp_path / "paper-seed0.pt", residual_skeleton(
        get_system("quad2d").build(tiny), get_system("quad2d").residual_structure(tiny), tiny.train),
        system="quad2d", config={**tiny.model_dump(mode="json"), "name": "mine"}, report=_report(0))
    res, _, why = reusable_model("quad2d", tiny, 0, tmp_path)
    assert res is None and why.endswith("differs from the configuration (it was trained with configuration 'mine', "
                                        "not 'paper'); retraining")
    no_seed = tmp_path / "other"
    save_checkpoint(no_seed / "paper-seed0.pt", residual_skeleton(
        get_system("quad2d").build(tiny), get_system("quad2d").residual_structure(tiny), tiny.train),
        system="quad2d", config=tiny.model_dump(mode="json"))
    assert "it records no seed; seed 0 is wanted" in reusable_model("quad2d", tiny, 0, no_seed)[2]


# --------------------------------------------------------------------------- §1.5 a Ray address with nothing behind it
def test_a_ray_address_that_hangs_is_given_up_within_the_timeout():
    from flatres.experiments import executor

    class HangingRay:
        def init(self, **kwargs):
            time.sleep(30)

    t0 = time.monotonic()
    with pytest.raises(UsageError, match="^--address 10.0.0.1:6379: something accepts connections there, but no Ray "
                                         "cluster answered within 0.5 s"):
        executor._init_within(HangingRay(), {"address": "10.0.0.1:6379"}, 0.5)
    assert time.monotonic() - t0 < 5


@pytest.mark.parametrize("address, fragment", [
    ("127.0.0.1:1", "--address 127.0.0.1:1: nothing is listening at 127.0.0.1:1 (Connection refused)"),
    ("ray://127.0.0.1:1", "--address ray://127.0.0.1:1: nothing is listening at 127.0.0.1:1"),
    ("nowhere", "--address nowhere: expected HOST:PORT"),
    ("127.0.0.1:99999", "--address 127.0.0.1:99999: expected HOST:PORT"),
])
def test_a_ray_address_is_probed_before_ray_starts(address, fragment):
    from flatres.experiments.executor import check_executor_options

    t0 = time.monotonic()
    with pytest.raises(UsageError) as info:
        check_executor_options("ray", address)
    assert fragment in str(info.value) and time.monotonic() - t0 < 10


# --------------------------------------------------------------------------- §1.6 SIGTERM, Ctrl-C and the lock
WORKERS_SCRIPT = textwrap.dedent("""
    import signal
    import sys
    from pathlib import Path

    # Ctrl-C as in a terminal: a suite started in the background of a non-interactive shell (`./run test &`)
    # inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler
    signal.signal(signal.SIGINT, signal.default_int_handler)
    from flatres.experiments.executor import LocalExecutor, stop_on_sigterm
    from flatres.files import RunLock
    from tests.run_jobs import marked_sleep

    out = Path(sys.argv[1])
    try:
        with stop_on_sigterm("test"), RunLock(out, "test run"), LocalExecutor(2) as ex:
            ex.map(marked_sleep, [str(out / f"started-{i}") for i in range(6)], progress=False)
    except KeyboardInterrupt:
        sys.exit(130)
    print("finished")
""")


def _children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    if int(fh.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(d))
            except (OSError, ValueError, IndexError):
                pass
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _start_workers(out: Path):
    proc = subprocess.Popen([sys.executable, "-c", WORKERS_SCRIPT, str(out)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 300  # a hang guard: the workers start in ~10 s
    while len(list(out.glob("started-*"))) < 2:  # both workers run a task; four are queued
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    workers = [p for p in _children(proc.pid) if _alive(p)]
    return proc, workers


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_ends_the_workers_at_once_and_no_queued_task_starts(tmp_path, sig, code):
    out = tmp_path / "out"
    proc, workers = _start_workers(out)
    assert len(workers) >= 2
    t0 = time.monotonic()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    took = time.monotonic() - t0
    assert proc.returncode == code, err
    assert took < 30, f"took {took:.1f} s to stop"  # a hang guard: the tasks run 60 s, stopping takes ~2 s
    time.sleep(0.5)
    assert not [p for p in workers if _alive(p)], "a worker outlived the command"
    assert sorted(p.name for p in out.glob("started-*")) == ["started-0", "started-1"]  # nothing queued started
    assert not (out / LOCK_NAME).exists()
    if sig == signal.SIGTERM:
        assert "test: terminated (SIGTERM); ending the worker processes" in err


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
def test_the_lock_is_not_taken_over_while_a_worker_of_a_dead_run_lives(tmp_path):
    out = tmp_path / "out"
    proc, workers = _start_workers(out)
    proc.kill()  # SIGKILL: no handler runs, the workers are orphaned and go on
    proc.wait()
    try:
        with pytest.raises(FlatresError, match=r"the flatres run that locked it \(PID \d+ .*\) is gone, but its worker "
                                               r"processes \(PIDs [\d ]+\) still hold"):
            RunLock(out, "second run").acquire()
        assert json.loads((out / LOCK_NAME).read_text())["command"] == "test run"  # left alone
    finally:
        for p in workers:
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + 30
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    with RunLock(out, "third run"):  # every process of the first run is gone: the stale lock is taken over
        assert json.loads((out / LOCK_NAME).read_text())["command"] == "third run"


def test_the_lock_tells_its_workers_where_it_is(tmp_path):
    before = os.environ.get(RUN_LOCK_ENV)
    with RunLock(tmp_path / "o"):
        assert os.environ[RUN_LOCK_ENV] == str((tmp_path / "o" / LOCK_NAME).absolute())
    assert os.environ.get(RUN_LOCK_ENV) == before


# --------------------------------------------------------------------------- §1.7 --out over a device or FIFO
def test_no_write_replaces_a_fifo_or_a_folder(tmp_path):
    fifo = tmp_path / "open_loop.json"
    os.mkfifo(fifo)
    with pytest.raises(UsageError, match=r"open_loop.json: it is a FIFO \(named pipe\), not a regular file"):
        write_atomic(fifo, "{}")
    assert fifo.is_fifo() and sorted(p.name for p in tmp_path.iterdir()) == ["open_loop.json"]
    (tmp_path / "d").mkdir()
    with pytest.raises(UsageError, match="it is a folder"):
        with atomic_file(tmp_path / "d") as fh:
            fh.write(b"x")
    with pytest.raises(UsageError, match=r"^--out /dev/null: it is a character device, not a regular file"):
        check_output_file("/dev/null")
    check_output_file(tmp_path / "new.pt")
    (tmp_path / "old.pt").write_text("x")
    check_output_file(tmp_path / "old.pt")


# --------------------------------------------------------------------------- §1.8 the export manifest
def test_export_keeps_the_users_files_and_replaces_its_own(tmp_path, capsys):
    ckpt = _checkpoint(tmp_path / "u.pt", system="unicycle")
    out = tmp_path / "c"
    out.mkdir()
    (out / "Makefile").write_text("all:\n\techo mine\n")
    (out / "harness").write_text("my harness")
    export = ["export", "unicycle", "--checkpoint", str(ckpt), "--out", str(out)]
    assert main(export) == 2
    assert f"--out {out} holds files that flatres did not write (Makefile, harness)" in capsys.readouterr().err
    assert (out / "Makefile").read_text() == "all:\n\techo mine\n" and (out / "harness").read_text() == "my harness"
    shutil.rmtree(out)
    assert main(export) == 0
    capsys.readouterr()
    first = sorted(p.name for p in out.iterdir())
    manifest = json.loads((out / "export.json").read_text())
    assert set(manifest["sha256"]) == set(manifest["files"]) == set(first) - {"export.json"}
    (out / "harness").write_text("built by make")  # what `make` leaves
    assert main([*export, "--prefix", "ctrl"]) == 0  # a re-export with another prefix replaces the first
    capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == ["Makefile", "README.txt", "ctrl.c", "ctrl.h", "export.json",
                                                    "main.c"]
    (out / "main.c").write_text((out / "main.c").read_text() + "/* my change */\n")
    (out / "notes.txt").write_text("mine")
    assert main(export) == 2
    assert "(main.c (changed since the export), notes.txt)" in capsys.readouterr().err
    assert main([*export, "--force"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["Makefile", "README.txt", "export.json", "flatres_unicycle.c",
                                                    "flatres_unicycle.h", "main.c", "notes.txt"]
    assert "my change" not in (out / "main.c").read_text() and (out / "notes.txt").read_text() == "mine"


# --------------------------------------------------------------------------- §1.9 stale results
def _results(out: Path, family: str, config: dict, **extra) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{family}.json").write_text(json.dumps({"config": config, **extra}))
    for ext in ("md", "png"):
        (out / f"{family}.{ext}").write_text(f"{family} {ext}")


def test_only_the_parts_own_results_made_with_other_settings_are_moved(tmp_path):
    cfg = resolve_config(get_system("quad2d"), None).model_dump(mode="json")
    derived = json.loads(json.dumps(cfg))
    derived["closed_loop"]["nmpc_strong"] = {**cfg["closed_loop"]["nmpc"], "horizon": 40}  # what a run derives
    out = tmp_path / "out"
    _results(out, "closed_loop", derived, seeds=[0, 1])
    _results(out, "open_loop", cfg, seeds=[0, 1])
    lines = []
    # the planning part writes planning.*: the closed loop of the same configuration stays, and so does the open loop
    assert retire_stale(out, ["planning"], json.dumps(cfg), {"seeds": [0, 1]}, say=lines.append) == []
    # the closed loop again with the same settings: its derived nmpc_strong is no difference, nothing is moved
    assert retire_stale(out, ["closed_loop"], json.dumps(cfg), {"seeds": [0, 1]}, say=lines.append) == []
    assert lines == []
    # the plugin tutorial: the closed loop with --duration 2 after the open loop
    short = json.loads(json.dumps(cfg))
    for r in short["references"]:
        r["duration"] = 2.0
    moved = retire_stale(out, ["closed_loop"], json.dumps(short), {"seeds": [0, 1]}, say=lines.append)
    assert sorted(p.name for p in moved) == ["closed_loop.json", "closed_loop.md", "closed_loop.png"]
    assert sorted(p.name for p in out.iterdir()) == ["open_loop.json", "open_loop.md", "open_loop.png", "stale"]
    assert len(lines) == 1 and lines[0].startswith("moved the earlier closed_loop results (closed_loop.json, "
                                                    "closed_loop.md, closed_loop.png) into ")
    assert lines[0].endswith("made with other settings (references.0.duration: null before, 2.0 now)")
    # other seeds are other results, kept
    moved = retire_stale(out, ["open_loop"], json.dumps(cfg), {"seeds": [0, 1, 2]}, say=lines.append)
    assert len(moved) == 3 and lines[-1].endswith("(seeds: [0, 1] before, [0, 1, 2] now)")


def test_a_sweep_keeps_its_figures_with_its_table(tmp_path):
    from flatres.experiments.sweep import retire_sweep

    cfg = resolve_config(get_system("quad2d"), None).model_dump(mode="json")
    out = tmp_path / "out"
    run = {"grid": {"train.epochs": [1, 2]}, "part": "open-loop", "seeds": [0]}
    _results(out, "sweep", cfg, **run)
    (out / "sweep_train.epochs.png").write_text("figure")
    assert retire_sweep(out, json.dumps(cfg), run) == []
    moved = retire_sweep(out, json.dumps(cfg), {**run, "grid": {"train.epochs": [1, 3]}})
    assert sorted(p.name for p in moved) == ["sweep.json", "sweep.md", "sweep.png", "sweep_train.epochs.png"]


# --------------------------------------------------------------------------- §4 a full disk
class _FullFile:
    """A file object whose writes fail as on a full disk after ``room`` bytes."""

    def __init__(self, fh, room: int):
        self.fh, self.room = fh, room

    def write(self, data):
        if len(data) > self.room:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.room -= len(data)
        return self.fh.write(data)

    def __getattr__(self, name):
        return getattr(self.fh, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.fh.close()


def _fill_disk(monkeypatch, after: str, room: int = 0):
    """Make every write of a file whose name contains ``after`` fail with ENOSPC."""
    import flatres.files as files

    real = files.os.fdopen

    def fdopen(fd, *a, **k):
        fh = real(fd, *a, **k)
        name = os.readlink(f"/proc/self/fd/{fd}") if Path("/proc/self/fd").is_dir() else ""
        return _FullFile(fh, room) if after in name else fh

    monkeypatch.setattr(files.os, "fdopen", fdopen)


def test_a_full_disk_names_the_checkpoint_and_leaves_nothing(tmp_path, monkeypatch):
    _fill_disk(monkeypatch, ".m.pt.", room=100)
    res = NeuralResidual(ResidualStructure(r=4, blocks={2: (2,)}), 2, [4], "gelu")
    with pytest.raises(FlatresError, match=rf"^cannot write {tmp_path / 'm.pt'}: no space left on device \(ENOSPC\); "
                                           "nothing of it was written"):
        save_checkpoint(tmp_path / "m.pt", res, system="quad2d", config={})
    assert list(tmp_path.iterdir()) == []


def test_a_parts_files_are_written_all_or_none(tmp_path, monkeypatch):
    out = tmp_path / "out"
    _results(out, "open_loop", {"old": True})
    before = {p.name: p.read_text() for p in out.iterdir()}
    _fill_disk(monkeypatch, ".open_loop.png.")
    with pytest.raises(FlatresError, match="open_loop.png: no space left on device"):
        with all_or_none(out, ["open_loop"]):
            write_atomic(out / "open_loop.json", '{"new": true}')
            write_atomic(out / "open_loop.md", "new md")
            write_atomic(out / "timing.json", "{}")  # not the family's: written at once
            write_atomic(out / "open_loop.png", b"\x89PNG new")
    assert {p.name: p.read_text() for p in out.iterdir() if p.name != "timing.json"} == before  # the old three
    assert sorted(p.name for p in out.iterdir()) == ["open_loop.json", "open_loop.md", "open_loop.png", "timing.json"]
    monkeypatch.undo()
    with all_or_none(out, ["open_loop"]):
        write_atomic(out / "open_loop.json", '{"new": true}')
        assert json.loads((out / "open_loop.json").read_text()) == {"config": {"old": True}}  # not yet
        write_atomic(out / "open_loop.md", "new md")
        write_atomic(out / "open_loop.png", b"new png")
    assert (out / "open_loop.md").read_text() == "new md" and not list(out.glob(".*.tmp"))


# --------------------------------------------------------------------------- §4 checkpoints
def test_a_bad_normalisation_or_a_huge_architecture_is_refused_on_load(tmp_path):
    meta, state = _tiny_meta()
    state["2.out_std"][0] = -1.0
    with pytest.raises(CheckpointError, match=r"its normalisation entry '2.out_std' holds -1, expected a standard "
                                              r"deviation > 0"):
        load_checkpoint(_crafted(tmp_path / "neg.pt", meta, state))
    meta, state = _tiny_meta()
    meta["hidden"] = [200_000, 200_000]
    with pytest.raises(CheckpointError, match=r"its architecture \(m = 2, hidden \[200000, 200000\]\) needs about "
                                              r"894 GiB of memory to build, above the budget of 8 GiB"):
        load_checkpoint(_crafted(tmp_path / "big.pt", meta, state))
    with pytest.raises(CheckpointError, match="above the budget of 1e-05 GiB"):  # 61 kB for hidden [512]
        load_checkpoint(_crafted(tmp_path / "small.pt", *_tiny_meta(hidden=(512,))), memory_budget_gb=1e-5)
    load_checkpoint(_crafted(tmp_path / "ok.pt", *_tiny_meta()))
