"""The plant interface: the real system ``x_p⁺ = Φ_dt(x_p, u_p)`` under a zero-order hold, either a CasADi
plant ``ẋ_p = f_p(x_p, u_p)`` (``f̄ + Δ`` through the plant view, eq. ``joint-dynamics-perturbed``; stepped by
RK4, :func:`flatres.simulate.rk4_step`) or an :class:`ExternalPlant`, a Python object that steps itself (a
simulator that flatres did not write, such as RotorPy's multirotor).

Only the plant side of the pipeline sees this: data generation, the open and closed loops, planning's tracking
and the sweeps call :func:`flatres.simulate.plant_step`; the model side (``f̄``, the residual, the composed flat map, the
controllers) stays CasADi.

An external plant has a *native* state of its own (any Python object: RotorPy's state dictionary with rotor
speeds and wind) and maps it to and from the plugin's plant view (``view`` and ``initial``).  A step
function ``(x_p, u_p) ↦ x_p⁺`` built by :func:`flatres.simulate.plant_step` keeps the native states of the plant
states it returned, so that a simulation that feeds them back continues the plant's hidden states (motor speeds,
gusts); a state it did not return (the start of a run) is mapped in by ``initial``.
"""

from __future__ import annotations

import zlib
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from .errors import UsageError

__all__ = ["ExternalPlant", "ExternalStep", "FunctionPlant", "describe_plant", "is_external", "plant_sizes"]

#: how many returned plant states an external plant remembers the native state of
NATIVE_CACHE = 8192


