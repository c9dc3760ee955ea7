"""Checkpoints of Δ̂_Θ (Section 5): loading never runs code, every bad file is a CheckpointError naming the
path, and reproduce reuses a checkpoint only when its architecture matches the configuration."""

import json
import math
import os
import stat
from collections import OrderedDict

import pytest
import torch

from flatres import __version__
from flatres.checkpoints import CHECKPOINT_FORMAT, architecture_difference, load_checkpoint, save_checkpoint
from flatres.errors import CheckpointError
from flatres.experiments.reproduce import sample_data, trained_model
from flatres.plugins import get_system
from flatres.residual import NeuralResidual, ResidualStructure
from flatres.train import TrainReport, residual_skeleton, train_residual


def _residual(blocks=None, hidden=(8,), activation="gelu", r=4, m=2, seed=0):
    torch.manual_seed(seed)
    res = NeuralResidual(ResidualStructure(r=r, blocks=blocks or {2: (2,)}), m, list(hidden), activation)
    res.module.double()
    return res


def _report(wall=1.5):
    return TrainReport(seed=0, n_train=10, n_val=2, epochs=1, train_loss=[0.5], val_loss=[float("nan")],
                       wall_time_s=wall, targets="euler")


class _Mkdir:
    """A pickle payload: unpickling it calls ``os.mkdir(path)``."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (os.mkdir, (self.path,))


# --------------------------------------------------------------------------- the format
def test_round_trip_stores_the_architecture_as_plain_data(tmp_path):
    old = os.umask(0o022)
    try:
        res = _residual(blocks={2: (1, 2), 4: (3,)}, hidden=(6, 5), activation="tanh")
        path = save_checkpoint(tmp_path / "m" / "a.pt", res, system="quad2d", config={"a": [1, 2]},
                               report=_report())
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.pt"]
    raw = torch.load(path, weights_only=True)  # plain data: loads with the safe unpickler
    assert raw["format"] == CHECKPOINT_FORMAT == 2 and isinstance(raw["meta"], str)
    meta = json.loads(raw["meta"])
    assert meta["system"] == "quad2d" and meta["m"] == 2 and meta["hidden"] == [6, 5]
    assert meta["activation"] == "tanh" and meta["periodic"] is None and meta["flatres_version"] == __version__
    assert meta["structure"] == {"r": 4, "blocks": {"2": [1, 2], "4": [3]}, "lower_triangular": True}
    assert meta["layout"]["2.layers.0.weight"] == [6, 4] and meta["layout"]["4.in_mean"] == [2]
    assert meta["layout"] == {k: list(v.shape) for k, v in res.state_dict().items()}
    back, bmeta = load_checkpoint(path)
    assert bmeta["config"] == {"a": [1, 2]} and bmeta["report"]["wall_time_s"] == 1.5
    assert math.isnan(bmeta["report"]["val_loss"][0])
    assert architecture_difference(back, res) is None
    z = torch.randn(7, 4, dtype=torch.float64)
    with torch.no_grad():
        assert torch.equal(back.torch_block(2, z), res.torch_block(2, z))


def test_periodic_inputs_are_stored_and_passed_back(tmp_path, monkeypatch):
    """A residual with ``periodic`` (angle inputs as (cos, sin) features) keeps it through a checkpoint."""
    import flatres.checkpoints as checkpoints

    class PeriodicNR(NeuralResidual):
        def __init__(self, structure, m, hidden=(32,), activation="gelu", periodic=None):
            super().__init__(structure, m, hidden, activation)
            self.periodic = periodic or {}

    monkeypatch.setattr(checkpoints, "NeuralResidual", PeriodicNR)
    res = PeriodicNR(ResidualStructure(r=4, blocks={2: (1, 2)}), 2, [4], periodic={2: {1: 2 * math.pi}})
    path = save_checkpoint(tmp_path / "p.pt", res, system="unicycle", config={})
    back, meta = load_checkpoint(path)
    assert meta["periodic"] == {"2": {"1": 2 * math.pi}}
    assert isinstance(back, PeriodicNR) and back.periodic == {2: {1: 2 * math.pi}}
    plain = PeriodicNR(ResidualStructure(r=4, blocks={2: (1, 2)}), 2, [4])
    assert "periodic inputs" in architecture_difference(back, plain)
    assert "periodic inputs" in architecture_difference(plain, back)


def test_crafted_pickle_is_refused_and_its_payload_never_runs(tmp_path):
    live = tmp_path / "payload-ran-unsafely"
    armed = tmp_path / "demo.pt"
    torch.save({"format": 2, "x": _Mkdir(live)}, armed)
    torch.load(armed, weights_only=False)  # the payload is real: an unsafe load runs it
    assert live.is_dir()

    marker = tmp_path / "payload-ran"
    for name, write in (("zip.pt", lambda p: torch.save({"format": 2, "meta": "{}", "x": _Mkdir(marker)}, p)),
                        ("raw.pt", lambda p: p.write_bytes(__import__("pickle").dumps(_Mkdir(marker))))):
        p = tmp_path / name
        write(p)
        with pytest.raises(CheckpointError, match=rf"checkpoint {p}: not a plain-data checkpoint") as ei:
            load_checkpoint(p)
        assert ei.value.path == p
        assert not marker.exists()
    with pytest.raises(CheckpointError, match="mkdir"):  # the refused global is named
        load_checkpoint(tmp_path / "zip.pt")


@pytest.mark.parametrize("case, fragment", [
    ("missing", "no such file"),
    ("empty", "the file is empty"),
    ("truncated", "truncated or not a torch file"),
    ("garbage", "not a plain-data checkpoint"),
    ("folder", "not a regular file"),
    ("foreign", "not a flatres checkpoint (no 'format' entry)"),
    ("format1", "format 1, a pickle written by flatres 0.1.0"),
    ("format9", "not a flatres checkpoint of format 2 (format 9)"),
    ("no-meta", "it lacks the 'meta' text or the 'state_dict' tensors"),
    ("bad-json", "its metadata is not valid JSON"),
    ("missing-keys", "its metadata lacks the keys ['hidden', 'activation']"),
    ("bad-structure", "residual structure {'r': 2, 'blocks': {'1': [2]}} is invalid"),
    ("bad-activation", "its architecture cannot be built (activation 'relu'"),
    ("misfit", "does not fit the declared architecture (structure {2: [2]} (r = 4), m = 2, hidden [16], "
               "activation 'gelu'): entry '2.layers.0.weight' has shape [8, 2], expected [16, 2]"),
    ("own-layout", "does not fit its declared layout: entry '2.in_mean' (shape [2]) is missing"),
    ("nan", "entries ['2.layers.0.weight'] hold NaN"),
])
def test_every_bad_file_is_a_checkpoint_error_naming_the_path(tmp_path, case, fragment):
    p = tmp_path / "bad.pt"
    good = save_checkpoint(tmp_path / "good.pt", _residual(), system="quad2d", config={}, report=_report())
    raw = torch.load(good, weights_only=True)
    meta = json.loads(raw["meta"])

    def put(**changes):
        torch.save({**raw, **changes}, p)

    if case == "missing":
        pass
    elif case == "empty":
        p.write_bytes(b"")
    elif case == "truncated":
        p.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    elif case == "garbage":
        p.write_bytes(bytes(range(256)) * 4)
    elif case == "folder":
        p.mkdir()
    elif case == "foreign":
        torch.save({"hello": 1}, p)
    elif case == "format1":  # what flatres 0.1.0 wrote
        torch.save({"format": 1, "system": "quad2d", "structure": {"r": 4, "blocks": {2: (2,)}}, "m": 2,
                    "hidden": [8], "activation": "gelu", "state_dict": OrderedDict(raw["state_dict"]),
                    "config": {}, "report": None}, p)
    elif case == "format9":
        put(format=9)
    elif case == "no-meta":
        torch.save({"format": 2, "state_dict": raw["state_dict"]}, p)
    elif case == "bad-json":
        put(meta="{not json")
    elif case == "missing-keys":
        put(meta=json.dumps({k: v for k, v in meta.items() if k not in ("hidden", "activation")}))
    elif case == "bad-structure":
        put(meta=json.dumps({**meta, "structure": {"r": 2, "blocks": {"1": [2]}}}))
    elif case == "bad-activation":
        put(meta=json.dumps({**meta, "activation": "relu"}))
    elif case == "misfit":  # declares hidden [16], holds (and lists in its layout) the weights of hidden [8]
        put(meta=json.dumps({**meta, "hidden": [16]}))
    elif case == "own-layout":
        put(state_dict={k: v for k, v in raw["state_dict"].items() if k != "2.in_mean"})
    elif case == "nan":
        sd = dict(raw["state_dict"])
        sd["2.layers.0.weight"] = sd["2.layers.0.weight"].clone()
        sd["2.layers.0.weight"][0, 0] = float("nan")
        put(state_dict=sd)
    with pytest.raises(CheckpointError) as ei:
        load_checkpoint(p)
    msg = str(ei.value)
    assert msg.startswith(f"checkpoint {p}: "), msg
    assert fragment in msg, msg
    assert "\n" not in msg and "Traceback" not in msg
    assert ei.value.reason in msg


def test_missing_checkpoint_is_also_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "none.pt")


# --------------------------------------------------------------------------- reuse in reproduce
@pytest.fixture(scope="module")
def tiny():
    """quad2d's paper configuration shrunk to a one-second training: 4 trajectories of 5 steps, 1 epoch."""
    cfg = get_system("quad2d").config()
    d = cfg.model_dump()
    d["data"].update(n_trajectories=4, duration=0.05)
    d["train"].update(epochs=1, hidden=[8])
    return cfg.model_validate(d)


