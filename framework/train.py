"""The shared trainer (the paper's Section 5, loss eq. ``loss-fn``) and checkpoints.

Residual targets come from one-step finite differences of plant data,
``Δ(τ_k) = (x_{k+1} − x_k)/(t_{k+1} − t_k) − f̄(x_k, u_k)`` (``targets="euler"``, the
paper's formula) or ``(x_{k+1} − RK4_f̄(x_k, u_k))/dt_k`` (``targets="rk4"``, the
published implementation's), each with the transition's own step ``dt_k``, optionally after
smoothing noisy recorded data (:func:`residual_targets`).  Each learned block ``Δ̂_i`` is a
:class:`~flatres.residual.BlockMLP` fitted with Adam on the squared error.
"""

from __future__ import annotations

import json
import math
import pickle
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import torch
from pydantic import BaseModel

from . import __version__
from .config import SmoothingConfig, TrainConfig
from .data import Dataset, local_polynomial, smoothing_spline
from .errors import CheckpointError, UsageError
from .files import atomic_file
from .progress import Progress
from .residual import NeuralResidual, ResidualStructure, periodic_inputs
from .simulate import rk4_step, rk4_step_dt
from .system import PureFeedbackSystem

CHECKPOINT_FORMAT = 2


class TrainReport(BaseModel):
    """What a training run did: sizes, losses per epoch, wall time.

    ``train_loss`` and ``val_loss`` are the loss of eq. ``loss-fn`` in the same raw units (mean squared
    residual error, summed over blocks) on the training and validation samples; ``objective`` is what
    Adam minimised (per-output normalised unless ``TrainConfig.loss = "raw"``).
    """

    seed: int
    n_train: int
    n_val: int
    epochs: int
    train_loss: list[float]
    val_loss: list[float]
    objective: list[float] = []
    wall_time_s: float
    targets: str
    smoothing: str = "none"


def min_samples(config: TrainConfig | None = None, smoothing: SmoothingConfig | None = None) -> int:
    """The fewest samples a trajectory needs for the residual targets of ``config`` (or of ``smoothing``):
    2 for the finite differences of Section 5 (one transition, Euler or RK4), ``window`` for
    Savitzky–Golay smoothing, 5 for a smoothing spline."""
    sm = smoothing if smoothing is not None else (config.smoothing if config is not None else SmoothingConfig())
    if sm.method == "savgol":
        return max(2, sm.window)
    if sm.method == "spline":
        return 5
    return 2


def _smooth(t: np.ndarray, g: np.ndarray, sm: SmoothingConfig) -> np.ndarray:
    if sm.method == "savgol":
        return local_polynomial(t, g, sm.window, sm.order)
    return smoothing_spline(t, g, sm.lam)


