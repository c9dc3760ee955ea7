"""External plants (flatres.plant): a real system that steps itself, through simulation, data and reproduce."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from flatres.config import ExperimentConfig
from flatres.errors import UsageError
from flatres.experiments.closed_loop import simulate_closed_loop
from flatres.plant import ExternalPlant, FunctionPlant, is_external, plant_sizes
from flatres.plugins import get_system, plant_cases
from flatres.reference import Reference
from flatres.simulate import plant_step, rk4_step, rollout_staged, rollout_zoh, sample_dataset

WINDCART = Path(__file__).resolve().parents[1] / "docs" / "examples" / "flatres-windcart"


@pytest.fixture(scope="module")
def cart():
    """The windcart example's plugin, loaded from its file (not registered: the reproduce test installs it)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("flatres_windcart_doc", WINDCART / "flatres_windcart.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.WindCart()


def _linear_step(x, u, dt, k=0.0):
    """ẋ = (x_2, u − k x_2), integrated exactly enough for the tests by 50 Euler sub-steps."""
    q, v = float(x[0]), float(x[1])
    for _ in range(50):
        v += dt / 50 * (u[0] - k * v)
        q += dt / 50 * v
    return np.array([q, v])


class Counter(ExternalPlant):
    """A plant with a hidden state: the number of steps since its run started (it adds 1 to x each step)."""

    state_names = ("x",)
    input_names = ("u",)
    description = "step counter"

    def initial(self, x_p, rng):
        return {"x": float(x_p[0]), "steps": 0}

    def step(self, native, u_p, dt):
        return {"x": native["x"] + 1.0, "steps": native["steps"] + 1}

    def view(self, native):
        return np.array([native["x"]])


def test_a_function_plant_steps_like_rk4_of_the_same_dynamics():
    plant = FunctionPlant(_linear_step, ("q", "qd"), ("a",))
    assert is_external(plant) and plant_sizes(plant) == (2, 1)
    xs, us = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("f", [xs, us], [ca.vertcat(xs[1], us[0])])
    U = np.random.default_rng(0).uniform(-1, 1, (3, 20, 1))
    x0 = np.random.default_rng(1).uniform(-1, 1, (3, 2))
    X_ext = rollout_zoh(plant_step(plant, 0.01), x0, U)
    X_rk4 = rollout_zoh(rk4_step(f, 0.01), x0, U)
    # 50 Euler sub-steps of 0.2 ms: first order, error ~ h·|ẍ| ~ 1e-4 per step at most
    assert np.max(np.abs(X_ext - X_rk4)) < 2e-4
    assert not np.allclose(X_ext, X_rk4, atol=1e-12)  # it is the function's own integrator, not RK4


def test_hidden_state_continues_along_a_run_and_restarts_at_a_new_start():
    plant = Counter()
    step = plant_step(plant, 0.1)
    x = np.array([0.0])
    for _ in range(3):
        x = step(x, np.zeros(1)).ravel()
    assert x[0] == 3.0
    native = plant._natives[x.tobytes()]
    assert native["steps"] == 3  # the run's own native state, continued
    y = step(np.array([10.0]), np.zeros(1)).ravel()  # a state it never returned: a fresh start
    assert y[0] == 11.0 and plant._natives[y.tobytes()]["steps"] == 1


def test_closed_loop_and_open_loop_run_on_an_external_plant(cart):
    plant = FunctionPlant(_linear_step, ("q", "qd"), ("a",), conditions={"k": 0.0})
    plugin = cart
    cfg = plugin.config()
    system = plugin.build(cfg)
    ref = Reference("sine", 1, 1.0, lambda t: ca.sin(t))
    # a proportional-derivative controller on q: the point is that the external plant is stepped every period
    run = simulate_closed_loop(system, None, lambda m, arg: np.array([-4.0 * m[0] - 3.0 * m[1]]),
                               [None] * 100, ref, 0.01, np.array([0.5, 0.0]), plant=plant)
    assert run.states.shape == (101, 2) and np.all(np.isfinite(run.states))
    assert abs(run.states[-1, 0]) < 0.5  # it moved toward 0 under the feedback
    stages = np.ones((10, 3, 1)) * np.array([0.0, 1.0, 2.0])[None, :, None]
    X = rollout_staged(plant, 0.01, np.zeros(2), stages)
    assert np.isclose(X[-1, 1], 10 * 0.01 * 1.0)  # the midpoint input, held


def test_conditions_are_checked_and_seeded(cart):
    plant = FunctionPlant(_linear_step, ("q", "qd"), ("a",), conditions={"k": 0.0})
    windy = plant.with_conditions({"k": 2.0}, seed=3)
    assert windy.conditions == {"k": 2.0} and windy.seed == 3 and plant.conditions == {"k": 0.0}
    with pytest.raises(UsageError, match="unknown plant condition 'gust'; it knows k"):
        plant.with_conditions({"gust": 1.0})
    with pytest.raises(UsageError, match="external plant's state names"):
        plant.check_view(["q", "v"], ["a"], "windcart")
    with pytest.raises(ValueError, match="plant condition name"):
        ExperimentConfig.model_validate({**cart.config().model_dump(), "plant_conditions": {"a+b": {}}})


