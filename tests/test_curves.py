"""``flatres reproduce SYSTEM --part curves``: the learned open-loop error (Section 6.1) against the number of
training trajectories and against measurement noise with and without smoothing, at tiny sizes."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from flatres.cli import main
from flatres.experiments.curves import CurvesResults, curve_figure, curves_markdown
from flatres.experiments.open_loop import evaluate_open_loop
from flatres.experiments.report import _fmt
from flatres.flatmap import compose
from flatres.plugins import get_system, real_plant, true_residual_or_none

#: 2 trajectory counts; 2 noise levels × 2 smoothing methods at 40 trajectories; 1 seed of 1 epoch; 1 s references
SMALL = ["reproduce", "quad2d", "--part", "curves", "--seeds", "1", "--jobs", "1", "--epochs", "1",
         "--n-trajectories", "40", "--duration", "1"]
TINY = [*SMALL, "--set", "curves.n_trajectories=[20,40]", "--set", "curves.noise=[0,1e-3]",
        "--set", 'curves.smoothing=["none","savgol"]']
PNG = b"\x89PNG\r\n\x1a\n"


def _load(out) -> CurvesResults:
    return CurvesResults.model_validate_json((out / "curves.json").read_text())


@pytest.fixture(scope="module")
def curves(tmp_path_factory):
    out = tmp_path_factory.mktemp("curves")
    assert main([*TINY, "--out", str(out)]) == 0
    return out


def test_the_json_has_a_point_per_setting_and_reference(curves):
    res = _load(curves)
    refs = ["circle", "lemniscate"]
    assert res.references == refs and res.seeds == [0]
    assert [(p.n_trajectories, p.reference) for p in res.data] == [(n, r) for n in (20, 40) for r in refs]
    assert [(p.smoothing, p.measurement_noise, p.reference) for p in res.noise] == [
        (m, s, r) for m in ("none", "savgol") for s in (0.0, 1e-3) for r in refs]
    assert all(p.measurement_noise == 0 and p.smoothing == "none" for p in res.data)
    assert all(p.n_trajectories == 40 for p in res.noise)
    for p in res.data + res.noise:  # 30 transitions per trajectory of 0.3 s, split into fit and validation
        assert p.n_transitions == 30 * p.n_trajectories == p.n_train + p.n_val
        assert p.n_val == round(0.2 * p.n_transitions)
        assert p.n_seeds == 1 and len(p.errors) == 1 and np.isfinite(p.error_mean) and p.error_std == 0
        assert p.ood_fraction is not None  # the training domain is checked along every reference
    # 5 models: 20 and 40 trajectories without noise, and the three other (σ, smoothing) pairs at 40
    assert len(res.models) == 5 and all(m.trained_now for m in res.models)
    assert sorted(p.name for p in (curves / "models").glob("*.pt")) == sorted(m.file for m in res.models)
    # the point the two sweeps share (40 trajectories, σ = 0, no smoothing) is one model and one evaluation
    shared = [p for p in res.noise if p.measurement_noise == 0 and p.smoothing == "none"]
    assert [(p.errors, p.models) for p in shared] == [(p.errors, p.models) for p in res.data if p.n_trajectories == 40]
    # noise of 1e-3 on every recorded state changes what is learned
    noisy = {(p.smoothing, p.reference): p.errors for p in res.noise if p.measurement_noise > 0}
    assert all(noisy[("none", r)] != next(p.errors for p in shared if p.reference == r) for r in refs)
    assert res.failures == [] and all(e < 1e-6 for e in res.true.values())


def test_the_nominal_line_is_the_nominal_open_loop(curves):
    res = _load(curves)
    plugin = get_system("quad2d")
    cfg = res.config
    system = plugin.build(cfg)
    fm = compose(system, None)
    for ref in plugin.references(cfg):
        direct = evaluate_open_loop(system, fm, true_residual_or_none(plugin, cfg), ref, cfg.open_loop.dt,
                                    plant=real_plant(plugin, cfg, "test")).error
        assert res.nominal[ref.name] == direct


def _table(md: str, title: str) -> list[list[str]]:
    body = md.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in body.splitlines()
            if ln.startswith("|") and not ln.startswith("|---")]


def test_the_tables_and_figures_show_the_json(curves):
    res = _load(curves)
    md = (curves / "curves.md").read_text()
    assert md == curves_markdown(res)
    assert "Command: `flatres reproduce quad2d --part curves" in md
    nominal = [_fmt(res.nominal[r]) for r in res.references]
    for title, points, lead in (("Data efficiency", res.data, 0), ("Measurement noise", res.noise, 2)):
        head, *rows = _table(md, title)
        assert head[lead:] == ["trajectories", "transitions (fit / validation)", *res.references]
        assert rows[-1][0] == "nominal (no residual)" and rows[-1][-2:] == nominal
        assert len(rows) - 1 == len(points) // 2
        for row, pair in zip(rows, zip(points[::2], points[1::2])):
            p = pair[0]
            assert row[lead:lead + 2] == [str(p.n_trajectories), f"{p.n_transitions} ({p.n_train} / {p.n_val})"]
            assert [c.rstrip(" ⚠") for c in row[-2:]] == [_fmt(q.error_mean) for q in pair]
            if lead:
                assert row[:2] == [{0: "0", 1e-3: "1e-3"}[p.measurement_noise], p.smoothing]
    for sweep, points in (("data", res.data), ("noise", res.noise)):
        png = curves / f"curves_{sweep}.png"
        assert png.read_bytes()[:8] == PNG
        fig = curve_figure(res, sweep)
        for ax, ref in zip(fig.axes, res.references):
            flat = [ln for ln in ax.lines if len(set(ln.get_ydata())) == 1 and ln.get_linestyle() == "--"]
            assert [float(ln.get_ydata()[0]) for ln in flat] == [res.nominal[ref]]  # the nominal line
            drawn = sorted(float(y) for ln in ax.lines if ln not in flat and ln.get_marker() in "os^vD"
                           for y in ln.get_ydata())  # the learned lines, not their error-bar caps
            assert drawn == sorted(p.error_mean for p in points if p.reference == ref)
            assert ax.get_yscale() == "log" and ax.get_xscale() in ("log", "symlog")


def test_a_finished_run_reruns_from_its_caches(curves):
    before = _load(curves)
    assert main([*TINY, "--out", str(curves)]) == 0
    again = _load(curves)
    assert again.tasks_run == 0 and not any(m.trained_now for m in again.models)
    assert again.data == before.data and again.noise == before.noise and again.nominal == before.nominal
    assert not (curves / "stale").exists()  # the earlier results had the same settings: rewritten in place


@pytest.mark.parametrize("extra, fragment", [
    (["--nmpc-seeds", "1"], "--nmpc-seeds is the closed loop's"),
    (["--set", "data.duration=0.1"], "savgol smoothing (window 15) needs trajectories of at least 15 samples"),
    (["--set", "curves.noise=[0,-1e-3]"], "curves.noise must be finite and non-negative"),
    (["--set", "curves.n_trajectories=[20,20]"], "curves.n_trajectories gives a value twice"),
    (["--address", "127.0.0.1:6379"], "needs --executor ray"),
])
def test_the_command_refuses_before_any_work(tmp_path, capsys, extra, fragment):
    out = tmp_path / "out"
    assert main([*SMALL, "--out", str(out), *extra]) == 2
    assert fragment in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed (pip install 'flatres[ray]')")
def test_ray_gives_the_local_curves(curves, tmp_path):
    import shutil

    out = tmp_path / "ray"
    shutil.copytree(curves / "models", out / "models")  # the models are reused; every evaluation runs on Ray
    assert main([*TINY, "--out", str(out), "--executor", "ray", "--jobs", "2"]) == 0
    local, ray = _load(curves), _load(out)
    assert "Ray" in ray.executor and ray.tasks_run == 6  # the nominal open loop and 5 learned ones
    assert json.dumps([p.model_dump() for p in ray.data + ray.noise]) == \
        json.dumps([p.model_dump() for p in local.data + local.noise])
