"""What you would do without flatness: a structure-agnostic learned residual ``Δ(x_p, u_p)``.

The lower-triangular restriction (Definition 1) is what keeps ``f̄ + Δ̂`` flat (Theorem 2).  The baseline
drops it: each learned block reads *every* plant state and input (the coordinates the plant view exposes,
angles through ``(cos, sin)``), is trained on the same data with the same budget (the shared trainer
:func:`flatres.train.fit_residual`), and can only be used where no flat map is needed — simulation and the
NMPC.  The composer refuses it (:class:`flatres.flatmap.NotFlatError`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np
import torch

from .config import TrainConfig
from .residual import BlockMLP, LowerTriangularResidual, ResidualStructure
from .system import PureFeedbackSystem

Expr = Any


def plant_coordinates(system: PureFeedbackSystem) -> tuple[list[int], list[str]]:
    """Indices into the stacked ``[x; u]`` of the plant's state and input coordinates (all of ``[x; u]`` without a
    plant view), with their names: what a structure-agnostic model may read."""
    n = system.n
    if system.plant is None:
        return list(range(n + system.m)), system.coordinate_names
    pv = system.plant
    idx = list(pv.state_index) + [j if kind == "x" else n + j for kind, j in pv.input_source]
    return idx, list(pv.state_names) + list(pv.input_names)


class AgnosticResidual(LowerTriangularResidual):
    """A learned residual whose blocks ``Δ̂_i(x_p, u_p)`` read every plant coordinate (not Definition 1)."""

    lower_triangular = False

    def __init__(self, system: PureFeedbackSystem, blocks: Sequence[int], hidden: Sequence[int] = (32,),
                 activation: str = "gelu", periodic_features: bool = True):
        self.m = system.m
        self.blocks = sorted(int(i) for i in blocks)
        if not self.blocks or any(not 1 <= i <= system.r for i in self.blocks):
            raise ValueError(f"agnostic residual: blocks must be in 1 … r = {system.r}, got {list(blocks)}")
        self.inputs, self.input_names = plant_coordinates(system)
        # a stand-in structure (the blocks and r) for code that reads residual.structure; not Definition 1
        self.structure = ResidualStructure(r=system.r, blocks={i: tuple(range(1, system.r + 2)) for i in self.blocks},
                                           lower_triangular=False)
        self.inputs_description = ("each learned block reads every plant state and input: "
                                   + ", ".join(self.input_names))
        self.hidden, self.activation = list(hidden), activation
        per = {a: float(system.periodic[n]) for a, n in enumerate(self.input_names)
               if periodic_features and n in system.periodic}
        self.periodic = {i: dict(per) for i in self.blocks} if per else {}
        self.name = "agnostic"
        self.module = torch.nn.ModuleDict({str(i): BlockMLP(len(self.inputs), system.m, hidden, activation, per)
                                           for i in self.blocks})

    def block(self, i: int, xs: Sequence[Expr]) -> Expr | None:
        """``Δ̂_i`` on the sub-states and the input ``xs = [x_1, …, x_r, u]`` (it reads the plant coordinates)."""
        if i not in self.blocks:
            return None
        if len(xs) < self.structure.r + 1:
            raise ValueError(f"agnostic residual block {i} reads the input u: give [x_1, …, x_r, u]")
        xu = ca.vertcat(*xs)
        return self._expr(i, ca.vertcat(*[xu[j] for j in self.inputs]))

    def _expr(self, i: int, z: Expr, params: Expr | None = None) -> Expr:
        return self.module[str(i)].casadi(z, params)

    def parameter_vector(self) -> np.ndarray:
        """All learned numbers of every block, in block order, as float64."""
        return np.concatenate([self.module[str(i)].parameter_vector() for i in self.blocks])

    def parametric(self, theta: Expr) -> LowerTriangularResidual:
        """The same residual with its weights read from ``theta`` (one compiled NMPC for every seed)."""
        return _ParametricAgnostic(self, theta)

    def torch_block(self, i: int, z: torch.Tensor) -> torch.Tensor:
        """``Δ̂_i`` in PyTorch on stacked plant coordinates ``z``."""
        return self.module[str(i)](z)

    def state_dict(self) -> dict:
        """The torch state of all blocks."""
        return self.module.state_dict()

    def load_state_dict(self, sd: dict) -> None:
        """Load weights saved by :meth:`state_dict`."""
        self.module.load_state_dict(sd)


class _ParametricAgnostic(AgnosticResidual):
    def __init__(self, base: AgnosticResidual, theta: Expr):  # noqa: D107 - a view of ``base``
        self.__dict__.update(base.__dict__)
        self.base, self.theta = base, theta
        self._offsets, k = {}, 0
        for i in base.blocks:
            n = base.module[str(i)].parameter_vector().size
            self._offsets[i] = (k, n)
            k += n
        if theta.numel() != k:
            raise ValueError(f"parameter vector has {theta.numel()} entries, the residual has {k}")

    def _expr(self, i: int, z: Expr, params: Expr | None = None) -> Expr:
        k, n = self._offsets[i]
        return self.base.module[str(i)].casadi(z, self.theta[k : k + n])


def agnostic_targets(system: PureFeedbackSystem, data, blocks: Sequence[int], method: str = "rk4",
                     smoothing=None) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Inputs ``z = (x_p, u_p)`` (the plant state and the held input of each step) and the residual targets of
    Section 5 for each block (the same targets as the lower-triangular model's)."""
    from .train import residual_targets

    structure = ResidualStructure(r=system.r, blocks={i: tuple(range(1, i + 1)) for i in blocks})
    lt = residual_targets(system, data, structure, method, smoothing)
    xk, uk, _, _ = data.transitions()  # the same transitions, in the same order, as plant state and input
    zp = np.concatenate([xk, uk], axis=1)
    out = {}
    for i, (_z, y) in lt.items():
        if zp.shape[0] != y.shape[0]:
            raise RuntimeError("agnostic targets: sample counts disagree")
        out[i] = (zp, y)
    return out


def train_agnostic(system: PureFeedbackSystem, data, blocks: Sequence[int], config: TrainConfig, seed: int,
                   progress=False):
    """The structure-agnostic baseline trained with the same data, targets, network size and budget as the
    lower-triangular model (:func:`flatres.train.fit_residual`), augmented by the system's symmetries as that one
    (``config.augment``, :func:`flatres.symmetry.augment`)."""
    from .symmetry import augment
    from .train import fit_residual

    data = augment(data, system.symmetries, config.augment, seed, f"system {system.name}")
    targets = agnostic_targets(system, data, blocks, config.targets, config.smoothing)
    torch.manual_seed(seed)
    res = AgnosticResidual(system, blocks, config.hidden, config.activation, config.periodic_features)
    return fit_residual(res, targets, config, seed, progress, "agnostic")