class ExternalPlant:
    """A real plant that flatres does not integrate: subclass and override :meth:`initial`, :meth:`step` and
    :meth:`view` (eq. ``joint-dynamics-perturbed``'s plant, ``x_p⁺ = Φ_dt(x_p, u_p)`` with ``u_p`` held over
    ``dt``).

    ``state_names`` and ``input_names`` must be the plugin's plant view (:class:`~flatres.system.PlantView`),
    in its order; the pipeline checks them.  ``conditions`` (for example a wind) are set per run by
    :meth:`with_conditions`; ``seed`` makes the plant's own randomness (gusts) reproducible: every run from the
    same start meets the same realisation.
    """

    #: names of the plant-view state ``x_p`` that :meth:`view` returns and :meth:`initial` takes
    state_names: tuple[str, ...] = ()
    #: names of the plant-view input ``u_p`` that :meth:`step` takes
    input_names: tuple[str, ...] = ()
    #: conditions this plant knows (name ↦ default); :meth:`with_conditions` refuses any other
    known_conditions: Mapping[str, Any] = {}
    #: a short description for reports ("RotorPy Multirotor, Hummingbird, aero on")
    description: str = "external plant"

    def __init__(self, conditions: Mapping[str, Any] | None = None, seed: int = 0):
        self.conditions = {**dict(self.known_conditions), **dict(conditions or {})}
        self.seed = int(seed)
        self._natives: OrderedDict[bytes, Any] = OrderedDict()

    # ------------------------------------------------------------------ to override
    def initial(self, x_p: np.ndarray, rng: np.random.Generator) -> Any:
        """The native state at the plant-view state ``x_p`` (hidden states at their steady values); ``rng`` seeds
        the plant's own randomness for the run that starts here (it depends on :attr:`seed` and ``x_p``)."""
        raise NotImplementedError

    def step(self, native: Any, u_p: np.ndarray, dt: float) -> Any:
        """The native state after ``dt`` seconds with the plant-view input ``u_p`` held (a new object: the
        argument is not modified)."""
        raise NotImplementedError

    def view(self, native: Any) -> np.ndarray:
        """The plant-view state ``x_p`` of a native state (float64, shape ``(n_x,)``)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ shared
    @property
    def n_x(self) -> int:
        """Dimension of the plant-view state."""
        return len(self.state_names)

    @property
    def n_u(self) -> int:
        """Dimension of the plant-view input."""
        return len(self.input_names)

    def with_conditions(self, conditions: Mapping[str, Any] | None = None, seed: int | None = None):
        """A fresh plant of the same kind under ``conditions`` (merged over this one's) and ``seed``; an unknown
        condition is refused naming the ones this plant knows."""
        conditions = dict(conditions or {})
        unknown = sorted(set(conditions) - set(self.known_conditions))
        if unknown:
            known = ", ".join(sorted(self.known_conditions)) or "none"
            raise UsageError(f"{self.description}: unknown plant condition {unknown[0]!r}; it knows {known}")
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        new.conditions = {**self.conditions, **conditions}
        new.seed = self.seed if seed is None else int(seed)
        new._natives = OrderedDict()
        return new

    def check_view(self, state_names: Sequence[str], input_names: Sequence[str], system: str = "") -> None:
        """Refuse a plant whose state or input names differ from the plugin's plant view (``state_names``,
        ``input_names``), naming the first difference."""
        for what, mine, theirs in (("state", self.state_names, state_names), ("input", self.input_names,
                                                                              input_names)):
            if tuple(mine) != tuple(theirs):
                raise UsageError(f"system {system}: the external plant's {what} names {list(mine)} differ from "
                                 f"the plant view's {list(theirs)}; an external plant must step the plant view")

    def _native_of(self, x: np.ndarray) -> Any:
        key = x.tobytes()
        native = self._natives.pop(key, None)
        if native is None:  # a fresh start: its randomness depends on the seed and the start only, so that every
            # controller run from the same start meets the same gusts
            native = self.initial(x.copy(), np.random.default_rng([self.seed, zlib.crc32(key)]))
        return native

    def _remember(self, x: np.ndarray, native: Any) -> None:
        self._natives[x.tobytes()] = native
        while len(self._natives) > NATIVE_CACHE:
            self._natives.popitem(last=False)

    def advance(self, x_p: np.ndarray, u_p: np.ndarray, dt: float) -> np.ndarray:
        """``x_p⁺ = Φ_dt(x_p, u_p)``: one held step from the plant-view state ``x_p``, continuing the native
        state when ``x_p`` is a state this plant returned (module docstring)."""
        x = np.ascontiguousarray(np.asarray(x_p, float).ravel())
        u = np.asarray(u_p, float).ravel()
        if x.shape != (self.n_x,) or u.shape != (self.n_u,):
            raise ValueError(f"{self.description}: state of shape {x.shape} and input of shape {u.shape}, "
                             f"expected ({self.n_x},) and ({self.n_u},)")
        native = self.step(self._native_of(x), u, float(dt))
        xn = np.ascontiguousarray(np.asarray(self.view(native), float).ravel())
        if xn.shape != (self.n_x,):
            raise ValueError(f"{self.description}: view() returned shape {xn.shape}, expected ({self.n_x},)")
        self._remember(xn, native)
        return xn


class FunctionPlant(ExternalPlant):
    """An external plant from a Python step function ``step(x_p, u_p, dt, **conditions) ↦ x_p⁺`` (``u_p`` held
    over ``dt``) whose native state is the plant-view state itself (a plant without hidden states).

    ``conditions`` (name ↦ default) are the keyword arguments the function takes beyond ``dt`` (a wind speed);
    :meth:`~ExternalPlant.with_conditions` sets them per run."""

    def __init__(self, step: Callable[..., np.ndarray], state_names: Sequence[str], input_names: Sequence[str],
                 description: str = "external step function", conditions: Mapping[str, Any] | None = None,
                 seed: int = 0):
        if not callable(step):
            raise TypeError(f"FunctionPlant: step must be callable (x_p, u_p, dt) ↦ x_p⁺, got {type(step).__name__}")
        self._fn = step
        self.state_names = tuple(state_names)
        self.input_names = tuple(input_names)
        self.description = description
        self.known_conditions = dict(conditions or {})
        super().__init__(seed=seed)

    def initial(self, x_p, rng):
        """The native state is ``x_p``."""
        return np.asarray(x_p, float).copy()

    def step(self, native, u_p, dt):
        """``step(x_p, u_p, dt, **conditions)`` of the wrapped function."""
        return np.asarray(self._fn(np.asarray(native, float).copy(), np.asarray(u_p, float), dt, **self.conditions),
                          float).ravel()

    def view(self, native):
        """The native state is ``x_p``."""
        return native


def is_external(plant) -> bool:
    """Whether ``plant`` steps itself (an :class:`ExternalPlant`) rather than being a CasADi ``f_p``."""
    return isinstance(plant, ExternalPlant)


def describe_plant(plant) -> str:
    """``"casadi"`` for a CasADi plant ``f_p``, else the external plant's :attr:`ExternalPlant.description`."""
    return plant.description if is_external(plant) else "casadi"


def plant_sizes(plant) -> tuple[int, int]:
    """``(n_x, n_u)`` of the plant view of a CasADi or external plant."""
    if is_external(plant):
        return plant.n_x, plant.n_u
    return int(plant.size1_in(0)), int(plant.size1_in(1))


class ExternalStep:
    """``(x_p, u_p) ↦ x_p⁺`` of an external plant over ``dt``, called like a CasADi step Function: with one state
    as a vector, or with ``N`` states as the columns of an ``(n_x, N)`` array (:meth:`map` returns itself)."""

    def __init__(self, plant: ExternalPlant, dt: float):
        if not dt > 0:
            raise ValueError(f"time step must be positive, got {dt}")
        self.plant, self.dt = plant, float(dt)

    def __call__(self, x, u):
        X = np.asarray(x, float)
        U = np.asarray(u, float)
        if X.ndim == 2 and X.shape[1] > 1:
            U = U.reshape(self.plant.n_u, X.shape[1])
            return np.column_stack([self.plant.advance(X[:, k], U[:, k], self.dt) for k in range(X.shape[1])])
        return self.plant.advance(X.ravel(), U.ravel(), self.dt).reshape(-1, 1)

    def map(self, n: int):
        """The batched step: this object takes columns already."""
        return self

    def size1_in(self, i: int) -> int:
        """Sizes as a CasADi Function reports them: 0 the state, 1 the input."""
        return (self.plant.n_x, self.plant.n_u)[i]
