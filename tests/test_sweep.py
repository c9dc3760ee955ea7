"""``flatres sweep`` and the executor layer: the grid, the content-addressed model cache, the task cache, and
results that are bit for bit the same on local processes and on Ray (Section 6's experiments over settings)."""

from __future__ import annotations

import importlib.util
import json

import pytest
import torch

from flatres.cli import main
from flatres.errors import UsageError
from flatres.experiments.executor import (
    DEFAULT_THREADS,
    LocalExecutor,
    check_executor_options,
    job_threads,
    make_executor,
    projected_makespan,
)
from flatres.experiments.reproduce import (
    HASHED_MODELS_MARKER,
    init_hashed_models,
    model_path,
    trained_model,
    training_key_hash,
)
from flatres.experiments.sweep import figure_name, grid_settings, parse_grid, run_sweep, setting_configs
from flatres.plugins import get_system

from .executor_jobs import fails_on_two, set_threads, slow_square

#: the tiny sweep of the comparison: 2 settings × 1 seed, both parts (flatness controllers only)
TINY = ["sweep", "quad2d", "--grid", "train.epochs=1,2", "--seeds", "1", "--n-trajectories", "30",
        "--duration", "1", "--part", "all", "--nmpc-seeds", "0"]


def _rows(out):
    """The rows of ``sweep.json`` without the one field that is a wall time (closed-loop update times)."""
    rows = json.loads((out / "sweep.json").read_text())["rows"]
    for r in rows:
        r.pop("time_per_update_s")
    return rows


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """The tiny sweep on the local executor (one job: in this process)."""
    out = tmp_path_factory.mktemp("sweep-local")
    assert main([*TINY, "--out", str(out), "--jobs", "1"]) == 0
    return out


# --------------------------------------------------------------------------- local and Ray agree
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed (pip install 'flatres[ray]')")
def test_ray_and_local_sweeps_agree_bit_for_bit(local_sweep, tmp_path):
    import ray

    from flatres.experiments.executor import RayExecutor

    out = tmp_path / "ray"
    with RayExecutor(num_cpus=2) as ex:  # a local Ray with 2 CPUs; the command below uses it as it finds it
        assert ex.workers == 2
        assert ex.map(slow_square, [0, 1, 2, 3], progress=False) == [0, 1, 4, 9]
        with pytest.raises(UsageError, match="task 2 refused"):  # the task's own exception, not Ray's wrapper
            ex.map(fails_on_two, [0, 1, 2, 3], progress=False)
        assert main([*TINY, "--out", str(out), "--executor", "ray"]) == 0
        assert ray.is_initialized()
    assert not ray.is_initialized()
    local, ray = json.loads((local_sweep / "sweep.json").read_text()), json.loads((out / "sweep.json").read_text())
    assert "Ray" in ray["executor"] and "Ray" not in local["executor"]
    assert _rows(out) == _rows(local_sweep)  # every error of every seed, exactly
    assert ray["training_keys"] == local["training_keys"]
    for name in ray["training_keys"]:
        assert (out / "models" / f"{name}-seed0.pt").is_file()


def test_the_sweep_has_a_row_per_setting_reference_and_model(local_sweep):
    res = json.loads((local_sweep / "sweep.json").read_text())
    assert res["grid"] == {"train.epochs": [1, 2]} and res["settings"] == [{"train.epochs": 1}, {"train.epochs": 2}]
    assert res["tasks_run"] == 5 and res["tasks_cached"] == 0 and all(m["trained_now"] for m in res["models"])
    refs = ["circle", "lemniscate"]
    got = {(r["setting"]["train.epochs"], r["part"], r["reference"], r["name"]) for r in res["rows"]}
    want = {(e, "open-loop", ref, m) for e in (1, 2) for ref in refs for m in ("nominal", "true", "learned")}
    want |= {(e, "closed-loop", ref, c) for e in (1, 2) for ref in refs
             for c in ("flat-nominal", "flat-learned", "flat-lqg")}
    assert got == want and len(res["rows"]) == len(want)
    # the two settings train different models, and the learned rows name them
    k1, k2 = res["training_keys"]
    assert k1 != k2
    learned = [r for r in res["rows"] if r["name"] == "learned"]
    assert {tuple(r["models"]) for r in learned} == {(f"{k1}-seed0",), (f"{k2}-seed0",)}
    # the nominal flat map does not depend on the model: its open loop is the same in both settings
    nominal = {(r["reference"], r["error_mean"]) for r in res["rows"] if r["name"] == "nominal"}
    assert len(nominal) == 2
    assert all(r["error_mean"] < 1e-6 for r in res["rows"] if r["name"] == "true")
    # the training domain of the learned models is checked along every reference, and only for them
    for r in res["rows"]:
        uses_model = r["name"] in ("learned", "flat-learned", "flat-lqg")
        assert (r["ood_fraction"] is not None) == uses_model, r
    md = (local_sweep / "sweep.md").read_text()
    assert "| `train.epochs` | reference | model |" in md and "sweep_train.epochs.png" in md
    png = local_sweep / figure_name("train.epochs")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_finished_sweep_reruns_from_its_caches(local_sweep, capsys):
    before = _rows(local_sweep)
    assert main([*TINY, "--out", str(local_sweep), "--jobs", "1"]) == 0
    res = json.loads((local_sweep / "sweep.json").read_text())
    # 5 evaluations: the nominal and true open loops (shared: they do not read train.*), 2 × open, 2 × closed loop
    assert res["tasks_run"] == 0 and res["tasks_cached"] == 5
    assert _rows(local_sweep) == before
    # an interrupted sweep (evaluations lost, models kept) evaluates again without training
    for p in (local_sweep / "tasks").iterdir():
        p.unlink()
    stamps = {p.name: p.stat().st_mtime_ns for p in (local_sweep / "models").glob("*.pt")}
    capsys.readouterr()
    assert main([*TINY, "--out", str(local_sweep), "--jobs", "1"]) == 0
    res = json.loads((local_sweep / "sweep.json").read_text())
    assert res["tasks_run"] == 5 and not any(m["trained_now"] for m in res["models"])
    assert {p.name: p.stat().st_mtime_ns for p in (local_sweep / "models").glob("*.pt")} == stamps
    assert "train:" not in capsys.readouterr().err
    assert _rows(local_sweep) == before
    # the earlier results were made with the same settings: rewritten in place, nothing moved into stale/
    assert not (local_sweep / "stale").exists()