def _stamp(p):
    return p.stat().st_mtime_ns, p.read_bytes()


def test_a_matching_checkpoint_is_reused(tmp_path, tiny, capsys):
    res, t, reused = trained_model("quad2d", tiny, 0, tmp_path)
    ckpt = tmp_path / "paper-seed0.pt"
    assert not reused and ckpt.is_file()
    before = _stamp(ckpt)
    back, t2, reused2 = trained_model("quad2d", tiny, 0, tmp_path)
    assert reused2 and t2 == t and _stamp(ckpt) == before
    assert architecture_difference(back, res) is None
    assert capsys.readouterr().err == ""


def _planted(tmp_path, tiny, **arch):
    """A checkpoint whose recorded config is the configuration's own, but whose architecture is ``arch``."""
    structure = arch.pop("structure", get_system("quad2d").residual_structure(tiny))
    res = NeuralResidual(structure, 2, arch.get("hidden", tiny.train.hidden),
                         arch.get("activation", tiny.train.activation))
    res.module.double()
    return save_checkpoint(tmp_path / "paper-seed0.pt", res, system="quad2d",
                           config=tiny.model_dump(mode="json"), report=_report())


def _retrained_with(tmp_path, tiny, capsys, line):
    ckpt = tmp_path / "paper-seed0.pt"
    res, _, reused = trained_model("quad2d", tiny, 0, tmp_path)
    err = capsys.readouterr().err.strip().splitlines()
    assert not reused
    assert err == [line]
    back, meta = load_checkpoint(ckpt)  # overwritten with the retrained model
    assert architecture_difference(back, res) is None and meta["hidden"] == tiny.train.hidden
    return back


