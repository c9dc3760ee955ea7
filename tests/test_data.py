"""Recorded data (flatres.data): files, validation, the trainer on irregular and noisy data, and plugins
without a true residual."""

from __future__ import annotations

import json
import re
import warnings

import casadi as ca
import numpy as np
import pytest
import torch

from flatres.checkpoints import load_checkpoint
from flatres.cli import main
from flatres.config import ClosedLoopConfig, DataConfig, ExperimentConfig, ReferenceConfig, SmoothingConfig
from flatres.data import Dataset, FlatresDataWarning, Trajectory, local_polynomial
from flatres.errors import UsageError
from flatres.experiments.open_loop import evaluate_open_loop
from flatres.experiments.reproduce import sample_data
from flatres.files import default_file_mode
from flatres.flatmap import compose
from flatres.plugins import SystemPlugin, get_system, real_plant, register, unregister
from flatres.residual import ResidualStructure
from flatres.simulate import rk4_step_dt, sample_dataset
from flatres.system import PureFeedbackSystem
from flatres.train import min_samples, residual_targets

QUAD_COLUMNS = "trajectory,t,px,py,vx,vy,theta,omega,F,tau"


@pytest.fixture(scope="module")
def quad():
    plugin = get_system("quad2d")
    cfg = plugin.config("paper")
    return plugin, cfg, plugin.build(cfg)


def _true_delta(plugin, cfg, Z):
    v = ca.SX.sym("v", 2)
    f = ca.Function("d", [v], [plugin.true_residual(cfg).funcs[2](v)])
    return np.asarray(f.map(Z.shape[0])(Z.T)).T


def _irregular(plugin, cfg, system, n=12, steps=25, seed=3, jitter=0.3) -> Dataset:
    """Plant data of quad2d on an irregular clock: every step its own dt, RK4 of that length on the true plant."""
    step = rk4_step_dt(real_plant(plugin, cfg, "the test"))
    d = cfg.data
    rng = np.random.default_rng(seed)
    lo, hi = system.plant_input_bounds
    trajs = []
    for i in range(n):
        L = steps + 1 - i % 4  # different lengths, too
        dt = d.dt * rng.uniform(1 - jitter, 1 + jitter, size=L - 1)
        t = 0.5 * i + np.concatenate([[0.0], np.cumsum(dt)])
        x = np.empty((L, 6))
        x[0] = rng.uniform(d.x0_low, d.x0_high)
        u = np.clip(rng.uniform(d.u_low, d.u_high, size=(L - 1, 2)), lo, hi)
        for k in range(L - 1):
            x[k + 1] = np.asarray(step(x[k], u[k], dt[k])).ravel()
        trajs.append(Trajectory(t, x, u, name=f"run-{i}"))
    return Dataset.from_trajectories(trajs, state_names=system.plant_state_names,
                                     input_names=system.plant_input_names, units=system.units)


# --------------------------------------------------------------------------- files
@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_save_and_load_round_trip_exactly(quad, tmp_path, suffix):
    plugin, cfg, system = quad
    data = _irregular(plugin, cfg, system)
    path = data.save(tmp_path / f"rec{suffix}")
    assert (path.stat().st_mode & 0o777) == default_file_mode()
    back = Dataset.load(path, system)
    assert back.n_trajectories == data.n_trajectories and back.n_transitions == data.n_transitions
    assert not back.uniform
    for a, b in zip(data.trajectories, back.trajectories):
        assert a.name == b.name
        assert np.array_equal(a.t, b.t) and np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
        assert b.source == str(path)
    assert back.state_names == system.plant_state_names and back.units["vx"] == "m/s"
    if suffix == ".csv":
        lines = path.read_text().splitlines()
        assert lines[1] == "# units: t=s, px=m, py=m, vx=m/s, vy=m/s, theta=rad, omega=rad/s, F=N, tau=N m"
        assert lines[2] == QUAD_COLUMNS
        last = data.trajectories[0].n_samples + 2  # the last row of the first trajectory: inputs left empty
        assert lines[last].endswith(",,") and not lines[last - 1].endswith(",")
        assert back.trajectories[1].rows[0] == last + 2  # rows are the file's line numbers, from 1


