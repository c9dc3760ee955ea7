"""Plugins through the entry-point group, and the command line."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flatres.cli import main
from flatres.plugins import _collect, plugin_manager

#: the plugin tutorial's package (docs/plugins.md includes its files): the test installs exactly this folder
DINT_PACKAGE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "flatres-dint"


@pytest.fixture(scope="module")
def third_party(tmp_path_factory):
    """``pip install --no-deps --target DIR`` of the tutorial's package (a copy, so that the build leaves nothing
    in the repository); DIR goes on ``PYTHONPATH`` of the commands."""
    tmp = tmp_path_factory.mktemp("dint")
    src = tmp / "flatres-dint"
    shutil.copytree(DINT_PACKAGE, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    target = tmp / "site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--quiet",
                           "--target", str(target), str(src)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (target / "flatres_dint.py").read_text() == (DINT_PACKAGE / "flatres_dint.py").read_text()
    assert list(target.glob("flatres_dint-*.dist-info/entry_points.txt"))
    return target


def _run(args, extra_path=None):
    env = dict(os.environ, FLATRES_NMPC_JIT="0")
    if extra_path:
        env["PYTHONPATH"] = str(extra_path) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "flatres.cli", *args], capture_output=True, text=True, env=env,
                          timeout=300)


def test_third_party_package_appears_and_runs_through_the_framework(third_party, tmp_path):
    out = _run(["list"], third_party)
    assert out.returncode == 0, out.stderr
    assert "dint         m=1 r=2  configs: default (default: default)" in out.stdout and "quad2d" in out.stdout
    chk = _run(["check", "dint", "--points", "200"], third_party)
    assert chk.returncode == 0, chk.stdout + chk.stderr
    assert "all points regular and consistent" in chk.stdout
    refs = _run(["check", "dint", "--references"], third_party)
    assert refs.returncode == 0, refs.stdout + refs.stderr
    assert len([ln for ln in refs.stdout.splitlines() if ln.split()[:1] == ["sine"] and "admitted" in ln]) == 2
    rep = _run(["reproduce", "dint", "--part", "all", "--seeds", "2", "--nmpc-seeds", "1", "--epochs", "2",
                "--duration", "2", "--jobs", "1", "--out", str(tmp_path / "out")], third_party)
    assert rep.returncode == 0, rep.stderr
    res = json.loads((tmp_path / "out" / "open_loop.json").read_text())
    rows = {(r["reference"], r["model"]): r for r in res["rows"]}
    assert rows[("sine", "true")]["error_mean"] < 1e-8
    assert rows[("sine", "learned")]["error_mean"] < rows[("sine", "nominal")]["error_mean"]
    # --duration reaches the plugin's reference (the tutorial passes rc.duration, not rc.period): 2 s at 0.01 s
    assert res["config"]["references"][0]["duration"] == 2
    cl = json.loads((tmp_path / "out" / "closed_loop.json").read_text())
    ctrl = {r["controller"]: r for r in cl["rows"]}
    assert {"flat-nominal", "flat-learned", "nmpc"} <= set(ctrl)
    assert all(np.isfinite(r["error_mean"]) for r in ctrl.values())
    assert "flat-true" in {r["controller"] for r in cl["true_model_rows"]}


def test_the_tutorial_reference_takes_the_duration(third_party, monkeypatch):
    """The plugin's reference lasts its configured duration (``--duration``), with the curve of its period."""
    monkeypatch.syspath_prepend(str(third_party))
    import flatres_dint

    from flatres.config import ReferenceConfig

    plugin = flatres_dint.DoubleIntegrator()
    cfg = plugin.config()
    one = plugin.reference(ReferenceConfig(name="sine", period=6.0), cfg)
    short = plugin.reference(ReferenceConfig(name="sine", period=6.0, duration=1.0), cfg)
    assert (one.duration, short.duration) == (6.0, 1.0)
    t = np.array([0.0, 0.7, 1.5])
    assert np.allclose(one.jet(t, 0)[:, 0], np.sin(2 * np.pi * t / 6.0))
    assert np.allclose(short.jet(t, 2), one.jet(t, 2))


def test_duplicate_system_names_are_refused():
    class P:
        @staticmethod
        def flatres_systems():
            from flatres.plugins import get_system

            return [get_system("quad2d")]

    from flatres.plugins import hookimpl

    P.flatres_systems = hookimpl(P.flatres_systems)
    with pytest.raises(ValueError, match="two plugins register the system name 'quad2d'"):
        _collect(plugin_manager(extra=(P,)))


def test_list_shows_quad2d(capsys):
    assert main(["list"]) == 0
    assert "quad2d" in capsys.readouterr().out


def test_check_reports_singular_set(capsys):
    assert main(["check", "quad2d", "--box", "F=-2:15", "--points", "500"]) == 3
    out = capsys.readouterr().out
    assert "singular set" in out and "F <= " in out
    assert main(["check", "quad2d", "--points", "300"]) == 0


def test_check_rejects_bad_boxes(capsys):
    assert main(["check", "quad2d", "--box", "F=1"]) == 2
    assert "NAME=LO:HI" in capsys.readouterr().err
    assert main(["check", "quad2d", "--box", "G=1:2"]) == 2
    assert "coordinates of quad2d" in capsys.readouterr().err


