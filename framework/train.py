"""The shared trainer (the paper's Section 5, loss eq. ``loss-fn``) and checkpoints.

Residual targets come from one-step finite differences of plant data,
``Δ(τ_k) = (x_{k+1} − x_k)/(t_{k+1} − t_k) − f̄(x_k, u_k)`` (``targets="euler"``, the
paper's formula) or ``(x_{k+1} − RK4_f̄(x_k, u_k))/dt`` (``targets="rk4"``, the
published implementation's).  Each learned block ``Δ̂_i`` is a
:class:`~flatres.residual.BlockMLP` fitted with Adam on the squared error.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np
import torch
from pydantic import BaseModel
from tqdm.auto import tqdm

from .config import TrainConfig
from .residual import NeuralResidual, ResidualStructure, periodic_inputs
from .simulate import Dataset, rk4_step
from .system import PureFeedbackSystem

CHECKPOINT_FORMAT = 1


class TrainReport(BaseModel):
    """What a training run did: sizes, losses per epoch, wall time.

    ``train_loss`` is the optimised (normalised) loss, ``val_loss`` the mean squared error in raw units.
    """

    seed: int
    n_train: int
    n_val: int
    epochs: int
    train_loss: list[float]
    val_loss: list[float]
    wall_time_s: float
    targets: str


def residual_targets(system: PureFeedbackSystem, data: Dataset, structure: ResidualStructure,
                     method: str = "euler", at: str = "start") -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Inputs ``z = (x_j)_{j ∈ deps(i)}`` and finite-difference targets of ``Δ_i`` per learned block ``i``.

    Targets follow the paper's Section 5 (``method="euler"``) or the published
    implementation (``method="rk4"``); see the module docstring.  ``at="start"`` pairs the target of
    step ``k`` with the inputs at ``x_k`` (the paper's ``Δ(τ_k)``); ``at="midpoint"`` with
    ``(x_k + x_{k+1})/2``: a finite difference over a step is the step's mean of ``Δ``, which equals
    ``Δ`` at the start up to ``(dt/2) dΔ/dt`` and at the midpoint up to ``O(dt²)`` (on a stiff residual,
    friction on a light link, the first is a bias of several percent).  A block whose
    targets need sub-states that the plant does not expose is refused.
    """
    if at not in ("start", "midpoint"):
        raise ValueError(f"unknown target point {at!r}; expected 'start' or 'midpoint'")
    q = system.observable_depth
    m = system.m
    dt_all = np.diff(data.t)
    if np.any(dt_all <= 0):
        raise ValueError("dataset time grid is not increasing")
    N, T = data.u.shape[:2]
    obs = system.observe().map(N * T)
    xk = data.x[:, :-1].reshape(N * T, -1)
    xk1 = data.x[:, 1:].reshape(N * T, -1)
    uk = data.u.reshape(N * T, -1)
    dt = np.tile(dt_all, N)[:, None]
    Ok = np.asarray(obs(xk.T, uk.T)).T
    Ok1 = np.asarray(obs(xk1.T, uk.T)).T
    if method == "rk4":
        if not np.allclose(dt_all, dt_all[0]):
            raise ValueError("targets='rk4' needs a uniform time grid")
        step = rk4_step(system.plant_dynamics(None), float(dt_all[0])).map(N * T)
        pred = np.asarray(step(xk.T, uk.T)).T
        Opred = np.asarray(obs(pred.T, uk.T)).T
    elif method != "euler":
        raise ValueError(f"unknown target method {method!r}; expected 'euler' or 'rk4'")
    out = {}
    for i, deps in structure.blocks.items():
        need = i + 1 if method == "euler" else i
        if need > q:
            raise ValueError(
                f"system {system.name}: residual block {i} cannot be learned from plant data: its targets need "
                f"x_{need}, but the plant exposes only x_1 … x_{q}"
            )
        sl = slice((i - 1) * m, i * m)
        if method == "euler":
            xs, _ = system.symbols()
            fi = ca.Function("fi", [ca.vertcat(*xs[: i + 1])], [system.f_bar[i - 1](xs[: i + 1])])
            fbar = np.asarray(fi.map(N * T)(Ok[:, : (i + 1) * m].T)).T
            target = (Ok1[:, sl] - Ok[:, sl]) / dt - fbar
        else:
            target = (Ok1[:, sl] - Opred[:, sl]) / dt
        Oz = Ok if at == "start" else 0.5 * (Ok + Ok1)
        z = np.concatenate([Oz[:, (j - 1) * m : j * m] for j in deps], axis=1)
        out[i] = (z, target)
    return out