def test_settings_with_the_same_training_key_share_their_models(tmp_path):
    plugin = get_system("quad2d")
    base = plugin.config()
    d = base.model_dump()
    d["data"].update(n_trajectories=10)
    d["train"].update(epochs=1)
    for r in d["references"]:
        r["duration"] = 0.5
    base = base.model_validate(d)
    res = run_sweep("quad2d", base, {"open_loop.true_tolerance": [1e-6, 1e-5]}, 1, tmp_path, part="open-loop",
                    progress=False)
    assert len(set(res.training_keys)) == 1 and len(res.models) == 1
    assert [p.name for p in (tmp_path / "models").glob("*.pt")] == [f"{res.training_keys[0]}-seed0.pt"]
    learned = [r for r in res.rows if r.name == "learned"]
    assert len(learned) == 4 and learned[0].errors == learned[2].errors


# --------------------------------------------------------------------------- the content-addressed cache
def _tiny(**train):
    cfg = get_system("quad2d").config()
    d = cfg.model_dump()
    d["data"].update(n_trajectories=4, duration=0.05)
    d["train"].update(epochs=1, hidden=[8], **train)
    return cfg.model_validate(d)


def test_the_training_key_hash_is_the_training_settings():
    cfg = _tiny()
    d = cfg.model_dump()
    d["closed_loop"]["nmpc"]["horizon"] = 7
    d["references"][0]["duration"] = 1.0
    d["name"] = "other"
    assert training_key_hash(cfg.model_validate(d)) == training_key_hash(cfg)  # evaluation settings: same models
    assert training_key_hash(_tiny(lr=1e-3)) != training_key_hash(cfg)
    assert len(training_key_hash(cfg)) == 16


def test_a_marked_models_folder_is_content_addressed(tmp_path, capsys):
    cfg = _tiny()
    assert model_path(tmp_path, cfg, 3) == tmp_path / "paper-seed3.pt"  # reproduce's layout
    init_hashed_models(tmp_path / "m")
    assert (tmp_path / "m" / HASHED_MODELS_MARKER).is_file()
    ckpt = tmp_path / "m" / f"{training_key_hash(cfg)}-seed3.pt"
    assert model_path(tmp_path / "m", cfg, 3) == ckpt
    _, t, reused = trained_model("quad2d", cfg, 3, tmp_path / "m")
    assert not reused and ckpt.is_file()
    renamed = cfg.model_validate({**cfg.model_dump(), "name": "renamed"})
    _, t2, reused2 = trained_model("quad2d", renamed, 3, tmp_path / "m")  # found by its content, not its name
    assert reused2 and t2 == t
    assert capsys.readouterr().err == ""


# --------------------------------------------------------------------------- the executors
def test_local_processes_keep_the_order_and_raise_the_first_error():
    with LocalExecutor(2) as ex:  # one pool of two spawned workers serves both lists
        assert ex.map(slow_square, [0, 1, 2, 3], progress=False) == [0, 1, 4, 9]
        with pytest.raises(UsageError, match="task 2 refused"):
            ex.map(fails_on_two, [0, 1, 2, 3], progress=False)
        assert ex.map(slow_square, [5], progress=False) == [25]


def test_in_process_jobs_leave_the_thread_count_alone():
    before = torch.get_num_threads()
    other = 1 if before != 1 else 2
    assert LocalExecutor(1).map(set_threads, [other], progress=False) == [other]
    assert torch.get_num_threads() == before


