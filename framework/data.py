"""Recorded plant data: the transitions ``τ^i_k = (x_k, u_k, x_{k+1})`` of the paper's Section 5, from files.

A :class:`Dataset` is a list of :class:`Trajectory` objects, each with its own time array
``t_0 < t_1 < … < t_{L-1}``, plant states ``x_k`` and the plant inputs ``u_k`` held on
``[t_k, t_{k+1})`` (a zero-order hold, as in the paper's data collection).  Simulated data
(:func:`flatres.simulate.sample_dataset`) share one time grid; recorded data need not, and the
trainer uses each step's own ``dt_k = t_{k+1} − t_k``.

File formats (:meth:`Dataset.save`, :meth:`Dataset.load`), both in *long* format, one row per
sample:

* ``.csv``: a header ``trajectory,t,<plant state names>,<plant input names>`` (any column order),
  then one line per sample.  ``trajectory`` is an identifier (any text); the rows of one
  trajectory are contiguous and their ``t`` (seconds) increases.  The input of a row is held from
  its ``t`` to the next row's ``t``, so **the last row of a trajectory has no input: its input
  cells are written empty** (on reading, the last row's input cells are ignored, empty or not).
  Lines starting with ``#`` before the header are comments; one of them may declare units,
  ``# units: t=s, px=m, vx=m/s, tau=N m`` (``name=unit`` pairs separated by commas), which are
  then checked against the plugin's units.  Numbers are written with ``repr`` (shortest exact
  round trip).  A *row* in messages is the line number in the file, counted from 1 with the
  comment and header lines, as an editor or a spreadsheet shows it.
* ``.npz``: one 1-D array per column under the column's name (``trajectory`` as text, the last
  row's inputs NaN), ``_units`` (a JSON object ``{name: unit}``), ``_meta`` (JSON) and
  ``_format``.  A *row* in messages is the index into the arrays, counted from 0.

Validation (:meth:`Dataset.load`) reports the first problem as a
:class:`~flatres.errors.UsageError` ``FILE: row R, column C: what was found; what was expected``:

* the columns are exactly ``trajectory``, ``t`` and the plugin's plant state and input names (and
  the declared units, when the file has them, match the plugin's ``units``);
* every cell is a number; ``t`` increases strictly within a trajectory; a trajectory's rows are
  contiguous;
* NaN, inf and empty cells (other than the last row's inputs) are refused
  (``nonfinite="refuse"``), or dropped (``nonfinite="drop"``): a row with a non-finite state or
  time is removed, and its trajectory is split into the rows before and after it; a non-finite
  input at row ``k`` only ends a trajectory at row ``k`` (its state is kept, the transition
  ``k → k+1`` is not);
* a step ``t_{k+1} − t_k`` larger than ``gap_factor`` times the median step of the file splits the
  trajectory there (the input held over the gap is not a transition of the data);
* a trajectory of the file with fewer rows than the targets need (``min_samples``: 2 for the
  finite differences of Section 5, more with smoothing) is refused; pieces that splitting leaves
  too short are dropped.  Splits and drops are reported in one :class:`FlatresDataWarning` per file;
* a number is written as a decimal (``-1.5``, ``2e-3``, ``nan``, ``inf``): digit separators (``9_8``, which
  Python's ``float`` reads as 98) and complex values (``1+2j`` cells, complex ``.npz`` arrays) are refused, and so
  is a value whose square overflows float64 (``|v| ≥ 1.3e154``: the squared-error loss of Section 5 would be
  infinite); a field longer than the csv module's limit is refused naming its row;
* a column that is constant over the whole file (its normalisation standard deviation would be 0), or a time
  column whose median step is 100× or more away from the configuration's ``data.dt`` (``t`` in ms), gives one
  :class:`FlatresDataQualityWarning`; a file whose every state and input column is constant is refused.

:func:`load_datasets` (``--data FILE`` repeated) refuses the same recording given twice.
"""

from __future__ import annotations

import csv
import difflib
import io
import json
import math
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .errors import UsageError

FORMAT = "flatres-dataset-1"
SUFFIXES = (".csv", ".npz")
NonFinitePolicy = Literal["refuse", "drop"]


class FlatresDataWarning(UserWarning):
    """A recorded-data file was loaded with changes: trajectories split at gaps or dropped rows, or pieces dropped."""


class FlatresDataQualityWarning(UserWarning):
    """A recorded-data file was loaded unchanged, but training will suffer from it: a column constant over the whole
    file (a normalisation standard deviation of 0), or a time column whose steps are far from the configured
    ``data.dt`` (a time in milliseconds)."""


