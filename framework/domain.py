"""Where a learned residual was trained, and where an evaluation leaves that region (out of distribution).

A learned block ``Δ̂_i(z)`` (Section 5) is only as good as its data: evaluated at inputs ``z`` far from
the training set it extrapolates, and the flat map of Theorem 3 inherits the error.  The trainer records,
for each block, the range of every input feature over the training samples and a subsample of the
normalised features (:class:`TrainingDomain`).  Along a reference, :func:`out_of_domain` evaluates the
block inputs of the states ``Φ̂(jet_ref(t))`` and flags a time where an input leaves its training range
(widened by a margin) or where the nearest training sample (normalised features) is farther than a
threshold derived from the training set's own nearest-neighbour distances.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel

#: widening of the per-feature training range, as a fraction of the range
RANGE_MARGIN = 0.05
#: a point is far from the data when its nearest sample is farther than this many times the data's own
#: 99th-percentile nearest-neighbour distance
NN_FACTOR = 3.0
#: training samples kept per block
SAMPLE = 1500


class BlockDomain(BaseModel):
    """One block's training inputs: per-feature ``low``/``high`` (features ``φ(z)``), the normalisation, a
    subsample of normalised features and its 99th-percentile nearest-neighbour distance."""

    low: list[float]
    high: list[float]
    mean: list[float]
    std: list[float]
    sample: list[list[float]]
    nn_p99: float


class TrainingDomain(BaseModel):
    """The training domain of every learned block, keyed by block index (as a string, for JSON)."""

    blocks: dict[str, BlockDomain]


def _nn(a: np.ndarray, b: np.ndarray, exclude_self: bool = False) -> np.ndarray:
    """Distance from every row of ``a`` to its nearest row of ``b`` (chunks of 512 rows)."""
    out = np.empty(a.shape[0])
    for k in range(0, a.shape[0], 512):
        d = np.sqrt(((a[k : k + 512, None, :] - b[None, :, :]) ** 2).sum(-1))
        if exclude_self:
            idx = np.arange(k, min(k + 512, a.shape[0]))
            d[np.arange(idx.size), idx] = np.inf
        out[k : k + 512] = d.min(1)
    return out


def training_domain(residual, inputs: dict[int, np.ndarray], seed: int = 0) -> TrainingDomain:
    """Record the training domain of ``residual`` (a :class:`~flatres.residual.NeuralResidual`) from each block's
    training inputs ``z`` (raw, before the features)."""
    import torch

    rng = np.random.default_rng(seed)
    blocks = {}
    for i, z in inputs.items():
        blk = residual.module[str(i)]
        with torch.no_grad():
            f = blk.features(torch.as_tensor(np.asarray(z), dtype=torch.float64)).numpy()
        mean, std = f.mean(0), np.maximum(f.std(0), 1e-12)
        pick = rng.choice(f.shape[0], size=min(SAMPLE, f.shape[0]), replace=False)
        s = (f[pick] - mean) / std
        nn = _nn(s, s, exclude_self=True) if s.shape[0] > 1 else np.zeros(1)
        blocks[str(i)] = BlockDomain(low=f.min(0).tolist(), high=f.max(0).tolist(), mean=mean.tolist(),
                                     std=std.tolist(), sample=s.tolist(), nn_p99=float(np.percentile(nn, 99)))
    return TrainingDomain(blocks=blocks)


class DomainReport(BaseModel):
    """Where an evaluation leaves the training domain: the fraction of the samples outside, the first time, and
    which block and feature first left (``None`` when it stays inside)."""

    fraction: float
    first_t: float | None
    where: str | None


def out_of_domain(residual, system, x: np.ndarray, t: np.ndarray) -> DomainReport | None:
    """:class:`DomainReport` of the pure-feedback states ``x`` (rows at times ``t``) for the learned blocks of
    ``residual``; ``None`` when the residual carries no training domain (a nominal or analytic model)."""
    import torch

    dom: TrainingDomain | None = getattr(residual, "domain", None)
    if dom is None:
        return None
    m = system.m
    names = system.state_names
    outside = np.zeros(x.shape[0], bool)
    first_what: dict[int, str] = {}
    for key, bd in dom.blocks.items():
        i = int(key)
        deps = residual.structure.blocks[i]
        z = np.concatenate([x[:, (j - 1) * m : j * m] for j in deps], axis=1)
        blk = residual.module[key]
        with torch.no_grad():
            f = blk.features(torch.as_tensor(z, dtype=torch.float64)).numpy()
        low, high = np.asarray(bd.low), np.asarray(bd.high)
        pad = RANGE_MARGIN * np.maximum(high - low, 1e-9)
        beyond = (f < low - pad) | (f > high + pad)
        s = (f - np.asarray(bd.mean)) / np.asarray(bd.std)
        far = _nn(s, np.asarray(bd.sample)) > NN_FACTOR * max(bd.nn_p99, 1e-12)
        out = beyond.any(1) | far
        feat = _feature_names(blk, [names[(j - 1) * m + c] for j in deps for c in range(m)])
        for k in np.flatnonzero(out)[:1]:
            cols = np.flatnonzero(beyond[k])
            first_what[k] = (f"block {i}: {feat[cols[0]]} = {f[k, cols[0]]:.4g} outside the training range "
                             f"[{low[cols[0]]:.4g}, {high[cols[0]]:.4g}]" if cols.size else
                             f"block {i}: no training sample within {NN_FACTOR:g}× the data's own "
                             "nearest-neighbour spacing, in normalised features")
        outside |= out
    if not outside.any():
        return DomainReport(fraction=0.0, first_t=None, where=None)
    k = int(np.flatnonzero(outside)[0])
    return DomainReport(fraction=float(outside.mean()), first_t=float(t[k]),
                        where=first_what.get(k, min(first_what.items())[1] if first_what else None))


def _feature_names(blk, inputs: list[str]) -> list[str]:
    out = []
    for j, n in enumerate(inputs):
        if j in blk.periodic:
            out += [f"cos {n}", f"sin {n}"]
        else:
            out.append(n)
    return out


def along_reference(residual, flat_map, reference, dt: float) -> DomainReport | None:
    """:func:`out_of_domain` of the states ``Φ̂(jet_ref(t))`` on the grid ``t = 0, dt, …, T``."""
    if getattr(residual, "domain", None) is None:
        return None
    K = int(round(reference.duration / dt))
    t = dt * np.arange(K + 1)
    x, _ = flat_map.along(reference, t)
    return out_of_domain(residual, flat_map.system, x, t)


def aggregate(reports) -> dict:
    """The out-of-domain fields of a result row over seeds: the largest fraction, the earliest first time and
    what left there (``None`` when no seed's model carries a training domain)."""
    reps = [r for r in reports if r is not None]
    if not reps:
        return {"ood_fraction": None, "ood_first_t": None, "ood_where": None}
    firsts = [r for r in reps if r.first_t is not None]
    first = min(firsts, key=lambda r: r.first_t) if firsts else None
    return {"ood_fraction": max(r.fraction for r in reps), "ood_first_t": first.first_t if first else None,
            "ood_where": first.where if first else None}