def test_plant_conditions_label_the_references_and_refuse_a_casadi_plant(cart):
    cfg = cart.config()
    plant = FunctionPlant(_linear_step, ("q", "qd"), ("a",), conditions={"k": 0.0})
    windy = cfg.model_copy(update={"plant_conditions": {"drag": {"k": 1.0}}})
    cases = plant_cases(cart, windy, plant, seed=4)
    assert [r.name for r, _ in cases] == ["sine", "sine+drag"]
    assert cases[1][1].conditions == {"k": 1.0} and cases[1][1].seed == 4
    assert np.allclose(cases[0][0].jet(0.3, 2), cases[1][0].jet(0.3, 2))
    quad2d = get_system("quad2d")
    with pytest.raises(UsageError, match="takes no conditions"):
        plant_cases(quad2d, quad2d.config().model_copy(update={"plant_conditions": {"drag": {}}}),
                    quad2d.true_plant(quad2d.config()))


def test_sampled_data_on_an_external_plant():
    plant = FunctionPlant(_linear_step, ("q", "qd"), ("a",))
    data = sample_dataset(plant, n_trajectories=4, n_steps=5, dt=0.01, x0_low=np.array([-1, -1]),
                          x0_high=np.array([1, 1]), u_low=np.array([-1]), u_high=np.array([1]), seed=0)
    assert data.x.shape == (4, 6, 2)
    assert np.allclose(data.x[:, 1], [_linear_step(data.x[i, 0], data.u[i, 0], 0.01) for i in range(4)])


@pytest.fixture(scope="module")
def windcart(tmp_path_factory):
    """The example package ``docs/examples/flatres-windcart`` installed into a directory of its own."""
    tmp = tmp_path_factory.mktemp("windcart")
    src = tmp / "src"
    shutil.copytree(WINDCART, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    target = tmp / "site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--quiet",
                           "--target", str(target), str(src)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return target


def test_a_third_party_external_plant_runs_through_reproduce(windcart, tmp_path):
    env = dict(os.environ, FLATRES_NMPC_JIT="0", PYTHONPATH=str(windcart) + os.pathsep + os.environ.get(
        "PYTHONPATH", ""))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "flatres.cli", "reproduce", "windcart", "--part", "all", "--seeds",
                           "2", "--nmpc-seeds", "1", "--epochs", "20", "--jobs", "1", "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ol = json.loads((out / "open_loop.json").read_text())
    rows = {(r["reference"], r["model"]): r["error_mean"] for r in ol["rows"]}
    assert set(rows) == {(ref, m) for ref in ("sine", "sine+wind") for m in ("nominal", "learned")}  # no true rows
    assert rows[("sine", "learned")] < 0.3 * rows[("sine", "nominal")]  # the drag is learned from its data
    assert ol["plant"] == "numpy cart with air drag" and "no analytic true residual" in ol["true_rows_absent"]
    cl = json.loads((out / "closed_loop.json").read_text())
    assert cl["true_model_rows"] == []
    assert {r["reference"] for r in cl["rows"]} == {"sine", "sine+wind"}
    assert all(np.isfinite(r["error_mean"]) for r in cl["rows"])
    assert "No true rows: the real plant is an external simulator" in (out / "closed_loop.md").read_text()


def test_the_baselines_fly_every_plant_condition_of_a_third_party_plant(windcart, tmp_path):
    """``--part baselines`` on the windcart example: the one-step and open-loop rows on the references, and the
    closed-loop rows under every plant condition (``sine+wind``), as the closed-loop part flies them."""
    env = dict(os.environ, FLATRES_NMPC_JIT="0", PYTHONPATH=str(windcart) + os.pathsep + os.environ.get(
        "PYTHONPATH", ""))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "flatres.cli", "reproduce", "windcart", "--part", "baselines",
                           "--seeds", "1", "--nmpc-seeds", "0", "--epochs", "5", "--jobs", "1", "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = json.loads((out / "baselines.json").read_text())["rows"]
    closed = {r["reference"] for r in rows if r["quantity"] == "closed-loop error"}
    assert closed == {"sine", "sine+wind"}
    assert {r["reference"] for r in rows if r["quantity"] == "open-loop error"} == {"sine"}
    assert all(np.isfinite(r["mean"]) for r in rows if r["quantity"] == "closed-loop error")
    assert "sine+wind" in (out / "baselines.md").read_text()


def test_a_third_party_symmetry_is_checked_on_its_external_plant(windcart, cart, monkeypatch):
    """The windcart declares the rail's translations; ``flatres check`` verifies them on ``cart_step``, and a real
    plant that breaks them (a spring to the origin) fails the check, which names the symmetry."""
    env = dict(os.environ, PYTHONPATH=str(windcart) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-m", "flatres.cli", "check", "windcart", "--points", "50"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    line = next(ln for ln in proc.stdout.splitlines() if ln.strip().startswith("rail"))
    assert line.rstrip().endswith("holds"), line
    from flatres.cli.check import _check_symmetries

    cfg = cart.config(cart.default_config)
    report, ok = _check_symmetries(cart, cfg, cart.build(cfg), seed=0)
    assert ok and "rail" in report

    def spring_step(x, u, dt, wind=0.0):
        return _linear_step(x, [u[0] - 3.0 * x[0]], dt)

    monkeypatch.setattr(cart, "true_plant", lambda config: FunctionPlant(spring_step, ("q", "qd"), ("a",),
                                                                         conditions={"wind": 0.0}))
    report, ok = _check_symmetries(cart, cfg, cart.build(cfg), seed=0)
    assert not ok and "rail" in report and "FAILS" in report