def test_simulated_dataset_keeps_its_grid_and_round_trips(quad, tmp_path):
    plugin, cfg, system = quad
    small = cfg.model_validate({**cfg.model_dump(), "data": {**cfg.data.model_dump(), "n_trajectories": 5}})
    data = sample_data(plugin, small, seed=0)
    assert data.uniform and data.x.shape == (5, 31, 6) and data.state_names == system.plant_state_names
    back = Dataset.load(data.save(tmp_path / "sim.npz"), system)
    assert back.uniform and np.array_equal(back.x, data.x) and np.array_equal(back.u, data.u)
    st = plugin.residual_structure(small)
    for method in ("euler", "rk4"):  # the same targets from the file as from the simulation
        a, b = residual_targets(system, data, st, method)[2], residual_targets(system, back, st, method)[2]
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_savitzky_golay_on_actual_times():
    from scipy.signal import savgol_filter

    rng = np.random.default_rng(0)
    y = rng.standard_normal((40, 3))
    t = 0.01 * np.arange(40)
    for window, order in ((5, 2), (15, 2), (9, 3), (7, 1)):
        assert np.allclose(local_polynomial(t, y, window, order),
                           savgol_filter(y, window, order, mode="interp", axis=0), atol=1e-10)
    # on an irregular grid, a polynomial of the fitted degree is reproduced exactly, ends included
    ti = np.sort(rng.uniform(0, 1, 30))
    p = np.column_stack([1 + 2 * ti - 3 * ti**2, ti**2])
    assert np.allclose(local_polynomial(ti, p, 9, 2), p, atol=1e-9)


def test_targets_use_each_steps_own_dt(quad):
    """Irregular steps: RK4 targets with each step's own dt are as close to Δ as on a uniform grid; using one
    nominal step for all would not be."""
    plugin, cfg, system = quad
    data = _irregular(plugin, cfg, system, n=20, jitter=0.3)
    st = plugin.residual_structure(cfg)
    err = {}
    for method in ("euler", "rk4"):
        z, y = residual_targets(system, data, st, method)[2]
        assert z.shape == (data.n_transitions, 2)
        err[method] = np.sqrt(np.mean((y - _true_delta(plugin, cfg, z)) ** 2))
    assert err["rk4"] < 1e-3 and err["rk4"] < 0.2 * err["euler"]
    regular = Dataset.from_trajectories([Trajectory(cfg.data.dt * np.arange(tr.n_samples), tr.x, tr.u)
                                         for tr in data.trajectories])
    z, y = residual_targets(system, regular, st, "rk4")[2]  # the same samples with the wrong, nominal dt
    assert np.sqrt(np.mean((y - _true_delta(plugin, cfg, z)) ** 2)) > 20 * err["rk4"]


# --------------------------------------------------------------------------- noisy data, end to end
def _noisy_files(plugin, cfg, system, folder, sigma: dict[str, float], seed: int = 0):
    """200 quad2d trajectories of 30 steps, measurement noise of standard deviation ``sigma[name]`` on the
    recorded states, written to ``.csv`` and ``.npz``."""
    big = cfg.model_validate({**cfg.model_dump(), "data": {**cfg.data.model_dump(), "n_trajectories": 200}})
    data = sample_data(plugin, big, seed=seed)
    s = np.array([sigma.get(n, 0.0) for n in system.plant_state_names])
    noisy = Dataset(data.t, data.x + s * np.random.default_rng(100 + seed).standard_normal(data.x.shape), data.u,
                    state_names=data.state_names, input_names=data.input_names, units=data.units)
    return noisy.save(folder / "noisy.csv"), noisy.save(folder / "noisy.npz")


def _open_loop_factors(plugin, cfg, system, checkpoint) -> dict[str, float]:
    """Nominal open-loop error divided by the learned one (Section 6.1), per reference."""
    res, _ = load_checkpoint(checkpoint)
    true = plugin.true_residual(cfg)
    out = {}
    for ref in plugin.references(cfg):
        nominal = evaluate_open_loop(system, compose(system, None), true, ref).error
        learned = evaluate_open_loop(system, compose(system, res), true, ref).error
        out[ref.name] = nominal / learned
    return out


