"""Lower-triangular residual dynamics (the paper's Definition 1, eq. ``perturbed-PFF``).

``Δ(x) = [Δ_1(x_1); Δ_2(x_1, x_2); …; Δ_r(x_1 … x_r)]``.  A
:class:`ResidualStructure` records which blocks are present and on which
sub-states each depends; it refuses, at construction, a block ``i`` that would
depend on ``x_{i+1}`` or later, because such a residual breaks the pure-feedback
form and with it flatness (Theorem 2 needs ``D_{x_{i+1}} Δ_i = 0``).

Two kinds of residual share the interface :meth:`LowerTriangularResidual.block`:

* :class:`AnalyticResidual`: CasADi-traceable callables (a plugin's true residual);
* :class:`NeuralResidual`: one PyTorch MLP per block with smooth activations
  (Section 5), and its exact CasADi twin built from the same weights.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import casadi as ca
import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, field_validator, model_validator

Expr = Any


class ResidualStructure(BaseModel):
    """Which residual blocks ``Δ_i`` exist and which sub-states ``x_j`` (``j ≤ i``) each reads (Definition 1).

    ``blocks`` maps a 1-based block index ``i`` to the 1-based sub-state indices it depends on.
    ``lower_triangular=False`` describes a residual that is *not* lower-triangular (block ``i`` may read
    ``x_{i+1} … x_r`` and ``u = x_{r+1}``): a real disturbance such as the quadrotor's body-frame rotor drag,
    which depends on the attitude.  Such a residual can be simulated (the true plant) and used in an NMPC,
    but the augmented model need not be flat: the composer refuses it.
    """

    model_config = ConfigDict(frozen=True)

    r: int
    blocks: dict[int, tuple[int, ...]]
    lower_triangular: bool = True

    @field_validator("r")
    @classmethod
    def _positive(cls, v: int) -> int:
        if v < 1:
            raise ValueError(f"r must be at least 1, got {v}")
        return v

    @model_validator(mode="after")
    def _lower_triangular(self) -> "ResidualStructure":
        if not self.blocks:
            raise ValueError("a residual structure needs at least one block")
        for i, deps in self.blocks.items():
            if not 1 <= i <= self.r:
                raise ValueError(f"residual block {i} does not exist: blocks are numbered 1 … r = {self.r}")
            if not deps:
                raise ValueError(f"residual block {i} depends on no sub-state; give at least one of x_1 … x_{i}")
            if len(set(deps)) != len(deps):
                raise ValueError(f"residual block {i} lists a sub-state twice: {deps}")
            for j in deps:
                if j < 1:
                    raise ValueError(f"residual block {i} depends on x_{j}: sub-states are numbered from 1")
                if not self.lower_triangular:
                    if j > self.r + 1:
                        raise ValueError(f"residual block {i} depends on x_{j}: there are x_1 … x_{self.r} and "
                                         f"u = x_{self.r + 1}")
                    continue
                if j > i:
                    raise ValueError(
                        f"residual block {i} cannot depend on x_{j}: Definition 1 (lower-triangular residual) "
                        f"allows Δ_{i} to depend on x_1 … x_{i} only; a dependence on x_{j} would make "
                        f"D_x{i + 1}(f̄_{i} + Δ_{i}) differ from D_x{i + 1} f̄_{i} and can destroy flatness"
                    )
        return self

    @property
    def learned_blocks(self) -> list[int]:
        """The indices i of the blocks Δ_i present, ascending."""
        return sorted(self.blocks)


class LowerTriangularResidual:
    """Base of all residuals: ``block(i, xs)`` returns ``Δ_i(x_1 … x_i)`` or ``None`` (Definition 1)."""

    structure: ResidualStructure
    m: int

    def block(self, i: int, xs: Sequence[Expr]) -> Expr | None:
        """``Δ_i`` evaluated on the sub-states ``xs = [x_1, x_2, …]`` (only ``x_j`` in the structure are read)."""
        deps = self.structure.blocks.get(i)
        if deps is None:
            return None
        if len(xs) < max(deps):
            raise ValueError(f"residual block {i} needs x_{max(deps)}, only {len(xs)} sub-states given")
        return self._block_expr(i, [xs[j - 1] for j in deps])

    def _block_expr(self, i: int, deps: list[Expr]) -> Expr:  # pragma: no cover - abstract
        raise NotImplementedError

    def function(self, r: int, symbolic=ca.SX) -> ca.Function:
        """The stacked residual ``Δ(x)`` (eq. ``perturbed-PFF``) as a CasADi Function of ``x ∈ R^{rm}``."""
        x = symbolic.sym("x", r * self.m)
        xs = [x[i * self.m : (i + 1) * self.m] for i in range(r)]
        blocks = []
        for i in range(1, r + 1):
            d = self.block(i, xs)
            blocks.append(d if d is not None else symbolic.zeros(self.m))
        return ca.Function("delta", [x], [ca.vertcat(*blocks)], ["x"], ["delta"])


class AnalyticResidual(LowerTriangularResidual):
    """A residual given by CasADi-traceable callables, ``funcs[i](*deps) = Δ_i`` (Definition 1).

    Each callable receives exactly the sub-states its structure lists, so it
    cannot depend on anything else.
    """

    def __init__(self, structure: ResidualStructure, m: int, funcs: dict[int, Callable[..., Expr]],
                 name: str = "analytic"):
        missing = set(structure.blocks) ^ set(funcs)
        if missing:
            raise ValueError(f"analytic residual {name}: blocks {sorted(missing)} have a structure or a "
                             "function but not both")
        self.structure = structure
        self.m = m
        self.funcs = dict(funcs)
        self.name = name

    def _block_expr(self, i: int, deps: list[Expr]) -> Expr:
        out = self.funcs[i](*deps)
        if out.shape != (self.m, 1):
            raise ValueError(f"residual {self.name}: block {i} returned shape {out.shape}, expected ({self.m}, 1)")
        return out


# --------------------------------------------------------------------------- activations
def _softplus_ca(x):
    return ca.if_else(x > 20, x, ca.log1p(ca.exp(x)))


#: smooth activations: name -> (torch callable, CasADi callable); the same formula in both.
ACTIVATIONS: dict[str, tuple[Callable, Callable]] = {
    # exact GELU, x Φ(x) with the Gaussian CDF via erf (torch's default approximate='none')
    "gelu": (torch.nn.functional.gelu, lambda x: 0.5 * x * (1 + ca.erf(x / math.sqrt(2.0)))),
    "tanh": (torch.tanh, ca.tanh),
    "silu": (torch.nn.functional.silu, lambda x: x / (1 + ca.exp(-x))),
    "softplus": (lambda x: torch.nn.functional.softplus(x, beta=1.0, threshold=20.0), _softplus_ca),
}


class BlockMLP(torch.nn.Module):
    """One residual block ``Δ̂_i(x_1 … x_i; θ_i)`` (Section 5): a smooth MLP with input/output normalisation.

    ``Δ̂_i(z) = σ_out ⊙ MLP((φ(z) − μ_in) / σ_in) + μ_out`` with ``z`` the stacked dependencies and
    ``φ`` the feature map: ``φ(z)_j = z_j``, except that an input ``j`` listed in ``periodic``
    (position → period ``P``, an angle of the system) enters as ``(cos 2πz_j/P, sin 2πz_j/P)``, so
    that the block is periodic in it by construction.
    """

    def __init__(self, n_in: int, n_out: int, hidden: Sequence[int], activation: str = "gelu",
                 periodic: dict[int, float] | None = None):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation {activation!r} is not smooth or not known; choose one of "
                             f"{sorted(ACTIVATIONS)}")
        if any(h < 1 for h in hidden):
            raise ValueError(f"hidden layer sizes must be positive, got {list(hidden)}")
        periodic = {int(j): float(p) for j, p in (periodic or {}).items()}
        for j, p in periodic.items():
            if not 0 <= j < n_in:
                raise ValueError(f"periodic input position {j} is outside the block's {n_in} inputs")
            if not (math.isfinite(p) and p > 0):
                raise ValueError(f"period of input {j} must be positive and finite, got {p}")
        self.n_in, self.n_out, self.hidden, self.activation = n_in, n_out, list(hidden), activation
        self.periodic = dict(sorted(periodic.items()))
        dims = [self.n_features, *hidden, n_out]
        self.layers = torch.nn.ModuleList(torch.nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.register_buffer("in_mean", torch.zeros(self.n_features))
        self.register_buffer("in_std", torch.ones(self.n_features))
        self.register_buffer("out_mean", torch.zeros(n_out))
        self.register_buffer("out_std", torch.ones(n_out))

    @property
    def n_features(self) -> int:
        """Size of ``φ(z)``: the inputs, each periodic one counted twice (cos, sin)."""
        return self.n_in + len(self.periodic)

    def features(self, z: torch.Tensor) -> torch.Tensor:
        """The feature map ``φ(z)`` in PyTorch (batch × n_in → batch × n_features)."""
        if not self.periodic:
            return z
        cols = []
        for j in range(self.n_in):
            if j in self.periodic:
                k = 2 * math.pi / self.periodic[j]
                cols += [torch.cos(k * z[..., j]), torch.sin(k * z[..., j])]
            else:
                cols.append(z[..., j])
        return torch.stack(cols, dim=-1)

    def casadi_features(self, z: Expr) -> Expr:
        """The feature map ``φ(z)`` as a CasADi expression (the twin of :meth:`features`)."""
        if not self.periodic:
            return z
        cols = []
        for j in range(self.n_in):
            if j in self.periodic:
                k = 2 * math.pi / self.periodic[j]
                cols += [ca.cos(k * z[j]), ca.sin(k * z[j])]
            else:
                cols.append(z[j])
        return ca.vertcat(*cols)

    def set_normalisation(self, in_mean, in_std, out_mean, out_std) -> None:
        """Set μ_in, σ_in, μ_out, σ_out of Δ̂_i(z) = σ_out ⊙ MLP((z − μ_in)/σ_in) + μ_out."""
        with torch.no_grad():
            for buf, val in ((self.in_mean, in_mean), (self.in_std, in_std),
                             (self.out_mean, out_mean), (self.out_std, out_std)):
                buf.copy_(torch.as_tensor(np.asarray(val), dtype=buf.dtype))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Δ̂_i(z; θ_i) in PyTorch (Section 5), z the stacked dependencies of block i."""
        act = ACTIVATIONS[self.activation][0]
        a = (self.features(z) - self.in_mean) / self.in_std
        for k, layer in enumerate(self.layers):
            a = layer(a)
            if k < len(self.layers) - 1:
                a = act(a)
        return a * self.out_std + self.out_mean

    def _tensors(self) -> list[torch.Tensor]:
        """Every number of the block, in the order :meth:`casadi` reads a parameter vector."""
        out = [self.in_mean, self.in_std]
        for layer in self.layers:
            out += [layer.weight, layer.bias]
        return out + [self.out_std, self.out_mean]

    def parameter_vector(self) -> np.ndarray:
        """The block's weights, biases and normalisation as one float64 vector (column-major weights)."""
        return np.concatenate([t.detach().cpu().double().numpy().ravel(order="F") for t in self._tensors()])

    def casadi(self, z: Expr, params: Expr | None = None) -> Expr:
        """The exact CasADi twin of :meth:`forward`, weights converted to float64 without rounding.

        With ``params`` (a symbolic vector laid out as :meth:`parameter_vector`), the weights are
        symbols instead of constants: the same formula, so one compiled expression serves every
        set of trained weights of this architecture.
        """
        act = ACTIVATIONS[self.activation][1]
        if params is None:
            vals = [ca.DM(t.detach().cpu().double().numpy()) for t in self._tensors()]
        else:
            vals, k = [], 0
            for t in self._tensors():
                shape = tuple(t.shape) if t.dim() == 2 else (t.numel(), 1)
                n = t.numel()
                vals.append(ca.reshape(params[k : k + n], shape[0], shape[1]))
                k += n
        in_mean, in_std, *wb, out_std, out_mean = vals
        a = (self.casadi_features(z) - in_mean) / in_std
        n_layers = len(self.layers)
        for k in range(n_layers):
            a = ca.mtimes(wb[2 * k], a) + wb[2 * k + 1]
            if k < n_layers - 1:
                a = act(a)
        return a * out_std + out_mean


