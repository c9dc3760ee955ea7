"""Bad inputs that are more than a refusal of the catalogue (issue 17, §1.1, §1.10 and §4): numbers read from user
text, parameters of a plugin without ``params_model``, configuration values checked before any work, and recorded
data files (warnings, what is written, the command line's path)."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from flatres.cli import build_parser, main
from flatres.config import DataConfig, ExperimentConfig, ReferenceConfig, config_to_toml
from flatres.data import Dataset, FlatresDataQualityWarning, load_datasets
from flatres.errors import UsageError
from flatres.plugins import get_system, register, unregister
from flatres.resolve import resolve_config
from flatres.train import min_transitions, residual_targets

from .catalogue import quad_rows, write_quad_csv
from .test_refusals import DoubleIntegrator

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples" / "flatres-dint"


@pytest.fixture(scope="module")
def quad():
    p = get_system("quad2d")
    c = p.config()
    return p, c, p.build(c)


def _one_error(capsys) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("flatres: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# --------------------------------------------------------------------------- §1.1 numbers from user text
def test_numbers_in_configuration_files_are_read_as_their_format_says(quad, tmp_path):
    plugin, cfg, _ = quad
    text = config_to_toml(cfg)
    ok = tmp_path / "ok.toml"
    ok.write_text(text.replace("epochs = 20\n", "epochs = 1_0\n"))  # TOML's own digit separator: the number 10
    assert resolve_config(plugin, config_file=ok).train.epochs == 10
    cases = {("lr = 0.004\n", 'lr = "1_0"\n'): "train.lr: expected a number, got the text '1_0' (digit separators",
             ("epochs = 20\n", "epochs = true\n"): "train.epochs: expected a whole number, got true (a boolean)",
             ("lr = 0.004\n", "lr = inf\n"): "train.lr: Input should be a finite number"}
    for i, ((old, new), fragment) in enumerate(cases.items()):
        bad = tmp_path / f"bad{i}.toml"
        assert text.count(old) == 1
        bad.write_text(text.replace(old, new))
        with pytest.raises(UsageError, match="--config-file") as e:
            resolve_config(plugin, config_file=bad)
        assert fragment in str(e.value), str(e.value)
    js = tmp_path / "c.json"
    data = cfg.model_dump(mode="json")
    data["train"]["lr"] = "1_0"
    js.write_text(json.dumps(data))
    with pytest.raises(UsageError, match="train.lr: expected a number, got the text '1_0'"):
        resolve_config(plugin, config_file=js)


@pytest.mark.parametrize("setting, fragment", [
    ("params.mass=1_0", "params.mass: expected a number, got the text '1_0'"),
    ("params.mass=true", "params: mass: expected a number, got true (a boolean)"),
    ("references.0.params.radius=1_0", "references.0.params: radius: expected a number, got the text '1_0'"),
    ("data.n_trajectories=1_000", "data.n_trajectories: expected a whole number, got the text '1_000'"),
    ("train.hidden=[32, true]", "train.hidden: entry 1: expected a whole number, got true"),
    ("references.0_0.period=3", "references is a list; expected an index, got '0_0'"),
])
def test_set_never_reads_a_number_from_text_or_a_boolean(capsys, setting, fragment):
    assert main(["config", "show", "quad2d", "--set", setting]) == 2
    assert fragment in _one_error(capsys)


def test_command_line_numbers_never_take_digit_separators(capsys):
    for argv in (["check", "quad2d", "--points", "1_0"], ["check", "quad2d", "--box", "F=1_0:20"],
                 ["reproduce", "quad2d", "--duration", "1_0"], ["train", "quad2d", "--seed", "1_0"]):
        assert main(argv) == 2, argv
        assert "1_0" in _one_error(capsys)


def test_data_cells_with_digit_separators_are_refused_on_the_command_line(tmp_path, capsys):
    rows = quad_rows(20)
    rows[3] = rows[3].replace(",0.13,", ",9_8,", 1)
    path = write_quad_csv(tmp_path / "rec.csv", rows)
    out = tmp_path / "m.pt"
    assert main(["train", "quad2d", "--data", str(path), "--out", str(out), "--quiet"]) == 2
    assert f"{path}: row 5, column vx: '9_8' is not a number: digit separators" in _one_error(capsys)
    assert not out.exists()
    for text in ("1e-3", "-2.5E+01", ".5", "5.", "nan", "-inf"):  # what stays a number
        rows = quad_rows(20)
        rows[3] = rows[3].replace(",0.13,", f",{text},", 1)
        p = write_quad_csv(tmp_path / "n.csv", rows)
        if text in ("nan", "-inf"):
            with pytest.raises(UsageError, match="non-finite values are refused"):
                Dataset.load(p, get_system("quad2d").build(get_system("quad2d").config()))
        else:
            assert Dataset.load(p, get_system("quad2d").build(get_system("quad2d").config())).n_transitions == 19


# --------------------------------------------------------------------------- §1.10 parameters without a model
class WithParams(DoubleIntegrator):
    """The double integrator with a free-form parameter ``k`` in its configuration and no ``params_model``."""

    def configs(self):
        base = super().configs()["default"]
        return {"default": base.model_copy(update={"params": {"k": 1.0, "label": "x"}})}


def test_parameters_of_a_plugin_without_params_model_are_checked(capsys):
    register(WithParams("dintk"), replace=True)
    try:
        assert main(["config", "show", "dintk", "--set", "params.k=2"]) == 0
        assert "k = 2" in capsys.readouterr().out
        assert main(["config", "show", "dintk", "--set", "params.kk=3"]) == 2
        line = _one_error(capsys)
        assert "params.kk: unknown parameter 'kk'; the configurations of dintk define: k, label" in line
        assert "params_model = MyParams" in line
    finally:
        unregister("dintk")
    # a plugin with params_model keeps its typed validation
    assert main(["config", "show", "quad2d", "--set", "params.mass=-1"]) == 2
    assert "params.mass: Input should be greater than 0" in _one_error(capsys)


# --------------------------------------------------------------------------- §4 configuration values
def test_the_network_is_budgeted_from_the_configuration(quad, capsys):
    from flatres.budget import network_parameters
    from flatres.residual import ResidualStructure
    from flatres.train import residual_skeleton

    for name in ("quad2d", "unicycle"):  # the unicycle's heading enters as (cos, sin)
        p = get_system(name)
        c = p.config()
        c = c.model_copy(update={"train": c.train.model_copy(update={"hidden": [7, 5]})})
        s = p.build(c)
        st = ResidualStructure(r=s.r, blocks={i: tuple(d) for i, d in c.residual.items()})
        net = residual_skeleton(s, st, c.train)
        assert network_parameters(s, c) == sum(t.numel() for t in net.module.parameters()), name
    assert main(["check", "quad2d", "--set", "train.hidden=[100000, 100000]"]) == 2
    assert "the network of train.hidden = [100000, 100000] needs about" in _one_error(capsys)
    assert main(["check", "quad2d", "--points", "10", "--set", "train.hidden=[1e9]", "--memory-budget", "1e6"]) == 0
    capsys.readouterr()


def test_seeds_fit_numpy_and_torch():
    from flatres.config import MAX_SEED

    parser = build_parser()
    for cmd in (["train", "quad2d"], ["check", "quad2d"]):
        assert parser.parse_args([*cmd, "--seed", str(MAX_SEED)]).seed == MAX_SEED
        for bad in ("1e30", str(MAX_SEED + 1), "-1", "1_0", "1.5"):
            with pytest.raises(UsageError, match="expected a seed, a whole number 0"):
                parser.parse_args([*cmd, "--seed", bad])


def test_sampling_checks_its_boxes_and_seed_before_simulating(quad):
    from flatres.sampling import sample_data

    plugin, cfg, _ = quad
    bad = cfg.model_copy(update={"data": cfg.data.model_copy(update={"x0_low": [0.0], "x0_high": [1.0]})})
    with pytest.raises(UsageError, match=r"data.x0_low = \[0.0\] has 1 entry; the plant state of quad2d has 6"):
        sample_data(plugin, bad, 0)
    with pytest.raises(UsageError, match="seed 10000000000: expected a whole number 0"):
        sample_data(plugin, cfg, 10**10)


def test_validation_fraction_zero_trains_on_everything_and_writes_null(tmp_path, capsys):
    path = write_quad_csv(tmp_path / "rec.csv", quad_rows(20) + quad_rows(20, "b"))
    out = tmp_path / "m.pt"
    assert main(["train", "quad2d", "--data", str(path), "--out", str(out), "--epochs", "1", "--quiet",
                 "--set", "train.val_fraction=0", "--set", "train.batch_size=64"]) == 0
    cap = capsys.readouterr()
    report = json.loads(cap.out)
    assert report["val_loss"] is None and report["n_val"] == 0 and report["n_train"] == 38
    assert "NaN" not in cap.out
    from flatres.checkpoints import load_checkpoint

    assert load_checkpoint(out)[1]["report"]["val_loss"] == [None]


def test_too_little_data_is_refused_before_sampling_or_training(tmp_path, capsys):
    from flatres.config import TrainConfig

    assert min_transitions(TrainConfig()) == 3
    assert min_transitions(TrainConfig(val_fraction=0)) == 2
    assert min_transitions(TrainConfig(val_fraction=0.5)) == 4  # 2 to train on, 2 held out (round(2) = 2)
    out = tmp_path / "m.pt"
    assert main(["train", "quad2d", "--set", "data.n_trajectories=1", "--set", "data.duration=0.02",
                 "--out", str(out)]) == 2
    assert ("the simulated data (data.n_trajectories = 1 of 2 steps): 2 transitions (2 for training, 0 for "
            "validation at train.val_fraction = 0.2); training needs at least 3") in _one_error(capsys)
    path = write_quad_csv(tmp_path / "two.csv", quad_rows(2))
    assert main(["train", "quad2d", "--data", str(path), "--out", str(out)]) == 2
    assert f"--data {path}: 1 transition" in _one_error(capsys)
    assert not out.exists()


def test_references_are_built_at_validation(capsys):
    sys.path.insert(0, str(EXAMPLES))
    try:
        import flatres_dint
    finally:
        sys.path.remove(str(EXAMPLES))
    class Tutorial(flatres_dint.DoubleIntegrator):  # the tutorial's plugin under a name of this test alone
        name = "dint_tutorial"

    register(Tutorial(), replace=True)
    try:  # the tutorial's plugin builds its sine whatever the name: refused, not run as a sine called circle
        assert main(["config", "show", "dint_tutorial", "--set", "references.0.name=circle"]) == 2
        assert ("references.0 (circle): system dint_tutorial built a reference named 'sine' for the name 'circle'"
                in _one_error(capsys))
    finally:
        unregister("dint_tutorial")
    assert main(["config", "show", "quad2d", "--set", "references.0.name=lemniscate",
                 "--set", "references.0.params.radius=2"]) == 2
    assert "reference 'lemniscate' takes no parameter 'radius'; lemniscate takes a, b, rotation" in _one_error(capsys)
    assert main(["config", "show", "quad2d", "--set", "references.0.name=spiral"]) == 2
    assert "references.0 (spiral): system quad2d: unknown reference 'spiral'" in _one_error(capsys)


def test_a_binary_configuration_file_is_named(tmp_path, capsys):
    path = tmp_path / "M.pt"
    path.write_bytes(b"PK\x03\x04" + bytes(range(128, 256)))
    assert main(["check", "quad2d", "--config-file", str(path)]) == 2
    assert f"--config-file {path}: not a text file (invalid UTF-8 at byte 4)" in _one_error(capsys)
    bad = tmp_path / "bad.toml"
    bad.write_text("[train\nlr = 1")
    assert main(["check", "quad2d", "--config-file", str(bad)]) == 2
    assert f"--config-file {bad}: not valid TOML or JSON" in _one_error(capsys)
    assert main(["check", "quad2d", "--config-file", str(tmp_path)]) == 2  # a folder (or a device, a FIFO)
    assert f"--config-file {tmp_path}: not a regular file" in _one_error(capsys)


# --------------------------------------------------------------------------- §4 data files
def test_a_varied_file_loads_without_quality_warnings(quad, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        data = Dataset.load(write_quad_csv(tmp_path / "rec.csv", quad_rows(20)), quad[2], dt=0.01)
    assert data.n_transitions == 19


def test_a_time_column_in_milliseconds_and_constant_columns_warn(quad, tmp_path, capsys):
    path = write_quad_csv(tmp_path / "ms.csv", quad_rows(20, dt=10.0))
    with pytest.warns(FlatresDataQualityWarning, match=r"column t: the median step 10 is 1000 × data.dt = 0.01 s "
                                                       r"\(is t in milliseconds\?\)"):
        Dataset.load(path, quad[2], dt=0.01)
    rows = [r.split(",") for r in quad_rows(20)]
    for r in rows:
        r[3] = "0.5"  # py
        if r[9]:
            r[9] = "0"  # tau
    still = write_quad_csv(tmp_path / "still.csv", [",".join(r) for r in rows])
    with pytest.warns(FlatresDataQualityWarning, match="the columns py, tau are constant over the whole file"):
        Dataset.load(still, quad[2])
    # on the command line: one warning line, before the training
    assert main(["train", "quad2d", "--data", str(path), "--epochs", "1", "--quiet",
                 "--out", str(tmp_path / "m.pt")]) == 0
    err = capsys.readouterr().err
    assert "flatres: warning: " in err and "1000 × data.dt" in err


def test_the_same_recording_twice_is_refused(quad, tmp_path, capsys):
    path = write_quad_csv(tmp_path / "rec.csv", quad_rows(20))
    as_npz = Dataset.load(path, quad[2]).save(tmp_path / "rec.npz")
    with pytest.raises(UsageError, match="the same data"):
        load_datasets([path, as_npz], quad[2])  # another format, the same numbers
    other = write_quad_csv(tmp_path / "other.csv", quad_rows(20, "b", dt=0.02))
    assert load_datasets([path, other], quad[2]).n_trajectories == 2
    out = tmp_path / "m.pt"
    assert main(["train", "quad2d", "--data", str(path), "--data", str(path), "--out", str(out)]) == 2
    assert f"--data {path}: the same file as --data {path}" in _one_error(capsys)
    assert not out.exists()


def test_data_files_name_file_row_and_column(quad, tmp_path, capsys):
    rows = quad_rows(20)
    rows[4] = rows[4].replace(",0.14,", ",1e300,", 1)
    huge = write_quad_csv(tmp_path / "huge.csv", rows)
    rows = quad_rows(20)
    rows[5] = rows[5].replace(",0.15,", ',"' + "1" * 200_000 + '",', 1)
    long = write_quad_csv(tmp_path / "long.csv", rows)
    for path, fragment in ((huge, f"{huge}: row 6, column vx: 1e+300 is too large"),
                           (long, f"{long}: row 7: not readable as CSV (field larger than field limit")):
        assert main(["train", "quad2d", "--data", str(path), "--out", str(tmp_path / "m.pt")]) == 2
        assert fragment in _one_error(capsys)
    data = Dataset.load(write_quad_csv(tmp_path / "rec.csv", quad_rows(20)), quad[2])
    npz = data.save(tmp_path / "rec.npz")
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["theta"] = arrays["theta"].astype(complex)
    arrays["theta"][3] += 2j
    np.savez(tmp_path / "c.npz", **arrays)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # refused, never cast with numpy's ComplexWarning
        with pytest.raises(UsageError, match=r"c.npz: row 3, column theta: complex values \(type complex128"):
            Dataset.load(tmp_path / "c.npz", quad[2])


def test_targets_that_overflow_are_refused_naming_the_row(quad, tmp_path):
    plugin, cfg, system = quad
    rows = [r.split(",") for r in quad_rows(20)]
    for k, r in enumerate(rows):
        r[1] = repr(k * 1e-160)  # steps of 1e-160 s: finite differences of 1e158 and more
    path = write_quad_csv(tmp_path / "fast.csv", [",".join(r) for r in rows])
    data = Dataset.load(path, system)
    with pytest.raises(UsageError, match=rf"{path}: row 2, column \w+: the residual target of block \d"):
        residual_targets(system, data, plugin.residual_structure(cfg), "euler")


def test_config_models_refuse_what_the_experiments_cannot_use():
    from pydantic import ValidationError

    base = dict(system="x", name="y", residual={1: [1]},
                data=DataConfig(n_trajectories=1, duration=1.0, x0_low=[0], x0_high=[1], u_low=[0], u_high=[1]))
    with pytest.raises(ValidationError, match="at least one reference is needed"):
        ExperimentConfig(**base, references=[])
    ExperimentConfig(**base, references=[ReferenceConfig(name="circle", period=1.0)])
    with pytest.raises(ValidationError, match="finite number"):
        DataConfig(**{**base["data"].model_dump(), "measurement_noise": float("inf")})


def test_values_beyond_float32_are_refused_before_a_float32_training(tmp_path, capsys):
    rows = quad_rows(20)
    rows[4] = rows[4].replace(",0.14,", ",1e25,", 1)  # finite in float64, its square overflows float32
    path = write_quad_csv(tmp_path / "e25.csv", rows)
    out = tmp_path / "m.pt"
    assert main(["train", "quad2d", "--data", str(path), "--out", str(out), "--quiet"]) == 2
    assert "reach 1e+25 in magnitude, whose square overflows float32" in _one_error(capsys)
    assert not out.exists()