def residual_targets(system: PureFeedbackSystem, data: Dataset, structure: ResidualStructure,
                     method: str = "euler", smoothing: SmoothingConfig | None = None, at: str = "start"
                     ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Inputs ``z = (x_j)_{j ∈ deps(i)}`` and finite-difference targets of ``Δ_i`` per learned block ``i``.

    For each transition ``τ_k = (x_k, u_k, x_{k+1})`` of a trajectory, with its own step
    ``dt_k = t_{k+1} − t_k`` (trajectories have their own time arrays, steps may differ), the targets
    are the paper's Section 5 one-step finite difference (``method="euler"``):

        Δ_i(τ_k) = (x_{i,k+1} − x_{i,k}) / dt_k − f̄_i(x_{1,k} … x_{i+1,k})

    or the published implementation's (``method="rk4"``), with an RK4 step of the nominal plant of
    that transition's own ``dt_k``:

        Δ_i(τ_k) = (x_{i,k+1} − [RK4_{dt_k} f̄(x_k, u_k)]_i) / dt_k

    Both are differences of one sequence per trajectory, the state minus the integrated nominal
    increments ``n_{i,k}`` (``dt_k f̄_i(x_k)``, or ``[RK4_{dt_k} f̄(x_k, u_k)]_i − x_{i,k}``):

        g_{i,0} = x_{i,0},   g_{i,k+1} = g_{i,k} + (x_{i,k+1} − x_{i,k}) − n_{i,k},
        Δ_i(τ_k) = (g_{i,k+1} − g_{i,k}) / dt_k

    **Smoothing** (``smoothing.method`` ``"savgol"`` or ``"spline"``) smooths ``g_i`` on each
    trajectory's own times before the difference: ``Δ̃_i(τ_k) = (g̃_{i,k+1} − g̃_{i,k}) / dt_k``.  Along
    the plant, ``ġ_i ≈ Δ_i(x_1 … x_i)(t)`` is continuous (Definition 1: ``Δ_i`` reads states only),
    while ``ẋ_i`` itself jumps wherever the held input jumps (``f̄_i`` reads ``x_{i+1}``, for the
    quadrotor the thrust ``F``); so ``g_i`` can be smoothed where ``x_i`` could not.  Measurement
    noise of standard deviation ``σ`` on ``x_i`` enters a plain target as about ``√2 σ / dt``; the
    smoothed difference averages it over the window.  Noise on the states that ``f̄_i`` reads enters
    ``n_{i,k}``, a random walk in ``g_i``, and is averaged the same way.  The network's inputs ``z``
    and the arguments of ``f̄`` stay the measured states.  Without smoothing the targets are
    computed directly by the formulas above.

    ``at="start"`` pairs the target of step ``k`` with the inputs ``z`` at ``x_k`` (the paper's ``Δ(τ_k)``);
    ``at="midpoint"`` with ``(x_k + x_{k+1})/2``: a finite difference over a step is the step's mean of
    ``Δ``, which equals ``Δ`` at the start up to ``(dt/2) dΔ/dt`` and at the midpoint up to ``O(dt²)`` (on a
    stiff residual, friction on a light link, the first is a bias of several percent).

    A block whose targets need sub-states that the plant does not expose is refused; a trajectory
    shorter than :func:`min_samples` or with a step ``dt_k ≤ 0`` is refused, naming its file, row and
    column when it came from one (:class:`~flatres.errors.UsageError`).
    """
    sm = smoothing if smoothing is not None else SmoothingConfig()
    if method not in ("euler", "rk4"):
        raise ValueError(f"unknown target method {method!r}; expected 'euler' or 'rk4'")
    if at not in ("start", "midpoint"):
        raise ValueError(f"unknown target point {at!r}; expected 'start' or 'midpoint'")
    q = system.observable_depth
    m = system.m
    need_rows = min_samples(smoothing=sm)
    trajs = data.trajectories
    for tr in trajs:
        if tr.n_samples < need_rows:
            how = "" if sm.method == "none" else f" with {sm.method} smoothing (window {sm.window})"
            raise UsageError(f"{tr.where(0, 'trajectory')}: trajectory {tr.name!r} has {tr.n_samples} sample(s); "
                             f"the {method} targets{how} need at least {need_rows}")
        d = tr.dt
        bad = np.flatnonzero(~(d > 0))
        if bad.size:
            k = int(bad[0]) + 1
            raise UsageError(f"{tr.where(k, 't')}: t = {float(tr.t[k])!r} does not increase from "
                             f"t = {float(tr.t[k - 1])!r}; t must increase within a trajectory")
    for i in structure.blocks:
        need = i + 1 if method == "euler" else i
        if need > q:
            raise ValueError(
                f"system {system.name}: residual block {i} cannot be learned from plant data: its targets need "
                f"x_{need}, but the plant exposes only x_1 … x_{q}"
            )
    xk, uk, xk1, dt_flat = data.transitions()
    M = xk.shape[0]
    obs = system.observe().map(M)
    dt = dt_flat[:, None]
    Ok = np.asarray(obs(xk.T, uk.T)).T
    Ok1 = np.asarray(obs(xk1.T, uk.T)).T
    if method == "rk4":
        f = system.plant_dynamics(None)
        if np.all(np.abs(dt_flat - dt_flat[0]) <= 1e-9 * dt_flat[0]):  # one step for all: a constant RK4 step
            pred = np.asarray(rk4_step(f, float(dt_flat[0])).map(M)(xk.T, uk.T)).T
        else:
            pred = np.asarray(rk4_step_dt(f).map(M)(xk.T, uk.T, dt_flat[None, :])).T
        Opred = np.asarray(obs(pred.T, uk.T)).T
    ends = np.cumsum([tr.n_samples - 1 for tr in trajs])
    out = {}
    for i, deps in structure.blocks.items():
        sl = slice((i - 1) * m, i * m)
        if method == "euler":
            xs, _ = system.symbols()
            fi = ca.Function("fi", [ca.vertcat(*xs[: i + 1])], [system.f_bar[i - 1](xs[: i + 1])])
            fbar = np.asarray(fi.map(M)(Ok[:, : (i + 1) * m].T)).T
        if sm.method == "none":
            if method == "euler":
                target = (Ok1[:, sl] - Ok[:, sl]) / dt - fbar
            else:
                target = (Ok1[:, sl] - Opred[:, sl]) / dt
        else:
            nominal = dt * fbar if method == "euler" else Opred[:, sl] - Ok[:, sl]
            steps = (Ok1[:, sl] - Ok[:, sl]) - nominal
            target = np.empty_like(steps)
            for tr, b in zip(trajs, ends):
                a = b - (tr.n_samples - 1)
                g = Ok[a, sl] + np.vstack([np.zeros((1, m)), np.cumsum(steps[a:b], axis=0)])
                target[a:b] = np.diff(_smooth(tr.t, g, sm), axis=0) / dt[a:b]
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
    targets = residual_targets(system, data, structure, config.targets, config.smoothing,
                               config.targets_at)
    torch.manual_seed(seed)
    res = residual_skeleton(system, structure, config)
    return fit_residual(res, targets, config, seed, progress, desc, t0)


def fit_residual(res, targets: dict[int, tuple[np.ndarray, np.ndarray]], config: TrainConfig, seed: int,
                 progress: bool | None = None, desc: str = "training",
                 t0: float | None = None) -> tuple[NeuralResidual, TrainReport]:
    """Fit the blocks of ``res`` (a module dict of :class:`~flatres.residual.BlockMLP` s) to per-block inputs and
    targets ``{i: (z, y)}`` by Adam on eq. ``loss-fn`` (Section 5): the shared loop of every learned model."""
    t0 = time.perf_counter() if t0 is None else t0
    dtype = torch.float32 if config.dtype == "float32" else torch.float64
    gen = torch.Generator().manual_seed(seed)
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
    train_hist, val_hist, obj_hist = [], [], []
    bar = Progress(config.epochs, desc, "epoch", Progress.mode_of(progress), leave=False)
    res.module.train()
    for _epoch in range(config.epochs):
        order = tr_idx[torch.randperm(n_tr, generator=gen)]
        running, running_raw = 0.0, 0.0
        for b in range(n_batches):
            idx = order[b * config.batch_size : (b + 1) * config.batch_size]
            opt.zero_grad(set_to_none=True)
            loss = 0.0
            raw = 0.0
            for i, (zt, yt) in tensors.items():
                scale = res.module[str(i)].out_std if config.loss == "normalised" else 1.0
                err = res.torch_block(i, zt[idx]) - yt[idx]
                loss = loss + torch.mean((err / scale) ** 2)
                raw += float(torch.mean(err.detach() ** 2))
            loss.backward()
            opt.step()
            running += float(loss.detach()) * idx.numel()
            running_raw += raw * idx.numel()
        obj_hist.append(running / n_tr)
        train_hist.append(running_raw / n_tr)
        with torch.no_grad():  # validation loss in raw units (eq. loss-fn, mean over samples), as the train loss
            vl = sum(float(torch.mean((res.torch_block(i, zt[val_idx]) - yt[val_idx]) ** 2))
                     for i, (zt, yt) in tensors.items()) if n_val else float("nan")
        val_hist.append(vl)
        bar.set_postfix(train=f"{train_hist[-1]:.3g}", val=f"{vl:.3g}")
        bar.update(1)
        if not np.isfinite(obj_hist[-1]):
            bar.close()
            raise FloatingPointError(f"training diverged at epoch {_epoch + 1} (loss {obj_hist[-1]}); "
                                     f"lower the learning rate (now {config.lr})")
    bar.close()
    res.module.eval()
    res.module.double()
    from .domain import training_domain

    res.domain = training_domain(res, {i: z[tr_idx.numpy()] for i, (z, _) in targets.items()}, seed)
    report = TrainReport(seed=seed, n_train=n_tr, n_val=n_val, epochs=config.epochs, train_loss=train_hist,
                         val_loss=val_hist, objective=obj_hist, wall_time_s=time.perf_counter() - t0,
                         targets=config.targets,
                         smoothing=config.smoothing.method)
    return res, report


# --------------------------------------------------------------------------- checkpoints
#: keys of the JSON metadata of a format-2 checkpoint
CHECKPOINT_META_KEYS = ("system", "structure", "m", "hidden", "activation", "periodic", "layout", "config",
                        "report", "flatres_version")


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """No file at the checkpoint's path (a :class:`CheckpointError` that is also a ``FileNotFoundError``)."""


def _ckpt_error(path: Path, why: str, hint: str = "", cls: type[CheckpointError] = CheckpointError
                ) -> CheckpointError:
    """``checkpoint PATH: WHY[; HINT]``, with ``.path`` and ``.reason`` (``WHY`` alone) set for one-line reports."""
    err = cls(f"checkpoint {path}: {why}" + (f"; {hint}" if hint else ""))
    err.path, err.reason = path, why
    return err


def periodic_layout(residual) -> dict[int, dict[int, float]] | None:
    """The periodic inputs of a learned residual ``Δ̂_Θ``: ``{block i: {input position: period}}``, or ``None``.

    Read from ``residual.periodic`` when the residual has one (inputs fed to the MLP of block ``i`` as
    ``(cos, sin)`` features, so ``Δ̂_i`` is periodic in them); an empty layout is ``None``.
    """
    p = getattr(residual, "periodic", None)
    if not p:
        return None
    return {int(i): {int(k): float(v) for k, v in dict(d).items()} for i, d in dict(p).items()}


def state_layout(residual: NeuralResidual) -> dict[str, list[int]]:
    """Names and shapes of the entries of ``residual.state_dict()``: the weights Θ and the normalisation
    ``μ_in, σ_in, μ_out, σ_out`` of every block (Section 5)."""
    return {k: list(v.shape) for k, v in residual.state_dict().items()}


def residual_architecture(residual: NeuralResidual) -> dict:
    """The architecture of ``Δ̂_Θ`` as plain JSON data: structure (Definition 1), m, hidden sizes, activation,
    periodic inputs and the state layout (:func:`state_layout`)."""
    per = periodic_layout(residual)
    return {
        "structure": residual.structure.model_dump(mode="json"),
        "m": int(residual.m),
        "hidden": [int(h) for h in residual.hidden],
        "activation": str(residual.activation),
        "periodic": None if per is None else {str(i): {str(k): v for k, v in d.items()} for i, d in per.items()},
        "layout": state_layout(residual),
    }


def residual_skeleton(system: PureFeedbackSystem, structure: ResidualStructure, config: TrainConfig) -> NeuralResidual:
    """The untrained ``Δ̂_Θ`` (Section 5) of this system, structure and training configuration: the
    architecture :func:`train_residual` builds, to compare a checkpoint with before reusing it; the system's
    angles enter through (cos, sin) features when ``config.periodic_features``."""
    periodic = periodic_inputs(system, structure) if config.periodic_features else None
    return NeuralResidual(structure, system.m, config.hidden, config.activation, periodic)


def _blocks_text(s: ResidualStructure) -> str:
    return "{" + ", ".join(f"{i}: {list(d)}" for i, d in sorted(s.blocks.items())) + f"}} (r = {s.r})"


def _layout_difference(found: dict, expected: dict) -> str | None:
    for name, shape in expected.items():
        if name not in found:
            return f"entry {name!r} (shape {list(shape)}) is missing"
        if list(found[name]) != list(shape):
            return f"entry {name!r} has shape {list(found[name])}, expected {list(shape)}"
    extra = [k for k in found if k not in expected]
    if extra:
        return f"unexpected entries {extra}"
    return None


def architecture_difference(found: NeuralResidual, expected: NeuralResidual) -> str | None:
    """What differs between two learned residuals' architectures, as a phrase; ``None`` when they match.

    Compared in order: residual structure (Definition 1), m, hidden sizes, activation, periodic inputs,
    normalisation layout (the names and shapes of the state entries).
    """
    if found.structure != expected.structure:
        return (f"residual structure {_blocks_text(found.structure)} in the checkpoint, "
                f"{_blocks_text(expected.structure)} in the configuration")
    if found.m != expected.m:
        return f"m = {found.m} in the checkpoint, {expected.m} in the configuration"
    if list(found.hidden) != list(expected.hidden):
        return f"hidden sizes {list(found.hidden)} in the checkpoint, {list(expected.hidden)} in the configuration"
    if found.activation != expected.activation:
        return f"activation {found.activation!r} in the checkpoint, {expected.activation!r} in the configuration"
    pf, pe = periodic_layout(found), periodic_layout(expected)
    if pf != pe:
        return f"periodic inputs {pf} in the checkpoint, {pe} in the configuration"
    d = _layout_difference(state_layout(found), state_layout(expected))
    if d is not None:
        return f"normalisation layout: {d}"
    return None


def save_checkpoint(path: str | Path, residual: NeuralResidual, *, system: str, config: dict,
                    report: TrainReport | None = None) -> Path:
    """Write a checkpoint of ``Δ̂_Θ`` (Section 5) atomically, mode ``0o666 & ~umask``; returns ``path``.

    Format 2 (``CHECKPOINT_FORMAT``) is plain data, read back with ``torch.load(weights_only=True)``:
    ``{"format": 2, "meta": JSON string, "state_dict": {name: tensor}}``.  The JSON holds the system
    name, the residual structure, m, hidden sizes, activation, periodic inputs, the state layout (names
    and shapes of the state entries), ``config``, ``report`` and the flatres version.
    """
    path = Path(path)
    dom = getattr(residual, "domain", None)
    meta = {"system": str(system), **residual_architecture(residual), "config": config,
            "domain": dom.model_dump(mode="json") if dom is not None else None,
            "report": report.model_dump(mode="json") if report is not None else None,
            "flatres_version": __version__}
    try:
        meta_json = json.dumps(meta)
    except (TypeError, ValueError) as e:
        raise ValueError(f"checkpoint {path}: config and report must be plain JSON data ({e})") from None
    state = {k: v.detach().cpu().clone().contiguous() for k, v in residual.state_dict().items()}
    payload = {"format": CHECKPOINT_FORMAT, "meta": meta_json, "state_dict": state}
    with atomic_file(path) as fh:
        torch.save(payload, fh)
    return path


def _first_sentence(e: BaseException, limit: int = 160) -> str:
    text = (str(e).strip().splitlines() or [""])[0].split(". ")[0]
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _torch_load_plain(path: Path):
    """``torch.load(weights_only=True)``: only tensors and plain containers, never code; errors explained."""
    try:
        size = path.stat().st_size
    except OSError as e:
        raise _ckpt_error(path, f"cannot be read: {e.strerror or e}") from None
    if size == 0:
        raise _ckpt_error(path, "the file is empty")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        text = str(e)
        detail = next((ln.strip().rstrip(".") for ln in text.splitlines()
                       if "GLOBAL" in ln or "global" in ln or "Unsupported operand" in ln), "")
        why = ("not a plain-data checkpoint: loading it would need to run code, or it is not a torch file"
               + (f" ({detail})" if detail else ""))
        raise _ckpt_error(path, why, "flatres reads only plain-data checkpoints and never unpickles code") from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError, IndexError, TypeError, AttributeError,
            ImportError, MemoryError, OverflowError, UnicodeDecodeError) as e:
        first = _first_sentence(e)
        why = f"truncated or not a torch file ({type(e).__name__}{': ' + first if first else ''})"
        raise _ckpt_error(path, why) from None


def _check_meta(path: Path, meta) -> dict:
    if not isinstance(meta, dict):
        raise _ckpt_error(path, "its metadata is not a JSON object")
    missing = [k for k in CHECKPOINT_META_KEYS if k not in meta]
    if missing:
        raise _ckpt_error(path, f"its metadata lacks the keys {missing}")
    types = {"system": str, "m": int, "hidden": list, "activation": str, "layout": dict, "structure": dict}
    for k, t in types.items():
        if not isinstance(meta[k], t) or isinstance(meta[k], bool):
            raise _ckpt_error(path, f"metadata {k!r} is {meta[k]!r}, expected a {t.__name__}")
    if not all(isinstance(h, int) and not isinstance(h, bool) for h in meta["hidden"]):
        raise _ckpt_error(path, f"metadata 'hidden' is {meta['hidden']!r}, expected a list of layer widths")
    for k in ("config", "report"):
        if meta[k] is not None and not isinstance(meta[k], dict):
            raise _ckpt_error(path, f"metadata {k!r} is not a JSON object")
    return meta


def _periodic_from_json(path: Path, p) -> dict[int, dict[int, float]] | None:
    if p is None or p == {}:
        return None
    try:
        out = {int(i): {int(k): float(v) for k, v in d.items()} for i, d in p.items()}
    except (AttributeError, TypeError, ValueError):
        raise _ckpt_error(path, f"metadata 'periodic' is {p!r}, expected {{block: {{input: period}}}}") from None
    if not all(math.isfinite(v) and v > 0 for d in out.values() for v in d.values()):
        raise _ckpt_error(path, f"metadata 'periodic' has a period that is not a positive number: {p!r}")
    return out


def load_checkpoint(path: str | Path) -> tuple[NeuralResidual, dict]:
    """Reload a format-2 checkpoint into a :class:`NeuralResidual` ``Δ̂_Θ`` (torch module and CasADi twin).

    Loading never runs code (``torch.load(weights_only=True)``, JSON metadata).  Returns the residual
    and the metadata (``system``, ``config``, ``report``, ``structure``, ``m``, ``hidden``, ``activation``,
    ``periodic``, ``layout``, ``flatres_version``).  Every failure (missing, empty, truncated or foreign
    file, a pickle that would need code, format 1, missing keys, weights that do not fit the declared
    architecture, non-finite weights) raises :class:`~flatres.errors.CheckpointError` naming the path
    and the reason; ``.reason`` holds the reason alone.
    """
    path = Path(path)
    if not path.exists():
        raise _ckpt_error(path, "no such file", cls=CheckpointNotFoundError)
    if not path.is_file():
        raise _ckpt_error(path, "not a regular file")
    payload = _torch_load_plain(path)
    if not isinstance(payload, dict) or "format" not in payload:
        raise _ckpt_error(path, "not a flatres checkpoint (no 'format' entry)")
    fmt = payload["format"]
    if fmt == 1:
        raise _ckpt_error(path, "format 1, a pickle written by flatres 0.1.0 that can run code when loaded",
                          f"this flatres reads only format {CHECKPOINT_FORMAT}: delete it and retrain")
    if fmt != CHECKPOINT_FORMAT:
        raise _ckpt_error(path, f"not a flatres checkpoint of format {CHECKPOINT_FORMAT} (format {fmt!r})")
    if not isinstance(payload.get("meta"), str) or not isinstance(payload.get("state_dict"), dict):
        raise _ckpt_error(path, "not a flatres checkpoint: it lacks the 'meta' text or the 'state_dict' tensors")
    try:
        meta = json.loads(payload["meta"])
    except ValueError as e:
        raise _ckpt_error(path, f"its metadata is not valid JSON ({e})") from None
    meta = _check_meta(path, meta)
    try:
        structure = ResidualStructure.model_validate(meta["structure"])
    except ValueError as e:
        msg = e.errors()[0]["msg"] if hasattr(e, "errors") else str(e)
        raise _ckpt_error(path, f"its residual structure {meta['structure']!r} is invalid ({msg})") from None
    periodic = _periodic_from_json(path, meta["periodic"])
    kwargs = {} if periodic is None else {"periodic": periodic}
    try:
        res = NeuralResidual(structure, meta["m"], meta["hidden"], meta["activation"], **kwargs)
    except TypeError as e:
        if periodic is not None:
            raise _ckpt_error(path, "it declares periodic inputs, which this flatres's NeuralResidual does not "
                                    "support") from None
        raise _ckpt_error(path, f"its architecture cannot be built ({e})") from None
    except ValueError as e:
        raise _ckpt_error(path, f"its architecture cannot be built ({e})") from None
    state = payload["state_dict"]
    bad = [k for k, v in state.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise _ckpt_error(path, f"its state_dict has entries that are not named tensors: {bad[:3]}")
    arch = (f"structure {_blocks_text(structure)}, m = {meta['m']}, hidden {meta['hidden']}, "
            f"activation {meta['activation']!r}" + (f", periodic {periodic}" if periodic else ""))
    stored = {k: list(v.shape) for k, v in state.items()}
    for found, expected, what in ((stored, meta["layout"], "its declared layout"),
                                  (stored, state_layout(res), f"the declared architecture ({arch})")):
        d = _layout_difference(found, expected)
        if d is not None:
            raise _ckpt_error(path, f"its state_dict does not fit {what}: {d}")
    nonfloat = [k for k, v in state.items() if not v.is_floating_point()]
    if nonfloat:
        raise _ckpt_error(path, f"its state_dict entries {nonfloat[:3]} are not floating-point tensors")
    nonfinite = [k for k, v in state.items() if not bool(torch.isfinite(v).all())]
    if nonfinite:
        raise _ckpt_error(path, f"its state_dict entries {nonfinite[:3]} hold NaN or infinite values")
    res.module.double()
    try:
        res.load_state_dict({k: v.double() for k, v in state.items()})
    except (RuntimeError, ValueError, KeyError) as e:
        raise _ckpt_error(path, f"its state_dict does not fit the declared architecture ({_first_sentence(e)})"
                          ) from None
    res.module.eval()
    if meta.get("domain") is not None:
        from .domain import TrainingDomain

        try:
            res.domain = TrainingDomain.model_validate(meta["domain"])
        except ValueError as e:
            raise _ckpt_error(path, f"its training domain is malformed ({_first_sentence(e)})") from None
    return res, meta