class NeuralResidual(LowerTriangularResidual):
    """A learned lower-triangular residual ``Δ̂_Θ`` (Section 5): one :class:`BlockMLP` per learned block.

    ``periodic`` maps a block ``i`` to ``{position in z_i: period}`` for the angle inputs that enter
    through ``(cos, sin)`` features (:func:`periodic_inputs` derives it from a system's declared
    angles); it is part of the architecture.
    """

    def __init__(self, structure: ResidualStructure, m: int, hidden: Sequence[int] = (32,),
                 activation: str = "gelu", periodic: dict[int, dict[int, float]] | None = None):
        if not structure.lower_triangular:
            raise ValueError("a learned residual must be lower-triangular (Definition 1), or the learned model loses "
                             "flatness; for a structure-agnostic model use flatres.baselines.AgnosticResidual")
        self.structure = structure
        self.m = m
        self.hidden = list(hidden)
        self.activation = activation
        periodic = {int(i): {int(j): float(p) for j, p in d.items()} for i, d in (periodic or {}).items() if d}
        unknown = sorted(set(periodic) - set(structure.blocks))
        if unknown:
            raise ValueError(f"periodic features given for blocks {unknown} that the structure does not have")
        self.periodic = periodic
        self.module = torch.nn.ModuleDict({
            str(i): BlockMLP(len(deps) * m, m, hidden, activation, periodic.get(i))
            for i, deps in structure.blocks.items()
        })

    def _block_expr(self, i: int, deps: list[Expr]) -> Expr:
        return self.module[str(i)].casadi(ca.vertcat(*deps))

    def parameter_vector(self) -> np.ndarray:
        """All learned numbers ``Θ`` (Section 5) of every block, in block order, as float64."""
        return np.concatenate([self.module[str(i)].parameter_vector() for i in sorted(self.structure.blocks)])

    def parametric(self, theta: Expr) -> "LowerTriangularResidual":
        """The same residual with its weights read from the symbolic vector ``theta`` (see :meth:`parameter_vector`)."""
        return _ParametricNeural(self, theta)

    def torch_block(self, i: int, z: torch.Tensor) -> torch.Tensor:
        """``Δ̂_i`` in PyTorch on stacked dependencies ``z`` (batch × len(deps)·m)."""
        return self.module[str(i)](z)

    def state_dict(self) -> dict:
        """The torch state of all blocks (weights Θ and normalisation)."""
        return self.module.state_dict()

    def load_state_dict(self, sd: dict) -> None:
        """Load weights Θ and normalisation saved by :meth:`state_dict`."""
        self.module.load_state_dict(sd)


