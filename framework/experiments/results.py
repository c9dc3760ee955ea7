"""The contents of ``open_loop.json`` (Section 6.1, Table 1), as pydantic models shared by the experiment that
writes them (:mod:`flatres.experiments.reproduce`) and the reports that read them
(:mod:`flatres.experiments.report`)."""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, BeforeValidator, PlainSerializer

from .. import __version__
from ..acceptance import Acceptance
from ..config import ExperimentConfig


def _nan_from_null(v):
    return math.nan if v is None else v


def _null_from_nonfinite(v: float):
    return v if math.isfinite(v) else None


#: an error of Section 6 that may be non-finite (a rollout that diverged): a float in Python, ``null`` in the
#: results' JSON (which has no NaN), read back as NaN
Measure = Annotated[float, BeforeValidator(_nan_from_null), PlainSerializer(_null_from_nonfinite, when_used="json")]


class OpenLoopRow(BaseModel):
    """One (reference, model) cell of Table 1: error ``e`` in flat-output units (metres for quad2d)."""

    reference: str
    model: Literal["nominal", "true", "learned"]
    error_mean: Measure
    error_std: Measure
    n_seeds: int
    errors: list[Measure]
    saturations: int
    #: where the reference leaves the learned model's training data (learned rows): the largest fraction of the
    #: time over seeds, the earliest time, and the block input that left first
    ood_fraction: float | None = None
    ood_first_t: float | None = None
    ood_where: str | None = None
    #: the horizon (s) of ``error_mean`` (``OpenLoopConfig.horizon``) and the errors (per seed) at further horizons
    horizon_s: float | None = None
    errors_at: dict[str, list[Measure]] = {}


class OpenLoopResults(BaseModel):
    """Contents of ``open_loop.json``."""

    system: str
    part: Literal["open-loop"] = "open-loop"
    config: ExperimentConfig
    seeds: list[int]
    flat_output: list[str]
    flat_output_units: list[str]
    rows: list[OpenLoopRow]
    train_time_s: list[float]
    command: str
    flatres_version: str = __version__
    #: settings in which this run differs from its named protocol (then no paper figures are printed)
    protocol_differences: list[str] = []
    failures: list[str] = []
    #: how the horizon of the errors was chosen, the true plant's RK4 sub-steps, and the learned models' acceptance
    horizon_rule: str = ""
    plant_substeps: dict[str, int] = {}
    acceptance: list[Acceptance] = []
    #: the true plant: "casadi" or an external plant's description; why there are no ``true`` rows (or "")
    plant: str = "casadi"
    true_rows_absent: str = ""
