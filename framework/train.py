"""The shared trainer (the paper's Section 5, loss eq. ``loss-fn``); checkpoints are in :mod:`flatres.checkpoints`.

Residual targets come from one-step finite differences of plant data,
``Δ(τ_k) = (x_{k+1} − x_k)/(t_{k+1} − t_k) − f̄(x_k, u_k)`` (``targets="euler"``, the
paper's formula) or ``(x_{k+1} − RK4_f̄(x_k, u_k))/dt_k`` (``targets="rk4"``, the
published implementation's), each with the transition's own step ``dt_k``, optionally after
smoothing noisy recorded data (:func:`residual_targets`).  Each learned block ``Δ̂_i`` is a
:class:`~flatres.residual.BlockMLP` fitted with Adam on the squared error.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np
import torch
from pydantic import BaseModel

from .config import SmoothingConfig, TrainConfig, check_seed
from .data import Dataset, local_polynomial, smoothing_spline
from .errors import UsageError
from .integration import model_substeps
from .progress import Progress
from .residual import NeuralResidual, ResidualStructure, periodic_inputs
from .simulate import rk4_step, rk4_step_dt
from .system import PureFeedbackSystem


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
    #: ``None`` per epoch when there is no validation (``TrainConfig.val_fraction = 0``)
    val_loss: list[float | None]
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


def split_sizes(config: TrainConfig, n_transitions: int) -> tuple[int, int]:
    """The numbers of training and validation transitions of ``n_transitions`` (``config.val_fraction`` of them,
    rounded, are held out)."""
    n_val = int(round(config.val_fraction * n_transitions))
    return n_transitions - n_val, n_val


def min_transitions(config: TrainConfig) -> int:
    """The fewest transitions ``τ_k`` the trainer takes (Section 5): two training transitions, so that the
    normalisation's standard deviation exists (``config.normalise``; one otherwise), and, with a positive
    ``val_fraction``, at least one validation transition."""
    need_train = 2 if config.normalise else 1
    n = need_train
    while True:
        n_tr, n_val = split_sizes(config, n)
        if n_tr >= need_train and (config.val_fraction == 0 or n_val >= 1):
            return n
        n += 1


def require_transitions(config: TrainConfig, n_transitions: int, what: str) -> None:
    """Refuse (:class:`~flatres.errors.UsageError`) ``what`` when its ``n_transitions`` are fewer than
    :func:`min_transitions`, naming the count needed."""
    need = min_transitions(config)
    if n_transitions < need:
        n_tr, n_val = split_sizes(config, n_transitions)
        why = ("two to train on (the normalisation's standard deviation)" if config.normalise else "one to train on")
        why += " and one to validate on" if config.val_fraction > 0 else ""
        raise UsageError(f"{what}: {n_transitions} transition{'s' if n_transitions != 1 else ''} ({n_tr} for "
                         f"training, {n_val} for validation at train.val_fraction = {config.val_fraction:g}); "
                         f"training needs at least {need}: {why}")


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
            S = model_substeps(f, float(dt_flat[0]), xk, uk)  # a mode much faster than 1/dt: sub-steps
            pred = np.asarray(rk4_step(f, float(dt_flat[0]), S).map(M)(xk.T, uk.T)).T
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
        _check_targets(system, trajs, ends, i, target)
        Oz = Ok if at == "start" else 0.5 * (Ok + Ok1)
        z = np.concatenate([Oz[:, (j - 1) * m : j * m] for j in deps], axis=1)
        out[i] = (z, target)
    return out


def _check_targets(system: PureFeedbackSystem, trajs, ends: np.ndarray, i: int, target: np.ndarray) -> None:
    """Refuse a residual target of block ``i`` that is not finite or whose square overflows float64, naming the
    trajectory's file, row and the sub-state (a recorded step too short for its values, values too large)."""
    from .data import MAX_MAGNITUDE

    bad = ~np.isfinite(target) | (np.abs(np.nan_to_num(target, nan=0.0)) >= MAX_MAGNITUDE)
    if not bad.any():
        return
    k, c = (int(v) for v in np.argwhere(bad)[0])
    n = int(np.searchsorted(ends, k, side="right"))
    tr = trajs[n]
    local = k - (int(ends[n - 1]) if n else 0)
    name = system.substate_names[i - 1][c] if system.substate_names else f"x_{i}[{c}]"
    raise UsageError(f"{tr.where(local, name)}: the residual target of block {i} ({name}) at this step is "
                     f"{float(target[k, c])!r}; targets must be finite with squares that fit float64 (the step "
                     f"dt = {float(tr.dt[local]):.3g} s is too short for the values, or the values too large)")


def residual_skeleton(system: PureFeedbackSystem, structure: ResidualStructure, config: TrainConfig) -> NeuralResidual:
    """The untrained ``Δ̂_Θ`` (Section 5) of this system, structure and training configuration: the
    architecture :func:`train_residual` builds, to compare a checkpoint with before reusing it; the system's
    angles enter through (cos, sin) features when ``config.periodic_features``."""
    periodic = periodic_inputs(system, structure) if config.periodic_features else None
    return NeuralResidual(structure, system.m, config.hidden, config.activation, periodic)


def train_residual(system: PureFeedbackSystem, data: Dataset, structure: ResidualStructure,
                   config: TrainConfig, seed: int, progress: bool | None = None,
                   desc: str = "training") -> tuple[NeuralResidual, TrainReport]:
    """Fit ``Δ̂_Θ`` (Section 5) by Adam on the loss eq. ``loss-fn`` (mean squared error, raw units).

    Deterministic for a given ``seed`` (initialisation, split, batches and the images of
    ``config.augment``: :func:`flatres.symmetry.augment` under the system's symmetries); the
    network is returned in float64 so its CasADi twin agrees to rounding.
    """
    from .symmetry import augment

    t0 = time.perf_counter()
    seed = check_seed(seed)
    require_transitions(config, data.n_transitions, "the training data")
    data = augment(data, system.symmetries, config.augment, seed, f"system {system.name}")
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
    require_transitions(config, M, "the training data")
    perm = torch.randperm(M, generator=gen)
    _, n_val = split_sizes(config, M)
    val_idx, tr_idx = perm[:n_val], perm[n_val:]
    tensors = {}
    limit = float(np.sqrt(np.finfo(np.float32 if config.dtype == "float32" else np.float64).max))
    for i, (z, y) in targets.items():
        for what, a in (("inputs", z), ("targets", y)):
            big = float(np.max(np.abs(a))) if a.size else 0.0
            if not big < limit:
                how = "; set train.dtype = float64" if config.dtype == "float32" else ""
                raise UsageError(f"block {i}: its {what} reach {big:.3g} in magnitude, whose square overflows "
                                 f"{config.dtype} (the training loss, the normalisation){how}")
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
                     for i, (zt, yt) in tensors.items()) if n_val else None  # val_fraction = 0: no validation
        val_hist.append(vl)
        bar.set_postfix(train=f"{train_hist[-1]:.3g}", val="none" if vl is None else f"{vl:.3g}")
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
