"""The CasADi twin of a trained residual equals the torch module (float64), and checkpoints round-trip."""

import casadi as ca
import numpy as np
import pytest
import torch

from flatres.checkpoints import load_checkpoint, save_checkpoint
from flatres.residual import ACTIVATIONS, NeuralResidual, ResidualStructure


def _twin_vs_torch(res: NeuralResidual, block: int, Z: np.ndarray) -> float:
    deps = res.structure.blocks[block]
    z = ca.SX.sym("z", len(deps) * res.m)
    f = ca.Function("f", [z], [res.module[str(block)].casadi(z)])
    ca_out = np.asarray(f.map(Z.shape[0])(Z.T)).T
    with torch.no_grad():
        t_out = res.torch_block(block, torch.as_tensor(Z, dtype=torch.float64)).numpy()
    return float(np.max(np.abs(ca_out - t_out)))


@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
def test_twin_equals_torch(activation):
    torch.manual_seed(1)
    res = NeuralResidual(ResidualStructure(r=3, blocks={2: (1, 2), 3: (3,)}), 2, [16, 8], activation)
    res.module.double()
    with torch.no_grad():  # make the weights large enough that every regime of the activation is used
        for p in res.module.parameters():
            p.mul_(3.0)
    rng = np.random.default_rng(0)
    for blk in (2, 3):
        Z = rng.normal(scale=5.0, size=(500, len(res.structure.blocks[blk]) * 2))
        assert _twin_vs_torch(res, blk, Z) <= 1e-9


def test_unknown_or_rough_activation_is_refused():
    with pytest.raises(ValueError, match="relu"):
        NeuralResidual(ResidualStructure(r=2, blocks={2: (1,)}), 2, [4], "relu")


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    res = NeuralResidual(ResidualStructure(r=4, blocks={2: (2,)}), 2, [32], "gelu")
    res.module.double()
    res.module["2"].set_normalisation([0.1, -0.2], [0.3, 0.4], [0.01, 0.02], [0.5, 0.6])
    path = save_checkpoint(tmp_path / "m.pt", res, system="quad2d", config={"a": 1})
    back, meta = load_checkpoint(path)
    assert meta["system"] == "quad2d" and meta["config"] == {"a": 1}
    assert back.structure == res.structure
    Z = np.random.default_rng(1).normal(size=(50, 2))
    with torch.no_grad():
        a = res.torch_block(2, torch.as_tensor(Z)).numpy()
        b = back.torch_block(2, torch.as_tensor(Z)).numpy()
    assert np.array_equal(a, b)
    assert _twin_vs_torch(back, 2, Z) <= 1e-9
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]  # nothing half-written left behind


def test_load_rejects_foreign_file(tmp_path):
    p = tmp_path / "x.pt"
    torch.save({"hello": 1}, p)
    with pytest.raises(ValueError, match="not a flatres checkpoint"):
        load_checkpoint(p)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")