def train_residual(system: PureFeedbackSystem, data: Dataset, structure: ResidualStructure,
                   config: TrainConfig, seed: int, progress: bool | None = None,
                   desc: str = "training") -> tuple[NeuralResidual, TrainReport]:
    """Fit ``Δ̂_Θ`` (Section 5) by Adam on the loss eq. ``loss-fn`` (mean squared error, raw units).

    Deterministic for a given ``seed`` (initialisation, split and batches); the
    network is returned in float64 so its CasADi twin agrees to rounding.
    """
    t0 = time.perf_counter()
    if progress is None:
        progress = sys.stderr.isatty()
    dtype = torch.float32 if config.dtype == "float32" else torch.float64
    targets = residual_targets(system, data, structure, config.targets, config.targets_at)
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    periodic = periodic_inputs(system, structure) if config.periodic_features else None
    res = NeuralResidual(structure, system.m, config.hidden, config.activation, periodic)
    res.module.to(dtype)
    M = next(iter(targets.values()))[0].shape[0]
    perm = torch.randperm(M, generator=gen)
    n_val = int(round(config.val_fraction * M))
    val_idx, tr_idx = perm[:n_val], perm[n_val:]
    tensors = {}
    for i, (z, y) in targets.items():
        zt = torch.as_tensor(z, dtype=dtype)
        yt = torch.as_tensor(y, dtype=dtype)
        if config.normalise:  # statistics of the block's features φ(z) and of its targets
            ztr, ytr = res.module[str(i)].features(zt[tr_idx]), yt[tr_idx]
            res.module[str(i)].set_normalisation(ztr.mean(0), ztr.std(0).clamp_min(1e-8),
                                                 ytr.mean(0), ytr.std(0).clamp_min(1e-8))
        tensors[i] = (zt, yt)
    opt = torch.optim.Adam(res.module.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    n_tr = tr_idx.numel()
    n_batches = (n_tr + config.batch_size - 1) // config.batch_size
    train_hist, val_hist = [], []
    bar = tqdm(total=config.epochs * n_batches, desc=desc, unit="batch", disable=not progress, leave=False,
               mininterval=0.5)
    res.module.train()
    for _epoch in range(config.epochs):
        order = tr_idx[torch.randperm(n_tr, generator=gen)]
        running = 0.0
        for b in range(n_batches):
            idx = order[b * config.batch_size : (b + 1) * config.batch_size]
            opt.zero_grad(set_to_none=True)
            loss = 0.0
            for i, (zt, yt) in tensors.items():
                scale = res.module[str(i)].out_std if config.loss == "normalised" else 1.0
                loss = loss + torch.mean(((res.torch_block(i, zt[idx]) - yt[idx]) / scale) ** 2)
            loss.backward()
            opt.step()
            running += float(loss.detach()) * idx.numel()
            bar.update(1)
        train_hist.append(running / n_tr)
        with torch.no_grad():  # validation loss in raw units (eq. loss-fn, mean over samples)
            vl = sum(float(torch.mean((res.torch_block(i, zt[val_idx]) - yt[val_idx]) ** 2))
                     for i, (zt, yt) in tensors.items()) if n_val else float("nan")
        val_hist.append(vl)
        bar.set_postfix(train=f"{train_hist[-1]:.3g}", val=f"{vl:.3g}")
        if not np.isfinite(train_hist[-1]):
            bar.close()
            raise FloatingPointError(f"training diverged at epoch {_epoch + 1} (loss {train_hist[-1]}); "
                                     f"lower the learning rate (now {config.lr})")
    bar.close()
    res.module.eval()
    res.module.double()
    report = TrainReport(seed=seed, n_train=n_tr, n_val=n_val, epochs=config.epochs, train_loss=train_hist,
                         val_loss=val_hist, wall_time_s=time.perf_counter() - t0, targets=config.targets)
    return res, report


# --------------------------------------------------------------------------- checkpoints
def save_checkpoint(path: str | Path, residual: NeuralResidual, *, system: str, config: dict,
                    report: TrainReport | None = None) -> Path:
    """Write a checkpoint atomically: weights, residual structure, normalisation (in the weights), config, report."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "system": system,
        "structure": residual.structure.model_dump(),
        "m": residual.m,
        "hidden": residual.hidden,
        "activation": residual.activation,
        "state_dict": residual.state_dict(),
        "config": config,
        "report": report.model_dump() if report is not None else None,
    }
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".pt.tmp")
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def load_checkpoint(path: str | Path) -> tuple[NeuralResidual, dict]:
    """Reload a checkpoint into a :class:`NeuralResidual` (torch module and CasADi twin), with its metadata."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    payload = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a flatres checkpoint of format {CHECKPOINT_FORMAT}")
    structure = ResidualStructure.model_validate(payload["structure"])
    res = NeuralResidual(structure, payload["m"], payload["hidden"], payload["activation"])
    res.module.double()
    res.load_state_dict(payload["state_dict"])
    res.module.eval()
    meta = {k: payload[k] for k in ("system", "config", "report")}
    return res, meta