#: the largest magnitude of a value whose square is finite in float64 (the squared error of eq. ``loss-fn``)
MAX_MAGNITUDE = math.sqrt(np.finfo(np.float64).max)
#: a number cell of a ``.csv``: a decimal, ``nan`` or ``inf``; no digit separators, no complex values
_NUMBER = re.compile(r"[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|inf|infinity|nan)", re.IGNORECASE)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One trajectory of plant data (Section 5's ``τ^i``): ``t`` ``(L,)`` increasing, ``x`` ``(L, n_x)`` plant
    states, ``u`` ``(L−1, n_u)`` plant inputs, ``u[k]`` held on ``[t_k, t_{k+1})``.

    ``name`` is its identifier; ``source`` the file it came from and ``rows`` ``(L,)`` the row of each
    sample there (module docstring), so that later checks can name the file and the row.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    name: str = ""
    source: str | None = None
    rows: np.ndarray | None = None

    def __post_init__(self) -> None:
        t, x, u = (np.asarray(a, float) for a in (self.t, self.x, self.u))
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "u", u)
        if t.ndim != 1 or x.ndim != 2 or u.ndim != 2:
            raise ValueError(f"trajectory {self.name!r}: expected t (L,), x (L, n_x), u (L-1, n_u); got shapes "
                             f"{t.shape}, {x.shape}, {u.shape}")
        if x.shape[0] != t.size or u.shape[0] != t.size - 1:
            raise ValueError(f"trajectory {self.name!r}: shapes disagree: t {t.shape}, x {x.shape}, u {u.shape}; "
                             "expected t (L,), x (L, n_x) and u (L-1, n_u)")
        if self.rows is not None:
            rows = np.asarray(self.rows, int)
            if rows.shape != t.shape:
                raise ValueError(f"trajectory {self.name!r}: rows has shape {rows.shape}, expected {t.shape}")
            object.__setattr__(self, "rows", rows)

    @property
    def n_samples(self) -> int:
        """Number of samples ``L``."""
        return int(self.t.size)

    @property
    def dt(self) -> np.ndarray:
        """The steps ``dt_k = t_{k+1} − t_k``, ``(L−1,)``."""
        return np.diff(self.t)

    def where(self, k: int = 0, column: str = "trajectory") -> str:
        """``FILE: row R, column C`` of sample ``k`` when the trajectory came from a file, else
        ``trajectory NAME, sample k, column C``."""
        if self.source is not None and self.rows is not None:
            return f"{self.source}: row {int(self.rows[k])}, column {column}"
        return f"trajectory {self.name!r}, sample {k}, column {column}"