def test_unknown_system_and_config(capsys):
    assert main(["check", "nosuch"]) == 2
    assert "known systems" in capsys.readouterr().err
    assert main(["check", "quad2d", "--config", "nope"]) == 2
    assert "paper-text" in capsys.readouterr().err


def test_reproduce_writes_the_contracted_files(tmp_path, capsys):
    out = tmp_path / "ol"
    rc = main(["reproduce", "quad2d", "--part", "open-loop", "--seeds", "2", "--n-trajectories", "80",
               "--epochs", "2", "--jobs", "1", "--out", str(out)])
    assert rc == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "| circle | nominal |" in printed
    assert "projected wall" in captured.err and "timing.json" in captured.err
    res = json.loads((out / "open_loop.json").read_text())
    assert res["system"] == "quad2d" and res["part"] == "open-loop"
    assert res["config"]["name"] == "paper" and res["config"]["data"]["n_trajectories"] == 80
    assert len(res["rows"]) == 6
    for row in res["rows"]:
        assert row["reference"] in ("circle", "lemniscate") and row["model"] in ("nominal", "true", "learned")
        for key in ("error_mean", "error_std", "n_seeds"):
            assert key in row
        assert row["n_seeds"] == (2 if row["model"] == "learned" else 1)
    assert (out / "open_loop.md").read_text().startswith("# Open-loop error")
    assert (out / "open_loop.png").read_bytes()[:4] == b"\x89PNG"
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    # where the time went: one task per seed, timed where it ran, and the projection for more workers
    timing = json.loads((out / "timing.json").read_text())["open-loop"]
    tasks = [t for ph in timing["phases"] for t in ph["task_s"]]
    assert sum(ph["tasks"] for ph in timing["phases"]) == len(tasks) >= 2 and min(tasks) > 0
    proj = timing["projected_wall_s"]
    assert proj["1"] >= proj["2"] >= proj["32"] >= timing["serial_s"] and timing["wall_s"] >= sum(tasks) * 0.99
    # a second run reuses the trained models
    before = sorted(p.stat().st_mtime_ns for p in (out / "models").iterdir())
    assert main(["reproduce", "quad2d", "--part", "open-loop", "--seeds", "2", "--n-trajectories", "80",
                 "--epochs", "2", "--jobs", "1", "--out", str(out)]) == 0
    assert sorted(p.stat().st_mtime_ns for p in (out / "models").iterdir()) == before


def test_reproduce_closed_loop_and_all(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("FLATRES_NMPC_JIT", "0")
    out = tmp_path / "cl"
    args = ["reproduce", "quad2d", "--part", "all", "--seeds", "2", "--nmpc-seeds", "1", "--n-trajectories", "80",
            "--epochs", "2", "--jobs", "1", "--duration", "0.5", "--out", str(out)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "# Open-loop error" in printed and "# Closed-loop tracking error" in printed
    res = json.loads((out / "closed_loop.json").read_text())
    assert res["system"] == "quad2d" and res["part"] == "closed-loop" and res["config"]["name"] == "paper"
    rows = {(r["reference"], r["controller"]): r for r in res["rows"]}
    # the paper's design (flat-nominal, flat-learned), the LQG design beside it, flat-mpc and the NMPCs
    controllers = ("flat-nominal", "flat-learned", "flat-lqg", "flat-mpc", "nmpc-paper", "nmpc", "nmpc-fast")
    assert set(rows) == {(ref, c) for ref in ("circle", "lemniscate") for c in controllers}
    for (_ref, c), row in rows.items():
        assert row["n_seeds"] == (1 if c.startswith("nmpc") or c == "flat-mpc" else 2)
        t = row["time_per_update_s"]
        assert 0 < t["median"] <= t["p95"] and t["mean"] > 0 and t["std"] >= 0
        assert row["saturations"] >= 0
        assert (row["solver_failures"] is not None) == c.startswith("nmpc")
        assert np.isfinite(row["error_mean"]) and row["error_std"] >= 0
    assert {r["controller"] for r in res["true_model_rows"]} == {"flat-true", "flat-lqg", "flat-mpc", "nmpc-paper",
                                                                 "nmpc", "nmpc-fast"}
    lqg = rows[("circle", "flat-lqg")]["build"]
    assert lqg["design"] == "lqg" and 0 < lqg["bandwidth"] <= lqg["bandwidth_max"]
    strong = res["config"]["closed_loop"]["nmpc_strong"]  # derived in time units, recorded with the results
    assert strong["input_reference"] and strong["warm_start"] == "flat" and strong["horizon"] * strong["dt"] >= 0.5
    assert (out / "closed_loop.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "closed_loop.md").read_text().startswith("# Closed-loop tracking error")
    # the models trained for the open loop were reused by the closed loop: one checkpoint per seed
    assert sorted(p.name for p in (out / "models").iterdir()) == ["paper-seed0.pt", "paper-seed1.pt"]


def test_nmpc_seeds_must_not_exceed_seeds(tmp_path, capsys):
    assert main(["reproduce", "quad2d", "--part", "closed-loop", "--seeds", "1", "--nmpc-seeds", "3",
                 "--out", str(tmp_path)]) == 2
    assert "--nmpc-seeds" in capsys.readouterr().err