def _train(args, capsys) -> dict:
    assert main(["train", *args, "--quiet", "--threads", "1"]) == 0
    return json.loads(capsys.readouterr().out)


def test_noisy_positions_and_angles_from_csv_and_npz(quad, tmp_path, capsys):
    """σ = 1e-3 on the positions (px, py) and on the angle θ.  Smoothing: the learned open-loop error at least
    5× below nominal, from either file (the same weights).  Plain finite differences, measured here with
    this seed: about 17× (circle) and 16× (lemniscate); these noises hardly reach the velocity block's targets
    (Δ_2 reads v; θ enters only through f̄_2)."""
    plugin, cfg, system = quad
    csv, npz = _noisy_files(plugin, cfg, system, tmp_path, {"px": 1e-3, "py": 1e-3, "theta": 1e-3})
    ck = {}
    for f in (csv, npz):
        out = _train(["quad2d", "--data", str(f), "--smoothing", "savgol", "--out", str(f.with_suffix(".pt"))], capsys)
        assert out["data"] == [str(f)] and out["smoothing"] == "savgol" and out["n_train"] + out["n_val"] == 6000
        ck[f.suffix] = f.with_suffix(".pt")
    a, b = (load_checkpoint(ck[s])[0].state_dict() for s in (".csv", ".npz"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    smoothed = _open_loop_factors(plugin, cfg, system, ck[".csv"])
    plain_ck = tmp_path / "plain.pt"
    _train(["quad2d", "--data", str(csv), "--out", str(plain_ck)], capsys)
    plain = _open_loop_factors(plugin, cfg, system, plain_ck)
    print(f"nominal / learned open-loop error, noise on positions and angle: smoothed {smoothed}, plain {plain}")
    assert min(smoothed.values()) >= 5, smoothed
    meta = load_checkpoint(ck[".csv"])[1]
    assert meta["config"]["data"]["recorded"][0]["transitions"] == 6000 and meta["report"]["smoothing"] == "savgol"


def test_noise_on_every_state_needs_smoothing(quad, tmp_path, capsys):
    """σ = 1e-3 on every recorded state (velocities too): plain finite differences carry about √2 σ / dt
    = 0.14 m/s² of noise into targets of order 1e-2 and stay below 5× (measured: 2.0× and 1.4×);
    Savitzky–Golay smoothing before differencing gets at least 5× (measured: 15× and 11×)."""
    plugin, cfg, system = quad
    csv, _ = _noisy_files(plugin, cfg, system, tmp_path, {n: 1e-3 for n in system.plant_state_names})
    f = {}
    for sm in ("none", "savgol"):
        out = tmp_path / f"{sm}.pt"
        _train(["quad2d", "--data", str(csv), "--smoothing", sm, "--out", str(out)], capsys)
        f[sm] = _open_loop_factors(plugin, cfg, system, out)
    print(f"nominal / learned open-loop error, noise on every state: smoothed {f['savgol']}, plain {f['none']}")
    assert min(f["savgol"].values()) >= 5, f
    assert max(f["none"].values()) < 5, f


def test_smoothing_reduces_target_noise_on_irregular_data(quad):
    plugin, cfg, system = quad
    data = _irregular(plugin, cfg, system, n=30, jitter=0.2)
    rng = np.random.default_rng(7)
    noisy = Dataset.from_trajectories([Trajectory(tr.t, tr.x + 1e-3 * rng.standard_normal(tr.x.shape), tr.u)
                                       for tr in data.trajectories])
    st = plugin.residual_structure(cfg)
    z_clean = np.concatenate([tr.x[:-1, 2:4] for tr in data.trajectories])
    truth = _true_delta(plugin, cfg, z_clean)
    rms = {}
    for sm in (SmoothingConfig(), SmoothingConfig(method="savgol", window=15),
               SmoothingConfig(method="spline")):
        _, y = residual_targets(system, noisy, st, "rk4", sm)[2]
        rms[sm.method] = float(np.sqrt(np.mean((y - truth) ** 2)))
    assert rms["savgol"] < 0.2 * rms["none"] and rms["spline"] < 0.2 * rms["none"], rms


# --------------------------------------------------------------------------- validation
def _csv(tmp_path, rows: list[str], header: str = QUAD_COLUMNS, name: str = "rec.csv",
         units: str | None = "# units: t=s, px=m, vx=m/s") -> str:
    lines = ["# a recording"] + ([units] if units else []) + [header] + rows
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return str(p)


def _rows(n: int, tid: str = "0", t0: float = 0.0, dt: float = 0.01) -> list[str]:
    out = []
    for k in range(n):
        u = "9.81,0.0" if k < n - 1 else ","
        out.append(f"{tid},{t0 + k * dt:.4f},{0.1 * k},0.0,0.1,0.0,0.0,0.0,{u}")
    return out


def test_a_clean_small_file_loads(quad, tmp_path):
    _, _, system = quad
    path = _csv(tmp_path, _rows(4) + _rows(3, "b"))
    with warnings.catch_warnings():
        warnings.simplefilter("error", FlatresDataWarning)  # nothing to report on a clean file
        data = Dataset.load(path, system)
    assert [tr.name for tr in data.trajectories] == ["0", "b"] and data.n_transitions == 5
    assert list(data.trajectories[1].rows) == [8, 9, 10]


def test_smoothing_settings(tmp_path, capsys):
    from pydantic import ValidationError

    from flatres.config import TrainConfig

    assert TrainConfig(smoothing="savgol").smoothing == SmoothingConfig(method="savgol")  # --set train.smoothing=…
    with pytest.raises(ValidationError, match="window must be odd"):
        SmoothingConfig(method="savgol", window=10)
    with pytest.raises(ValidationError, match="order 5 must be below the window 5"):
        SmoothingConfig(method="savgol", window=5, order=5)
    path = _csv(tmp_path, _rows(4))
    assert main(["train", "quad2d", "--data", path, "--n-trajectories", "5"]) == 2
    assert "with --data nothing is simulated" in capsys.readouterr().err
    assert main(["train", "quad2d", "--data", path, "--set", "train.smoothing.window=4"]) == 2
    assert "train.smoothing" in capsys.readouterr().err


BAD = {
    "non-increasing t": (lambda rows: rows[:2] + [rows[2].replace("0.0200", "0.0100")] + rows[3:], 6, "t",
                         "t = 0.01 does not increase from the previous row's t = 0.01 (row 5) within trajectory '0'"),
    "NaN row": (lambda rows: rows[:3] + [rows[3].replace(",0.1,0.0,0.0", ",nan,0.0,0.0", 1)] + rows[4:], 7, "vx",
                "is nan; non-finite values are refused"),
    "too short": (lambda rows: rows + ["x,1.0,0,0,0,0,0,0,,"], 10, "trajectory",
                  "trajectory 'x' has 1 row (rows 10–10); the residual targets need at least 2 rows"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_files_name_file_row_and_column(quad, tmp_path, capsys, case):
    _, _, system = quad
    edit, row, column, what = BAD[case]
    path = _csv(tmp_path, edit(_rows(6)))
    with pytest.raises(UsageError) as e:
        Dataset.load(path, system)
    assert str(e.value).startswith(f"{path}: row {row}, column {column}: {what}"), str(e.value)
    assert main(["train", "quad2d", "--data", path, "--out", str(tmp_path / "m.pt")]) == 2
    err = capsys.readouterr().err
    assert f"flatres: error: {path}: row {row}, column {column}: {what}" in err
    assert not (tmp_path / "m.pt").exists()


def test_wrong_column_name(quad, tmp_path, capsys):
    _, _, system = quad
    path = _csv(tmp_path, _rows(4), header=QUAD_COLUMNS.replace("py", "pz"))
    with pytest.raises(UsageError, match=re.escape(f"{path}: row 3, column pz: unknown column 'pz' (did you mean "
                                                   "'py'?); the plant's columns are trajectory, t, px, py")):
        Dataset.load(path, system)
    path = _csv(tmp_path, [r.rsplit(",", 1)[0] for r in _rows(4)], header=QUAD_COLUMNS.replace(",tau", ""))
    with pytest.raises(UsageError, match=re.escape(f"{path}: row 3, column tau: the column 'tau' is missing")):
        Dataset.load(path, system)
    assert main(["train", "unicycle", "--data", _csv(tmp_path, _rows(4), units=None)]) == 2
    assert "column vx: unknown column 'vx' (did you mean 'v'?)" in capsys.readouterr().err  # another plant's file


def test_too_short_for_smoothing(quad, tmp_path, capsys):
    _, cfg, system = quad
    path = _csv(tmp_path, _rows(20) + _rows(8, "short"))
    need = min_samples(cfg.train.model_copy(update={"smoothing": SmoothingConfig(method="savgol")}))
    assert need == 15
    with pytest.raises(UsageError, match=re.escape(f"{path}: row 24, column trajectory: trajectory 'short' has 8 "
                                                   "rows (rows 24–31); the residual targets need at least 15")):
        Dataset.load(path, system, min_samples=need)
    assert main(["train", "quad2d", "--data", path, "--smoothing", "savgol", "--out", str(tmp_path / "m.pt")]) == 2
    assert "row 24, column trajectory: trajectory 'short' has 8 rows" in capsys.readouterr().err
    # the trainer checks the same for datasets built in Python
    data = Dataset.load(path, system)
    with pytest.raises(UsageError, match=r"row 24, column trajectory: trajectory 'short' has 8 sample\(s\); the rk4 "
                                         r"targets with savgol smoothing \(window 15\) need at least 15"):
        residual_targets(system, data, ResidualStructure(r=4, blocks={2: (2,)}), "rk4",
                         SmoothingConfig(method="savgol"))


def test_units_are_checked(quad, tmp_path):
    _, _, system = quad
    path = _csv(tmp_path, _rows(4), units="# units: t=s, px=m, vx=km/h")
    with pytest.raises(UsageError, match=re.escape(f"{path}: row 2, column vx: unit 'km/h' in the file, the "
                                                   "plugin's plant uses 'm/s'")):
        Dataset.load(path, system)
    ok = _csv(tmp_path, _rows(4), units="# units: t=s, tau=N·m, theta=rad", name="ok.csv")
    assert Dataset.load(ok, system).n_transitions == 3


def test_other_cell_problems(quad, tmp_path):
    _, _, system = quad
    rows = _rows(5)
    cases = [
        (rows[:2] + [rows[2].replace("9.81,0.0", ",0.0")] + rows[3:], 6, "F",
         "is empty (only the last row of a trajectory may leave its input empty)"),
        (rows[:2] + [rows[2].replace(",0.1,", ",abc,", 1)] + rows[3:], 6, "vx", "'abc' is not a number"),
        (rows + _rows(2, "1", 1.0) + _rows(2, "0", 2.0), 11, "trajectory",
         "trajectory '0' appears again after other trajectories (its earlier rows end at row 8)"),
        (rows[:2] + [rows[2] + ",1"] + rows[3:], 6, "#11 (beyond the header)", "the row has 11 cells"),
    ]
    for i, (body, row, col, what) in enumerate(cases):
        path = _csv(tmp_path, body, name=f"c{i}.csv")
        with pytest.raises(UsageError) as e:
            Dataset.load(path, system)
        assert str(e.value).startswith(f"{path}: row {row}, column {col}: {what}"), str(e.value)


def test_drop_policy_and_gaps_split_trajectories(quad, tmp_path):
    _, _, system = quad
    rows = _rows(12)
    rows[4] = rows[4].replace(",0.1,0.0,0.0", ",inf,0.0,0.0", 1)  # a bad state on row 8: dropped, split there
    rows[8] = rows[8].replace("9.81,0.0", "nan,0.0")  # a bad input on row 12: the piece ends there
    path = _csv(tmp_path, rows + _rows(4, "g", 1.0) + [
        "h,0.0,0,0,0,0,0,0,9.8,0", "h,0.01,0,0,0,0,0,0,9.8,0", "h,0.02,0,0,0,0,0,0,9.8,0",
        "h,0.50,0,0,0,0,0,0,9.8,0", "h,0.51,0,0,0,0,0,0,9.8,0", "h,0.52,0,0,0,0,0,0,,"])
    with pytest.raises(UsageError, match=r"row 8, column vx: is inf"):
        Dataset.load(path, system)
    with pytest.warns(FlatresDataWarning, match=r"1 row\(s\) .* dropped and 1 non-finite input\(s\) cut .* 1 "
                                                r"step\(s\) longer than 5 × the median step"):
        data = Dataset.load(path, system, nonfinite="drop")
    pieces = {tr.name: list(tr.rows) for tr in data.trajectories}
    assert pieces == {"0#1": [4, 5, 6, 7], "0#2": [9, 10, 11, 12], "0#3": [13, 14, 15], "g": [16, 17, 18, 19],
                      "h#1": [20, 21, 22], "h#2": [23, 24, 25]}
    assert data.n_transitions == 3 + 3 + 2 + 3 + 2 + 2
    with pytest.warns(FlatresDataWarning):
        whole = Dataset.load(path, system, nonfinite="drop", gap_factor=None)
    assert {tr.name: tr.n_samples for tr in whole.trajectories}["h"] == 6


def test_npz_problems_name_the_array_row(quad, tmp_path):
    plugin, cfg, system = quad
    data = _irregular(plugin, cfg, system, n=3, steps=5)
    path = data.save(tmp_path / "a.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["theta"] = arrays["theta"].copy()
    arrays["theta"][7] = np.nan
    np.savez(tmp_path / "b.npz", **arrays)
    with pytest.raises(UsageError, match=re.escape(f"{tmp_path / 'b.npz'}: row 7, column theta: is nan")):
        Dataset.load(tmp_path / "b.npz", system)
    arrays["pz"] = arrays.pop("py")
    np.savez(tmp_path / "c.npz", **arrays)
    with pytest.raises(UsageError, match=re.escape(f"{tmp_path / 'c.npz'}: row 0, column pz: unknown column 'pz'")):
        Dataset.load(tmp_path / "c.npz", system)
    (tmp_path / "d.npz").write_bytes(b"not a zip")
    with pytest.raises(UsageError, match="not a readable .npz"):
        Dataset.load(tmp_path / "d.npz", system)
    with pytest.raises(UsageError, match="unknown data format '.txt'"):
        Dataset.load(tmp_path / "e.txt", system)


def test_shipped_example_dataset_loads(quad):
    from pathlib import Path

    _, cfg, system = quad
    path = Path(__file__).resolve().parents[1] / "examples" / "data" / "quad2d_recorded.csv"
    assert path.stat().st_size < 200_000
    data = Dataset.load(path, system, min_samples=min_samples(cfg.train.model_copy(
        update={"smoothing": SmoothingConfig(method="savgol")})))
    assert data.n_trajectories == 20 and data.n_transitions == 600 and not data.uniform
    steps = np.concatenate([tr.dt for tr in data.trajectories])
    assert 0.009 <= steps.min() < steps.max() <= 0.011


# --------------------------------------------------------------------------- plugins without a true residual
class DintRecorded(SystemPlugin):
    """The double integrator known only from recordings: no true_residual, no true_plant."""

    name = "dint_recorded"
    description = "double integrator without a true model (test plugin)"

    def configs(self):
        return {"default": ExperimentConfig(
            system=self.name, name="default", residual={2: [2]},
            data=DataConfig(n_trajectories=60, duration=0.3, x0_low=[-1, -1], x0_high=[1, 1], u_low=[-1],
                            u_high=[1]),
            train={"epochs": 30, "targets": "rk4"},
            closed_loop=ClosedLoopConfig(gains=[4.0, 4.0], flat_state="forward-map", backend="buffer",
                                         nmpc={"horizon": 10}),
            references=[ReferenceConfig(name="sine", period=3.0)])}

    def build(self, config):
        return PureFeedbackSystem(
            name=self.name, m=1, r=2, f_bar=(lambda xs: xs[1], lambda xs: 2.0 * xs[2]),
            h=(lambda xs, xd: xd, lambda xs, xd: xd / 2.0), substate_names=(("q",), ("qd",)), input_names=("a",),
            units={"q": "m", "qd": "m/s", "a": "m/s²"})

    def check_region(self, config):
        return {"q": (-1, 1), "qd": (-1, 1), "a": (-1, 1)}

    def reference(self, rc, config):
        from flatres.reference import Reference

        return Reference("sine", 1, rc.period, lambda t: 0.5 * ca.sin(2 * t))


class DintPlant(DintRecorded):
    """The same, with the real plant given directly (a drag of −0.3 q̇), still without a true residual."""

    name = "dint_plant"

    def true_plant(self, config):
        x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
        return ca.Function("dint_true", [x, u], [ca.vertcat(x[1], 2.0 * u - 0.3 * x[1])])


@pytest.fixture
def dint_plugins():
    plugins = {p.name: register(p, replace=True) for p in (DintRecorded(), DintPlant())}
    yield plugins
    for name in plugins:
        unregister(name)


def test_plugin_without_true_residual_learns_from_a_file_and_runs_the_closed_loop(dint_plugins, tmp_path, capsys):
    from flatres.experiments.closed_loop import run_flat

    plant_plugin = dint_plugins["dint_plant"]
    cfg = plant_plugin.config()
    d = cfg.data
    rec = sample_dataset(plant_plugin.true_plant(cfg), n_trajectories=d.n_trajectories, n_steps=d.n_steps, dt=d.dt,
                         x0_low=np.array(d.x0_low), x0_high=np.array(d.x0_high), u_low=np.array(d.u_low),
                         u_high=np.array(d.u_high), seed=1)
    path = rec.save(tmp_path / "dint.csv", state_names=["q", "qd"], input_names=["a"])
    assert main(["check", "dint_recorded", "--points", "100"]) == 0
    capsys.readouterr()
    ck = tmp_path / "dint.pt"
    assert main(["train", "dint_recorded", "--data", str(path), "--out", str(ck), "--quiet"]) == 0
    capsys.readouterr()
    res, meta = load_checkpoint(ck)
    assert meta["system"] == "dint_recorded"
    # the closed loop of the learned model on the user's plant, from Python
    system = plant_plugin.build(cfg)
    ref = plant_plugin.references(cfg)[0]
    x0 = np.asarray(compose(system, res).flat(ref.jet(0.0, 2)[0])[0]).ravel()
    plant = real_plant(plant_plugin, cfg, "the test")
    nominal, _ = run_flat(system, None, None, ref, cfg.closed_loop, x0, 0, plant=plant)
    learned, _ = run_flat(system, res, None, ref, cfg.closed_loop, x0, 0, plant=plant)
    assert np.isfinite(learned.error) and learned.error < 0.5 * nominal.error
    # and through the command line, which simulates the given plant; no 'true' rows without a true residual
    out = tmp_path / "cl"
    assert main(["reproduce", "dint_plant", "--part", "closed-loop", "--seeds", "1", "--nmpc-seeds", "1",
                 "--epochs", "3", "--jobs", "1", "--out", str(out)]) == 0
    res_cl = json.loads((out / "closed_loop.json").read_text())
    assert {"flat-nominal", "flat-learned", "nmpc"} <= {r["controller"] for r in res_cl["rows"]}
    assert res_cl["true_model_rows"] == []
    out = tmp_path / "ol"
    assert main(["reproduce", "dint_plant", "--part", "open-loop", "--seeds", "1", "--epochs", "3", "--jobs", "1",
                 "--out", str(out)]) == 0
    assert "'true' rows (the flat map of f̄ + Δ) are left out" in capsys.readouterr().err
    assert {r["model"] for r in json.loads((out / "open_loop.json").read_text())["rows"]} == {"nominal", "learned"}


@pytest.mark.parametrize("part, purpose", [("closed-loop", "the closed-loop experiment"),
                                           ("open-loop", "the open-loop experiment")])
def test_experiments_that_simulate_say_what_they_need(dint_plugins, tmp_path, capsys, part, purpose):
    rc = main(["reproduce", "dint_recorded", "--part", part, "--seeds", "1", "--epochs", "1", "--jobs", "1",
               "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert (f"system dint_recorded: {purpose} simulates the real system, which needs the plugin to give "
            "`true_plant`") in err and "or `true_residual`" in err and "it gives neither" in err
    assert main(["train", "dint_recorded", "--out", str(tmp_path / "m.pt")]) == 2
    assert "sampling training data simulates the real system" in capsys.readouterr().err