def periodic_inputs(system, structure: ResidualStructure) -> dict[int, dict[int, float]]:
    """For each block ``i`` of ``structure``, the positions in its input ``z_i = (x_j)_{j ∈ deps(i)}``
    (Definition 1) that are declared periodic by ``system`` (``PureFeedbackSystem.periodic``), with
    their periods; blocks without an angle input are left out."""
    names = system.state_names
    m = system.m
    out: dict[int, dict[int, float]] = {}
    for i, deps in structure.blocks.items():
        d = {}
        for a, j in enumerate(deps):
            for c in range(m):
                name = names[(j - 1) * m + c]
                if name in system.periodic:
                    d[a * m + c] = float(system.periodic[name])
        if d:
            out[i] = d
    return out


class _ParametricNeural(LowerTriangularResidual):
    """A :class:`NeuralResidual` whose weights are symbols (the same formula as its twin)."""

    def __init__(self, base: NeuralResidual, theta: Expr):
        self.structure, self.m, self.base, self.theta = base.structure, base.m, base, theta
        self._offsets, k = {}, 0
        for i in sorted(base.structure.blocks):
            n = base.module[str(i)].parameter_vector().size
            self._offsets[i] = (k, n)
            k += n
        if theta.numel() != k:
            raise ValueError(f"parameter vector has {theta.numel()} entries, the residual has {k}")

    def _block_expr(self, i: int, deps: list[Expr]) -> Expr:
        k, n = self._offsets[i]
        return self.base.module[str(i)].casadi(ca.vertcat(*deps), self.theta[k : k + n])