@pytest.mark.parametrize("arch, what", [
    ({"hidden": [4]}, "hidden sizes [4] in the checkpoint, [8] in the configuration"),
    ({"activation": "tanh"}, "activation 'tanh' in the checkpoint, 'gelu' in the configuration"),
    ({"structure": ResidualStructure(r=4, blocks={2: (1, 2)})},
     "residual structure {2: [1, 2]} (r = 4) in the checkpoint, {2: [2]} (r = 4) in the configuration"),
])
def test_a_differing_architecture_is_retrained(tmp_path, tiny, capsys, arch, what):
    ckpt = _planted(tmp_path, tiny, **arch)
    _retrained_with(tmp_path, tiny, capsys, f"checkpoint {ckpt} differs from the configuration ({what}); retraining")


def test_differing_training_settings_are_named(tmp_path, tiny, capsys):
    ckpt = _planted(tmp_path, tiny)
    other = tiny.model_validate({**tiny.model_dump(), "data": {**tiny.data.model_dump(), "n_trajectories": 5}})
    _retrained_with(tmp_path, other, capsys, f"checkpoint {ckpt} differs from the configuration (training setting "
                                             "data.n_trajectories: 4 in the checkpoint, 5 in the configuration); "
                                             "retraining")


@pytest.mark.parametrize("kind, why", [
    ("truncated", "truncated or not a torch file"),
    ("garbage", "not a plain-data checkpoint"),
    ("format1", "format 1, a pickle written by flatres 0.1.0 that can run code when loaded"),
])
def test_an_unreadable_checkpoint_is_retrained(tmp_path, tiny, capsys, kind, why):
    ckpt = _planted(tmp_path, tiny)
    if kind == "truncated":
        ckpt.write_bytes(ckpt.read_bytes()[:300])
    elif kind == "garbage":
        ckpt.write_bytes(b"\x80\x02garbage" * 50)
    else:
        torch.save({"format": 1, "system": "quad2d"}, ckpt)
    res, _, reused = trained_model("quad2d", tiny, 0, tmp_path)
    err = capsys.readouterr().err.strip().splitlines()
    assert not reused and len(err) == 1
    assert err[0].startswith(f"checkpoint {ckpt} unreadable ({why}") and err[0].endswith("); retraining")
    back, _ = load_checkpoint(ckpt)
    assert architecture_difference(back, res) is None


def test_reproduce_retrains_over_a_crafted_pickle_without_running_it(tmp_path, tiny, capsys):
    marker = tmp_path / "payload-ran"
    ckpt = tmp_path / "paper-seed0.pt"
    torch.save({"format": 2, "meta": "{}", "state_dict": {}, "x": _Mkdir(marker)}, ckpt)
    _, _, reused = trained_model("quad2d", tiny, 0, tmp_path)
    assert not reused and not marker.exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"checkpoint {ckpt} unreadable (not a plain-data checkpoint")
    load_checkpoint(ckpt)  # replaced by a good one


def test_the_skeleton_is_what_the_trainer_builds(plugin):
    """``trained_model`` compares a checkpoint with ``residual_skeleton``; for every registered system it must be
    the architecture ``train_residual`` builds (periodic inputs included), or every reuse would retrain."""
    cfg = plugin.config()
    d = cfg.model_dump()
    d["data"].update(n_trajectories=3, duration=2 * cfg.data.dt)
    d["train"].update(epochs=1)
    cfg = cfg.model_validate(d)
    system, structure = plugin.build(cfg), plugin.residual_structure(cfg)
    res, _ = train_residual(system, sample_data(plugin, cfg, 0), structure, cfg.train, 0, progress=False)
    assert architecture_difference(res, residual_skeleton(system, structure, cfg.train)) is None
