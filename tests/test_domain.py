"""The training domain of a learned residual and the out-of-distribution warning of every evaluation."""

import json

import numpy as np

import flatres
from flatres.checkpoints import load_checkpoint, save_checkpoint
from flatres.cli import main
from flatres.config import ReferenceConfig
from flatres.domain import along_reference


def test_the_warning_fires_beyond_the_data_and_stays_quiet_inside(tmp_path):
    """quad2d `paper` data start with |v| ≤ 0.5 m/s: the circle at a period of 5 s (1.26 m/s) leaves the training
    range of the velocity block from t = 0, the paper's 14 s circle and lemniscate (0.45 m/s) never do; the domain
    survives a checkpoint."""
    q = flatres.system("quad2d", overrides={"data.n_trajectories": 400, "train.epochs": 1})
    res, _ = q.fit(q.simulate(0), 0)
    save_checkpoint(tmp_path / "m.pt", res, system="quad2d", config=q.config.model_dump(mode="json"))
    res2, _ = load_checkpoint(tmp_path / "m.pt")
    assert res2.domain == res.domain
    fm = q.compose(res2)
    fast = q.plugin.reference(ReferenceConfig(name="circle", period=5.0), q.config)
    rep = along_reference(res2, fm, fast, 0.01)
    assert rep.fraction > 0.9 and rep.first_t == 0.0 and ("vy" in rep.where or "vx" in rep.where)
    for ref in q.references():
        assert along_reference(res2, fm, ref, 0.01).fraction == 0.0
    assert along_reference(None, q.compose(None), fast, 0.01) is None


def test_open_loop_rows_carry_the_warning(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["reproduce", "quad2d", "--part", "open-loop", "--seeds", "1", "--n-trajectories", "200",
                 "--epochs", "1", "--jobs", "1", "--set", "references.0.period=5", "--allow-infeasible",
                 "--out", str(out)]) == 0
    rows = {(r["reference"], r["model"]): r for r in json.loads((out / "open_loop.json").read_text())["rows"]}
    assert rows[("circle", "learned")]["ood_fraction"] > 0.9 and rows[("circle", "learned")]["ood_first_t"] == 0.0
    assert rows[("lemniscate", "learned")]["ood_fraction"] == 0.0
    assert rows[("circle", "nominal")]["ood_fraction"] is None
    assert "out of the training data" in (out / "open_loop.md").read_text()
    assert np.isfinite(rows[("circle", "learned")]["error_mean"])