class Dataset:
    """Plant data of Section 5: trajectories ``τ^i`` with their own time arrays (:class:`Trajectory`).

    ``Dataset(t, x, u)`` builds the simulated form, one time grid for all: ``t`` ``(T+1,)``, ``x``
    ``(N, T+1, n_x)``, ``u`` ``(N, T, n_u)``, ``u[:, k]`` held on ``[t_k, t_{k+1})``;
    :meth:`from_trajectories` any list of trajectories; :meth:`load` a recorded file.  The arrays
    ``t``, ``x``, ``u`` exist when all trajectories share one grid (:attr:`uniform`).
    ``state_names``, ``input_names`` and ``units`` name the plant columns (needed by :meth:`save`).
    """

    def __init__(self, t, x, u, meta: dict | None = None, *, state_names: Sequence[str] | None = None,
                 input_names: Sequence[str] | None = None, units: Mapping[str, str] | None = None):
        t, x, u = (np.asarray(a, float) for a in (t, x, u))
        if x.ndim != 3 or u.ndim != 3:
            raise ValueError(f"dataset arrays must be 3-D, got x {x.shape}, u {u.shape}")
        if x.shape[0] != u.shape[0] or x.shape[1] != u.shape[1] + 1:
            raise ValueError(f"dataset shapes disagree: x {x.shape}, u {u.shape}; "
                             "expected x (N, T+1, n) and u (N, T, m)")
        if t.shape != (x.shape[1],):
            raise ValueError(f"dataset time grid has shape {t.shape}, expected ({x.shape[1]},)")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
            raise ValueError("dataset contains NaN or infinite values")
        self._grid = (t, x, u)
        self._trajectories = [Trajectory(t, x[i], u[i], name=str(i)) for i in range(x.shape[0])]
        self._init_names(meta, state_names, input_names, units)

    def _init_names(self, meta, state_names, input_names, units) -> None:
        self.meta = dict(meta or {})
        self.state_names = list(state_names) if state_names is not None else None
        self.input_names = list(input_names) if input_names is not None else None
        self.units = dict(units or {})
        tr = self._trajectories[0] if self._trajectories else None
        for what, names, n in (("state", self.state_names, None if tr is None else tr.x.shape[1]),
                               ("input", self.input_names, None if tr is None else tr.u.shape[1])):
            if names is not None and n is not None and len(names) != n:
                raise ValueError(f"dataset: {len(names)} {what} names {names} for {n} {what} columns")

    @classmethod
    def from_trajectories(cls, trajectories: Sequence[Trajectory], meta: dict | None = None, *,
                          state_names: Sequence[str] | None = None, input_names: Sequence[str] | None = None,
                          units: Mapping[str, str] | None = None) -> "Dataset":
        """A dataset of trajectories with their own time arrays; all must have the same state and input sizes
        and finite values."""
        trajs = list(trajectories)
        if not trajs:
            raise ValueError("a dataset needs at least one trajectory")
        n_x, n_u = trajs[0].x.shape[1], trajs[0].u.shape[1]
        for tr in trajs:
            if tr.x.shape[1] != n_x or tr.u.shape[1] != n_u:
                raise ValueError(f"trajectory {tr.name!r} has {tr.x.shape[1]} states and {tr.u.shape[1]} inputs, "
                                 f"the first has {n_x} and {n_u}")
            if not (np.all(np.isfinite(tr.t)) and np.all(np.isfinite(tr.x)) and np.all(np.isfinite(tr.u))):
                raise ValueError(f"trajectory {tr.name!r} contains NaN or infinite values")
        self = cls.__new__(cls)
        self._grid = None
        self._trajectories = trajs
        self._init_names(meta, state_names, input_names, units)
        return self

    @classmethod
    def concatenate(cls, datasets: Sequence["Dataset"]) -> "Dataset":
        """All trajectories of several datasets (for example one per ``--data`` file), which must name the
        same columns."""
        ds = list(datasets)
        if len(ds) == 1:
            return ds[0]
        first = ds[0]
        for d in ds[1:]:
            if (d.state_names, d.input_names) != (first.state_names, first.input_names):
                raise ValueError(f"datasets name different columns: {first.state_names + first.input_names} and "
                                 f"{d.state_names + d.input_names}")
        meta = {"sources": [d.meta for d in ds]}
        units = {k: v for d in ds for k, v in d.units.items()}
        return cls.from_trajectories([tr for d in ds for tr in d.trajectories], meta, state_names=first.state_names,
                                     input_names=first.input_names, units=units)

    # ------------------------------------------------------------------ views
    @property
    def trajectories(self) -> list[Trajectory]:
        """The trajectories ``τ^i``, each with its own time array."""
        return list(self._trajectories)

    @property
    def uniform(self) -> bool:
        """Whether every trajectory has the same time array (the simulated form)."""
        if self._grid is not None:
            return True
        t0 = self._trajectories[0].t
        return all(tr.t.shape == t0.shape and np.array_equal(tr.t, t0) for tr in self._trajectories)

    def _stacked(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._grid is None:
            if not self.uniform:
                raise ValueError("the trajectories of this dataset have their own time arrays; there is no "
                                 "common grid t, x (N, T+1, n), u (N, T, m): use .trajectories")
            trs = self._trajectories
            self._grid = (trs[0].t, np.stack([tr.x for tr in trs]), np.stack([tr.u for tr in trs]))
        return self._grid

    @property
    def t(self) -> np.ndarray:
        """The common time grid ``(T+1,)`` (only when :attr:`uniform`)."""
        return self._stacked()[0]

    @property
    def x(self) -> np.ndarray:
        """Plant states ``(N, T+1, n_x)`` on the common grid (only when :attr:`uniform`)."""
        return self._stacked()[1]

    @property
    def u(self) -> np.ndarray:
        """Plant inputs ``(N, T, n_u)``, ``u[:, k]`` held on ``[t_k, t_{k+1})`` (only when :attr:`uniform`)."""
        return self._stacked()[2]

    @property
    def n_trajectories(self) -> int:
        """Number of trajectories."""
        return len(self._trajectories)

    @property
    def n_transitions(self) -> int:
        """Number of (x_k, u_k, x_{k+1}) samples τ^i_k in the dataset (Section 5)."""
        return int(sum(tr.n_samples - 1 for tr in self._trajectories))

    def transitions(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """All transitions, trajectory after trajectory: ``x_k`` ``(M, n_x)``, ``u_k`` ``(M, n_u)``, ``x_{k+1}``
        ``(M, n_x)`` and ``dt_k = t_{k+1} − t_k`` ``(M,)``."""
        trs = self._trajectories
        xk = np.concatenate([tr.x[:-1] for tr in trs])
        uk = np.concatenate([tr.u for tr in trs])
        xk1 = np.concatenate([tr.x[1:] for tr in trs])
        dt = np.concatenate([tr.dt for tr in trs])
        return xk, uk, xk1, dt

    def label(self, state_names: Sequence[str], input_names: Sequence[str],
              units: Mapping[str, str] | None = None) -> "Dataset":
        """Name the plant columns (and their units) in place; returns the dataset."""
        self._init_names(self.meta, state_names, input_names, units if units is not None else self.units)
        return self

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path, *, state_names: Sequence[str] | None = None,
             input_names: Sequence[str] | None = None, units: Mapping[str, str] | None = None) -> Path:
        """Write the dataset to ``path`` (``.csv`` or ``.npz``, module docstring) atomically, mode ``0o666 & ~umask``.

        Column names default to the dataset's own; ``units`` (by column name) default to its ``units``,
        and ``t`` is in seconds.  The last row of each trajectory has empty (``.csv``) or NaN (``.npz``)
        input cells: its input would be held beyond the data.
        """
        from .files import atomic_file

        path = Path(path)
        kind = _kind(path)
        sn = list(state_names) if state_names is not None else self.state_names
        inn = list(input_names) if input_names is not None else self.input_names
        if sn is None or inn is None:
            raise UsageError(f"{path}: the dataset's columns have no names; pass state_names and input_names "
                             "(the plugin's plant names)")
        tr0 = self._trajectories[0]
        if len(sn) != tr0.x.shape[1] or len(inn) != tr0.u.shape[1]:
            raise UsageError(f"{path}: {len(sn)} state and {len(inn)} input names for {tr0.x.shape[1]} states and "
                             f"{tr0.u.shape[1]} inputs")
        cols = ["trajectory", "t", *sn, *inn]
        if len(set(cols)) != len(cols):
            raise UsageError(f"{path}: column names repeat: {cols}")
        un = {"t": "s", **{k: v for k, v in (units if units is not None else self.units).items() if k in cols}}
        if kind == ".csv":
            body = _csv_text(self._trajectories, cols, un, self.n_transitions).encode("utf-8")
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_file(path) as fh:
                fh.write(body)
        else:
            ids, t, X, U = self._long()
            arrays = {"trajectory": np.asarray(ids, dtype=str), "t": t}
            arrays.update({n: X[:, j] for j, n in enumerate(sn)})
            arrays.update({n: U[:, j] for j, n in enumerate(inn)})
            arrays["_units"] = np.array(json.dumps(un))
            arrays["_meta"] = np.array(json.dumps(self.meta, default=str))
            arrays["_format"] = np.array(FORMAT)
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_file(path) as fh:
                np.savez_compressed(fh, **arrays)
        return path

    def _long(self) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
        ids, ts, xs, us = [], [], [], []
        for tr in self._trajectories:
            ids += [tr.name] * tr.n_samples
            ts.append(tr.t)
            xs.append(tr.x)
            us.append(np.vstack([tr.u, np.full((1, tr.u.shape[1]), np.nan)]))
        return ids, np.concatenate(ts), np.concatenate(xs), np.concatenate(us)

    @classmethod
    def load(cls, path: str | Path, system=None, *, state_names: Sequence[str] | None = None,
             input_names: Sequence[str] | None = None, units: Mapping[str, str] | None = None,
             nonfinite: NonFinitePolicy = "refuse", gap_factor: float | None = 5.0,
             min_samples: int = 2, dt: float | None = None) -> "Dataset":
        """Read and validate a recorded ``.csv`` or ``.npz`` file (module docstring) for a system's plant.

        The expected columns are ``system.plant_state_names`` and ``system.plant_input_names`` (or
        ``state_names``/``input_names``), their units ``system.units`` (or ``units``).  ``nonfinite``:
        ``"refuse"`` or ``"drop"``; ``gap_factor``: a step above this many median steps splits a trajectory
        (``None``: never); ``min_samples``: the fewest rows a trajectory needs
        (:func:`flatres.train.min_samples` of the training configuration); ``dt``: the step the data should have
        (the configuration's ``data.dt``), to warn about a time column in another unit than seconds.  Every problem
        is a :class:`~flatres.errors.UsageError` ``FILE: row R, column C: …``; constant columns and a time scale
        far from ``dt`` give one :class:`FlatresDataQualityWarning` (module docstring).
        """
        if system is not None:
            state_names = state_names if state_names is not None else system.plant_state_names
            input_names = input_names if input_names is not None else system.plant_input_names
            units = units if units is not None else system.units
        if state_names is None or input_names is None:
            raise ValueError("Dataset.load needs the system (or state_names and input_names) to check the columns")
        if nonfinite not in ("refuse", "drop"):
            raise ValueError(f"nonfinite must be 'refuse' or 'drop', got {nonfinite!r}")
        if gap_factor is not None and not (math.isfinite(gap_factor) and gap_factor > 1):
            raise ValueError(f"gap_factor must be a number above 1 (or None), got {gap_factor!r}")
        if int(min_samples) < 2:
            raise ValueError(f"min_samples must be at least 2 (one transition), got {min_samples!r}")
        path = Path(path)
        kind = _kind(path)
        if not path.is_file():
            raise UsageError(f"{path}: no such file" if not path.exists() else f"{path}: not a regular file")
        expected = ["trajectory", "t", *state_names, *input_names]
        reader = _read_csv if kind == ".csv" else _read_npz
        table = reader(path, expected, dict(units or {}))
        trajs, notes = _validate(table, list(state_names), list(input_names), nonfinite, gap_factor, int(min_samples))
        if notes:
            warnings.warn(f"{path}: " + "; ".join(notes), FlatresDataWarning, stacklevel=2)
        quality = _quality(str(path), trajs, list(state_names), list(input_names), dt)
        if quality:
            warnings.warn(f"{path}: " + "; ".join(quality), FlatresDataQualityWarning, stacklevel=2)
        meta = {"file": str(path), "format": kind[1:], "rows": int(table.t.size), "notes": notes,
                "nonfinite": nonfinite, "gap_factor": gap_factor, **table.meta}
        return cls.from_trajectories(trajs, meta, state_names=state_names, input_names=input_names,
                                     units={k: v for k, v in table.units.items() if k != "t"})


def _quality(file: str, trajs: Sequence[Trajectory], state_names: list[str], input_names: list[str],
             dt: float | None) -> list[str]:
    """What training will suffer from in a loaded file: constant columns (refused when every state and input column
    is), a median step far from ``dt``."""
    X = np.concatenate([tr.x for tr in trajs])
    U = np.concatenate([tr.u for tr in trajs])
    const = [n for n, c in zip(state_names, X.T) if np.ptp(c) == 0]
    if U.shape[0] > 1:  # one held input is constant by itself
        const += [n for n, c in zip(input_names, U.T) if np.ptp(c) == 0]
    if len(const) == len(state_names) + len(input_names):
        raise UsageError(f"{file}: every state and input column ({', '.join(const)}) is constant over the file; the "
                         "data show no motion to learn a residual from")
    out = []
    if const:
        out.append(f"the column{'s' if len(const) > 1 else ''} {', '.join(const)} {'are' if len(const) > 1 else 'is'} "
                   "constant over the whole file: a learned block that reads one gets a normalisation standard "
                   "deviation of 0 and is undetermined away from the recorded value")
    if dt is not None and dt > 0:
        med = float(np.median(np.concatenate([tr.dt for tr in trajs])))
        ratio = med / dt
        if ratio >= 100 or ratio <= 0.01:
            unit = " (is t in milliseconds?)" if 300 <= ratio <= 3000 else ""
            out.append(f"column t: the median step {med:.4g} is {ratio:.4g} × data.dt = {dt:g} s{unit}; t must be in "
                       "seconds")
    return out


def _digest(data: Dataset) -> str:
    import hashlib

    h = hashlib.sha256()
    for tr in data.trajectories:
        for a in (tr.t, tr.x, tr.u):
            h.update(np.ascontiguousarray(a, float).tobytes())
    return h.hexdigest()


def check_distinct(datasets: Sequence[Dataset], paths: Sequence[str | Path]) -> None:
    """Refuse (:class:`~flatres.errors.UsageError`) the same recording given twice: two of ``paths`` (``--data``
    files) that are one file, or whose data (times, states, inputs) are equal, whatever their formats; joined,
    they would count every transition twice."""
    seen: dict[str, str] = {}
    for d, p in zip(datasets, paths):
        key = _digest(d)
        if key in seen:
            same = Path(seen[key]).resolve() == Path(p).resolve()
            what = "the same file" if same else "the same data (times, states and inputs)"
            raise UsageError(f"--data {p}: {what} as --data {seen[key]}; give each recording once (joined, every "
                             "transition would count twice)")
        seen[key] = str(p)


def load_datasets(paths: Sequence[str | Path], system=None, **kwargs) -> Dataset:
    """:meth:`Dataset.load` of each file, concatenated (``flatres train SYSTEM --data FILE [--data FILE …]``); the
    same recording given twice is refused (:func:`check_distinct`)."""
    if not paths:
        raise ValueError("no data files given")
    parts = [Dataset.load(p, system, **kwargs) for p in paths]
    check_distinct(parts, paths)
    return Dataset.concatenate(parts)


# --------------------------------------------------------------------------- smoothing
def local_polynomial(t: np.ndarray, y: np.ndarray, window: int, order: int) -> np.ndarray:
    """Savitzky–Golay smoothing on the actual times: at each ``t_k`` the value of the least-squares polynomial
    of degree ``order`` through the ``window`` samples centred on ``k`` (shifted inside at the ends).

    On a uniform grid this is ``scipy.signal.savgol_filter(y, window, order, mode="interp", axis=0)``;
    on an irregular one each window's fit uses its own times.  ``t`` ``(L,)``, ``y`` ``(L, c)``, ``L ≥ window``.
    """
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    L = t.size
    if window % 2 != 1 or not order < window <= L:
        raise ValueError(f"Savitzky–Golay needs an odd window above the order and at most the length: window "
                         f"{window}, order {order}, {L} samples")
    start = np.clip(np.arange(L) - window // 2, 0, L - window)
    idx = start[:, None] + np.arange(window)[None, :]
    tau = t[idx] - t[:, None]
    scale = np.max(np.abs(tau), axis=1, keepdims=True)
    V = (tau / scale)[:, :, None] ** np.arange(order + 1)[None, None, :]
    w0 = np.linalg.pinv(V)[:, 0, :]  # the fitted value at τ = 0 is the constant coefficient
    return np.einsum("lw,lwc->lc", w0, y[idx])


def smoothing_spline(t: np.ndarray, y: np.ndarray, lam: float | None = None) -> np.ndarray:
    """Values at ``t`` of the cubic smoothing spline of each column of ``y`` (``scipy.interpolate.
    make_smoothing_spline``, penalty ``lam`` on ``∫ s''²``, chosen by generalised cross-validation when
    ``None``).  Needs at least 5 samples."""
    from scipy.interpolate import make_smoothing_spline

    t = np.asarray(t, float)
    y = np.asarray(y, float)
    return np.column_stack([make_smoothing_spline(t, y[:, c], lam=lam)(t) for c in range(y.shape[1])])


# --------------------------------------------------------------------------- writing
def _csv_text(trajs: Sequence[Trajectory], cols: list[str], units: Mapping[str, str], n_transitions: int) -> str:
    """The ``.csv`` long format of the module docstring: comments, ``# units:``, header, one line per sample."""
    for c, u in units.items():
        if "," in u or "=" in u or "\n" in u:
            raise UsageError(f"unit {u!r} of column {c!r} cannot be written on a '# units:' line (no ',' or '=')")
    buf = io.StringIO()
    buf.write(f"# flatres dataset: {len(trajs)} trajectories, {n_transitions} transitions. The input of a row is "
              "held from its t to the next row's t; the last row of a trajectory leaves its inputs empty.\n")
    buf.write("# units: " + ", ".join(f"{c}={units[c]}" for c in cols if c in units) + "\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for tr in trajs:
        L, n_u = tr.n_samples, tr.u.shape[1]
        for k in range(L):
            u = [repr(float(v)) for v in tr.u[k]] if k < L - 1 else [""] * n_u
            w.writerow([tr.name, repr(float(tr.t[k])), *(repr(float(v)) for v in tr.x[k]), *u])
    return buf.getvalue()


# --------------------------------------------------------------------------- reading
@dataclass
class _Table:
    """A file read into the long format: identifiers, rows, times and the columns in the expected order."""

    file: str
    ids: list[str]
    rows: np.ndarray
    t: np.ndarray
    values: np.ndarray  # (M, n_x + n_u) in the order state names, input names
    empty: np.ndarray  # (M, n_x + n_u) cells left empty (csv) or NaN (npz)
    units: dict[str, str]
    meta: dict
    kind: str = ".csv"


def _kind(path: Path) -> str:
    suf = path.suffix.lower()
    if suf not in SUFFIXES:
        raise UsageError(f"{path}: unknown data format {suf or '(no suffix)'!r}; expected .csv or .npz")
    return suf


def _err(file, row, column, what: str) -> UsageError:
    return UsageError(f"{file}: row {row}, column {column}: {what}")


def _parse_number(file, row, column, s: str) -> float:
    """A ``.csv`` cell as a float, or a :class:`~flatres.errors.UsageError` naming file, row and column."""
    if _NUMBER.fullmatch(s):
        return float(s)
    if "_" in s:
        try:
            float(s)
        except ValueError:
            pass
        else:
            raise _err(file, row, column, f"{s!r} is not a number: digit separators '_' are not read (Python would "
                                          f"read it as {float(s)!r}); write the digits alone")
    try:
        complex(s)
    except ValueError:
        pass
    else:
        raise _err(file, row, column, f"{s!r} is a complex number; expected a real number")
    raise _err(file, row, column, f"{s!r} is not a number")


def _suggest(name: str, expected: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, expected, n=1, cutoff=0.5)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _check_columns(file, row, found: Sequence[str], expected: Sequence[str]) -> None:
    seen = set()
    exp = ", ".join(expected)
    for c in found:
        if c in seen:
            raise _err(file, row, c, f"the column {c!r} appears twice; expected each of {exp} once")
        seen.add(c)
        if c not in expected:
            missing = [e for e in expected if e not in found]
            raise _err(file, row, c, f"unknown column {c!r}{_suggest(c, missing or expected)}; the plant's columns "
                                     f"are {exp}")
    for c in expected:
        if c not in seen:
            raise _err(file, row, c, f"the column {c!r} is missing; the plant's columns are {exp}")


def _norm_unit(u: str) -> str:
    u = u.strip().replace("·", " ").replace("*", " ").replace("^2", "²").replace("^3", "³")
    return " ".join(u.split())


def _check_units(file, row, declared: Mapping[str, str], expected_cols: Sequence[str],
                 plugin_units: Mapping[str, str]) -> None:
    for name, unit in declared.items():
        if name not in expected_cols:
            raise _err(file, row, name,
                       f"the units name {name!r}, which is not a column{_suggest(name, expected_cols)}")
        want = "s" if name == "t" else plugin_units.get(name)
        if name == "trajectory":
            if unit.strip():
                raise _err(file, row, name, f"unit {unit!r} given for the trajectory identifier, which has none")
            continue
        if want is not None and _norm_unit(unit) != _norm_unit(want):
            raise _err(file, row, name, f"unit {unit!r} in the file, the plugin's plant uses {want!r}")


def _parse_units(file, row, text: str) -> dict[str, str]:
    out = {}
    for part in text.split(","):
        if not part.strip():
            continue
        name, sep, unit = part.partition("=")
        if not sep or not name.strip():
            raise _err(file, row, "units", f"{part.strip()!r} is not NAME=UNIT; write '# units: t=s, px=m, …'")
        out[name.strip()] = unit.strip()
    return out


_UNITS = re.compile(r"^#\s*units\s*:(.*)$", re.IGNORECASE)


def _read_csv(path: Path, expected: list[str], plugin_units: dict[str, str]) -> _Table:
    file = str(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise UsageError(f"{file}: not a text file ({e.reason} at byte {e.start}); expected CSV") from None
    except OSError as e:
        raise UsageError(f"{file}: cannot be read ({e.strerror or e})") from None
    reader = csv.reader(io.StringIO(text))
    try:
        return _read_csv_rows(file, reader, expected, plugin_units)
    except csv.Error as e:
        raise UsageError(f"{file}: row {reader.line_num}: not readable as CSV ({e}; the csv module reads fields of at "
                         f"most {csv.field_size_limit()} characters); expected one number per cell") from None


def _read_csv_rows(file: str, reader, expected: list[str], plugin_units: dict[str, str]) -> _Table:
    header, header_row, units, units_row = None, 0, {}, 0
    for cells in reader:
        line = ",".join(cells).strip()
        if not line:
            continue
        if line.startswith("#"):
            m = _UNITS.match(line)
            if m:
                units_row = reader.line_num
                units = _parse_units(file, units_row, m.group(1))
            continue
        header, header_row = [c.strip() for c in cells], reader.line_num
        break
    if header is None:
        raise UsageError(f"{file}: no header line; expected the columns {', '.join(expected)}")
    _check_columns(file, header_row, header, expected)
    if units:
        _check_units(file, units_row, units, expected, plugin_units)
    pos = [header.index(c) for c in expected]
    ids, rows, vals, empty = [], [], [], []
    ncol = len(header)
    for cells in reader:
        if not any(c.strip() for c in cells):
            continue
        r = reader.line_num
        if len(cells) != ncol:
            col = header[len(cells)] if len(cells) < ncol else f"#{len(cells)} (beyond the header)"
            raise _err(file, r, col, f"the row has {len(cells)} cells, the header has {ncol}")
        tid = cells[pos[0]].strip()
        if not tid:
            raise _err(file, r, "trajectory", "empty trajectory identifier")
        row_vals, row_empty = [], []
        for name, p in zip(expected[1:], pos[1:]):
            s = cells[p].strip()
            if not s:
                row_vals.append(math.nan)
                row_empty.append(True)
                continue
            row_vals.append(_parse_number(file, r, name, s))
            row_empty.append(False)
        ids.append(tid)
        rows.append(r)
        vals.append(row_vals)
        empty.append(row_empty)
    if not ids:
        raise UsageError(f"{file}: no data rows after the header (row {header_row})")
    V = np.array(vals, float)
    E = np.array(empty, bool)
    if E[:, 0].any():
        k = int(np.argmax(E[:, 0]))
        raise _err(file, rows[k], "t", "empty time; every row needs its t")
    return _Table(file, ids, np.array(rows), V[:, 0], V[:, 1:], E[:, 1:], units, {})


def _read_npz(path: Path, expected: list[str], plugin_units: dict[str, str]) -> _Table:
    import zipfile

    file = str(path)
    if not zipfile.is_zipfile(path):
        raise UsageError(f"{file}: not a readable .npz file (not a zip archive of arrays)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except ValueError:
        raise UsageError(f"{file}: an array holds Python objects (pickled data), which flatres never unpickles; "
                         "store numbers and text only") from None
    except (OSError, EOFError) as e:
        raise UsageError(f"{file}: not a readable .npz file ({e})") from None
    except Exception as e:  # noqa: BLE001 - zipfile.BadZipFile and friends: a damaged or foreign file
        raise UsageError(f"{file}: not a readable .npz file ({type(e).__name__}: {e})") from None
    cols = [k for k in arrays if not k.startswith("_")]
    if set(cols) == {"t", "x", "u", "meta"} or ("x" in cols and arrays["x"].ndim == 3):
        raise UsageError(f"{file}: a grid file (arrays t, x (N, T+1, n), u (N, T, m)) without column names, as "
                         "flatres 0.1.0 wrote; save it again with Dataset.save, which writes named columns")
    _check_columns(file, 0, cols, expected)
    M = None
    for c in expected:
        a = arrays[c]
        if a.ndim != 1:
            raise _err(file, 0, c, f"an array of shape {a.shape}; expected one value per row (1-D)")
        if M is None:
            M = a.size
        elif a.size != M:
            raise _err(file, min(a.size, M), c, f"{a.size} rows, the column 'trajectory' has {M}")
        if c != "trajectory" and np.issubdtype(a.dtype, np.complexfloating):
            k = int(np.argmax(a.imag != 0)) if np.any(a.imag != 0) else 0
            raise _err(file, k, c, f"complex values (type {a.dtype}, {a[k]!r} at row {k}); expected real numbers")
        if c != "trajectory" and not np.issubdtype(a.dtype, np.number):
            raise _err(file, 0, c, f"values of type {a.dtype}; expected numbers")
    if not M:
        raise UsageError(f"{file}: no data rows")
    units = {}
    if "_units" in arrays:
        try:
            units = {str(k): str(v) for k, v in json.loads(str(arrays["_units"])).items()}
        except (ValueError, AttributeError):
            raise UsageError(f"{file}: '_units' is not a JSON object {{column: unit}}") from None
        _check_units(file, 0, units, expected, plugin_units)
    meta = {}
    if "_meta" in arrays:
        try:
            meta = {"file_meta": json.loads(str(arrays["_meta"]))}
        except ValueError:
            meta = {}
    ids = [str(v) for v in arrays["trajectory"]]
    for k, s in enumerate(ids):
        if not s.strip():
            raise _err(file, k, "trajectory", "empty trajectory identifier")
    V = np.column_stack([np.asarray(arrays[c], float) for c in expected[1:]])
    return _Table(file, ids, np.arange(M), V[:, 0], V[:, 1:], np.isnan(V[:, 1:]), units, meta, ".npz")


# --------------------------------------------------------------------------- validation
def _fragments(k0: int, k1: int, bad_row: np.ndarray, bad_input: np.ndarray) -> list[tuple[int, int]]:
    """Pieces ``[a, b]`` (inclusive) of rows ``k0 … k1`` without rows in ``bad_row``, cut after rows in
    ``bad_input`` (their state is kept, the transition to the next row is not)."""
    out, a = [], None
    for k in range(k0, k1 + 1):
        if bad_row[k]:
            if a is not None:
                out.append((a, k - 1))
            a = None
            continue
        if a is None:
            a = k
        if bad_input[k] and k < k1:
            out.append((a, k))
            a = None
    if a is not None:
        out.append((a, k1))
    return out


def _validate(tab: _Table, state_names: list[str], input_names: list[str], nonfinite: str,
              gap_factor: float | None, min_samples: int) -> tuple[list[Trajectory], list[str]]:
    file, rows, t = tab.file, tab.rows, tab.t
    n_x = len(state_names)
    names = state_names + input_names
    X, U = tab.values[:, :n_x], tab.values[:, n_x:]
    M = t.size
    # contiguous groups of rows per trajectory identifier
    groups: list[tuple[str, int, int]] = []
    seen: dict[str, int] = {}  # identifier -> index of its group
    for k, tid in enumerate(tab.ids):
        if groups and groups[-1][0] == tid:
            groups[-1] = (tid, groups[-1][1], k)
            continue
        if tid in seen:
            end = groups[seen[tid]][2]
            raise _err(file, rows[k], "trajectory", f"trajectory {tid!r} appears again after other trajectories "
                                                    f"(its earlier rows end at row {rows[end]}); the rows of a "
                                                    "trajectory must be contiguous")
        seen[tid] = len(groups)
        groups.append((tid, k, k))
    last = np.zeros(M, bool)
    for _, _, b in groups:
        last[b] = True
    fin_t = np.isfinite(t)
    fin_x = np.isfinite(X)
    fin_u = np.isfinite(U) | last[:, None]  # the last row's input is never used
    bad_row = ~fin_t | ~fin_x.all(1)
    bad_input = ~fin_u.all(1)
    # the first problem of each kind, in file order
    for tid, a, b in groups:
        if b - a + 1 < min_samples:
            raise _err(file, rows[a], "trajectory",
                       f"trajectory {tid!r} has {b - a + 1} row{'s' if b > a else ''} (rows {rows[a]}–{rows[b]}); "
                       f"the residual targets need at least {min_samples} rows per trajectory")
        for k in range(a, b + 1):
            if nonfinite == "refuse" and (bad_row[k] or bad_input[k]):
                if not fin_t[k]:
                    col, what = "t", f"is {float(t[k])!r}"
                else:
                    j = int(np.argmax(~np.concatenate([fin_x[k], fin_u[k]])))
                    col = names[j]
                    what = "is empty" if tab.empty[k, j] and tab.kind == ".csv" else f"is {float(tab.values[k, j])!r}"
                hint = (" (only the last row of a trajectory may leave its input empty)" if col in input_names
                        else "")
                raise _err(file, rows[k], col, f"{what}{hint}; non-finite values are refused (load with "
                                               "nonfinite='drop', --nonfinite drop, to drop such rows, which splits "
                                               "the trajectory there)")
            if k > a and fin_t[k] and fin_t[k - 1] and not t[k] > t[k - 1]:
                raise _err(file, rows[k], "t", f"t = {float(t[k])!r} does not increase from the previous row's t = "
                                               f"{float(t[k - 1])!r} (row {rows[k - 1]}) within trajectory {tid!r}")
    # magnitudes: a value whose square overflows float64 makes the squared-error loss infinite
    cells = np.column_stack([t, X, np.where(last[:, None], 0.0, U)])
    big = np.isfinite(cells) & (np.abs(cells) >= MAX_MAGNITUDE)
    if big.any():
        k, j = (int(v) for v in np.argwhere(big)[0])
        col = "t" if j == 0 else names[j - 1]
        raise _err(file, rows[k], col, f"{float(cells[k, j])!r} is too large: its square overflows float64 (the "
                                       f"squared error of the training loss); values must stay below "
                                       f"{MAX_MAGNITUDE:.3g} in magnitude")
    # pieces: drop non-finite rows, split at gaps
    pieces: list[tuple[str, int, int]] = []
    n_dropped = int(bad_row.sum())
    n_cut = int((bad_input & ~bad_row).sum())
    for tid, a, b in groups:
        for p, q in _fragments(a, b, bad_row, bad_input):
            pieces.append((tid, p, q))
    steps = np.concatenate([np.diff(t[p : q + 1]) for _, p, q in pieces]) if pieces else np.array([])
    notes: list[str] = []
    if n_dropped or n_cut:
        first = int(np.argmax(bad_row | bad_input))
        notes.append(f"{n_dropped} row(s) with a non-finite time or state dropped and {n_cut} non-finite input(s) "
                     f"cut (first at row {rows[first]}); their trajectories are split there")
    if gap_factor is not None and steps.size:
        med = float(np.median(steps))
        split: list[tuple[str, int, int]] = []
        n_gaps, first_gap = 0, None
        for tid, p, q in pieces:
            d = np.diff(t[p : q + 1])
            cuts = np.flatnonzero(d > gap_factor * med)
            start = p
            for c in cuts:
                split.append((tid, start, p + int(c)))
                start = p + int(c) + 1
                n_gaps += 1
                if first_gap is None:
                    first_gap = (p + int(c) + 1, float(d[c]))
            split.append((tid, start, q))
        if n_gaps:
            notes.append(f"{n_gaps} step(s) longer than {gap_factor:g} × the median step {med:.4g} s split their "
                         f"trajectories (first at row {rows[first_gap[0]]}, column t: a step of {first_gap[1]:.4g} s)")
        pieces = split
    keep = [(tid, p, q) for tid, p, q in pieces if q - p + 1 >= min_samples]
    if len(keep) < len(pieces):
        short = [(tid, p, q) for tid, p, q in pieces if q - p + 1 < min_samples]
        notes.append(f"{len(short)} piece(s) shorter than the {min_samples} rows the targets need dropped (first: "
                     f"rows {rows[short[0][1]]}–{rows[short[0][2]]} of trajectory {short[0][0]!r})")
    if not keep:
        raise UsageError(f"{file}: no trajectory of at least {min_samples} rows remains"
                         + (f" ({'; '.join(notes)})" if notes else ""))
    count: dict[str, int] = {}
    for tid, _, _ in pieces:
        count[tid] = count.get(tid, 0) + 1
    out, part = [], {}
    for tid, p, q in keep:
        part[tid] = part.get(tid, 0) + 1
        name = tid if count[tid] == 1 else f"{tid}#{part[tid]}"
        out.append(Trajectory(t[p : q + 1], X[p : q + 1], U[p:q], name=name, source=file, rows=rows[p : q + 1]))
    return out, notes