def test_threads_and_executor_choices_are_checked():
    assert job_threads(None) == DEFAULT_THREADS == 1 and job_threads(3) == 3
    with pytest.raises(UsageError, match="--threads"):
        job_threads(0)
    with pytest.raises(UsageError, match="needs --executor ray"):
        make_executor("local", address="127.0.0.1:6379")
    with pytest.raises(UsageError, match="--executor must be one of local, ray"):
        make_executor("dask")
    # one check for every command that runs per-seed jobs (reproduce, its curves, sweep)
    with pytest.raises(UsageError, match="--executor must be one of local, ray, got 'dask'"):
        check_executor_options("dask")
    with pytest.raises(UsageError, match="needs --executor ray"):
        check_executor_options("local", address="127.0.0.1:6379")
    check_executor_options("local", jobs=2)


def test_projected_makespan_schedules_longest_first():
    assert projected_makespan([3, 3, 2, 2, 2], 1) == 12
    assert projected_makespan([3, 3, 2, 2, 2], 2) == 7     # LPT: 3+2+2 and 3+2 (the best order gives 6)
    assert projected_makespan([3, 3, 2, 2, 2], 8) == 3
    assert projected_makespan([], 4) == 0.0
    with pytest.raises(ValueError, match="workers must be >= 1"):
        projected_makespan([1.0], 0)


def test_every_executor_records_its_task_times():
    with LocalExecutor(1) as ex:
        assert ex.map(abs, [-1, -2]) == [1, 2]
        assert ex.map(abs, [-3]) == [3]
    assert [p["tasks"] for p in ex.phases] == [2, 1]
    assert all(t >= 0 for p in ex.phases for t in p["task_s"])


@pytest.mark.parametrize("part", ["open-loop", "closed-loop", "curves"])
def test_reproduce_refuses_an_address_without_ray_before_any_work(tmp_path, capsys, part):
    out = tmp_path / "out"
    code = main(["reproduce", "quad2d", "--part", part, "--seeds", "1", "--address", "127.0.0.1:6379",
                 "--out", str(out)])
    assert code == 2 and "needs --executor ray" in capsys.readouterr().err
    assert not out.exists()


# --------------------------------------------------------------------------- the grid and its refusals
def test_grid_values_are_parsed_like_set_values():
    grid = parse_grid(["train.hidden=[16],[32,32]", "train.activation=gelu,tanh", "train.lr=1e-3,0.01",
                       'params.rotor_drag="x","xy"'])
    assert grid == {"train.hidden": [[16], [32, 32]], "train.activation": ["gelu", "tanh"],
                    "train.lr": [1e-3, 0.01], "params.rotor_drag": ["x", "xy"]}
    s = grid_settings({"a": [1, 2], "b": ["x", "y", "z"]})
    assert len(s) == 6 and s[0] == {"a": 1, "b": "x"} and s[1] == {"a": 1, "b": "y"} and s[-1] == {"a": 2, "b": "z"}


@pytest.mark.parametrize("items, fragment", [
    (["train.epochs"], "--grid expects KEY=V1,V2,…"),
    (["=1,2"], "--grid expects KEY=V1,V2,…"),
    (["train.epochs=1,,2"], "an empty value"),
    (["train.epochs=1,2,1"], "the value 1 is given twice"),
    (["train.epochs=1", "train.epochs=2"], "--grid gives train.epochs twice"),
    ([], "at least one --grid"),
])
def test_bad_grids_are_refused(items, fragment):
    with pytest.raises(UsageError, match=fragment):
        parse_grid(items)


def test_a_bad_key_is_refused_naming_the_setting():
    plugin = get_system("quad2d")
    with pytest.raises(UsageError, match=r"--grid setting train\.epoch=1: .*unknown key 'train\.epoch'"):
        setting_configs(plugin, plugin.config(), [{"train.epoch": 1}])
    with pytest.raises(UsageError, match="--grid setting train.epochs=0"):
        setting_configs(plugin, plugin.config(), [{"train.epochs": 0}])


@pytest.mark.parametrize("extra, fragment", [
    (["--grid", "train.epochs=1,2", "--set", "train.epochs=3"], "--grid train.epochs and --set train.epochs"),
    (["--grid", "train.epochs=1,2", "--epochs", "3"], "--grid train.epochs and --epochs both set"),
    (["--grid", "train.epochz=1,2"], "unknown key 'train.epochz'"),
    (["--grid", "references.0.duration=0.5,1.005"], "not a whole number of steps"),
    (["--grid", "train.epochs=1", "--nmpc-seeds", "3"], "--nmpc-seeds must be between 0 and --seeds = 1"),
    (["--grid", "train.epochs=1", "--address", "127.0.0.1:6379"], "needs --executor ray"),
])
def test_the_command_refuses_before_any_work(tmp_path, capsys, extra, fragment):
    out = tmp_path / "out"
    code = main(["sweep", "quad2d", "--seeds", "1", "--part", "all", "--out", str(out), *extra])
    assert code == 2
    assert fragment in capsys.readouterr().err
    assert not out.exists()
