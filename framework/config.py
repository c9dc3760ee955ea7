"""Configuration schemas (pydantic v2) of experiments, data, training and open-loop evaluation."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .errors import UsageError

#: RK4 sub-steps of the true plant per step: a whole number >= 1, or "auto" (from the plant's stiffness)
Substeps = Annotated[int, Field(ge=1)] | Literal["auto"]


#: the largest seed flatres takes: numpy's legacy and torch's seeding both take 0 … 2**32 − 1 without loss
MAX_SEED = 2**32 - 1


def check_seed(seed) -> int:
    """A seed of the trainer or the sampling: a whole number 0 … :data:`flatres.config.MAX_SEED`, what numpy's and
    torch's seeding take (a larger one is refused before any work)."""
    import numbers

    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or not 0 <= int(seed) <= MAX_SEED:
        raise UsageError(f"seed {seed!r}: expected a whole number 0 … {MAX_SEED} (what numpy and torch take)")
    return int(seed)


def _is_model(ann) -> bool:
    return isinstance(ann, type) and issubclass(ann, BaseModel)


def strict_numbers(value, ann, where: str = "") -> None:
    """Refuse a boolean or a text where the annotation ``ann`` expects a number (``int``, ``float``, inside lists,
    tuples, dict values and optional unions): pydantic's lax mode reads ``true`` as 1 and ``"1_0"`` as 10 (Python's
    ``float()`` takes digit underscores), which would change a setting silently.  Raises ``ValueError``
    ``WHERE: expected a number, got …``; numbers themselves are left to the field's own validation."""
    import types
    import typing

    origin = typing.get_origin(ann)
    if origin is typing.Annotated:
        return strict_numbers(value, typing.get_args(ann)[0], where)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(ann)
        if value is None and type(None) in args:
            return
        for a in args:  # a text or a boolean that the union takes as it is
            if a is str and isinstance(value, str) or a is bool and isinstance(value, bool):
                return
            if typing.get_origin(a) is typing.Literal and value in typing.get_args(a):
                return
        numeric = [a for a in args if a not in (type(None), str) and typing.get_origin(a) is not typing.Literal]
        if len(numeric) == 1:
            strict_numbers(value, numeric[0], where)
        return
    if ann in (int, float):
        kind = "a whole number" if ann is int else "a number"
        at = f"{where}: " if where else ""
        if isinstance(value, bool):
            raise ValueError(f"{at}expected {kind}, got {str(value).lower()} (a boolean)")
        if isinstance(value, str):
            hint = " (digit separators '_' are not read in a number: write the digits alone)" if "_" in value else ""
            raise ValueError(f"{at}expected {kind}, got the text {value!r}{hint}")
        return
    args = typing.get_args(ann)
    if origin is list and args and isinstance(value, (list, tuple)):
        for k, v in enumerate(value):
            strict_numbers(v, args[0], f"{where}.{k}" if where else f"entry {k}")
    elif origin is tuple and args and isinstance(value, (list, tuple)):
        items = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else list(args)
        for k, (v, a) in enumerate(zip(value, items)):
            strict_numbers(v, a, f"{where}.{k}" if where else f"entry {k}")
    elif origin is dict and len(args) == 2 and isinstance(value, dict):
        for k, v in value.items():
            strict_numbers(v, args[1], f"{where}.{k}" if where else str(k))


class _Strict(BaseModel):
    """Unknown keys are refused; numbers are finite (no NaN, no infinity) and never read from a boolean or a text
    (:func:`strict_numbers`)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _numbers(cls, v, info):
        f = cls.model_fields.get(info.field_name)
        if f is not None and not _is_model(f.annotation):
            strict_numbers(v, f.annotation)
        return v


class DataConfig(_Strict):
    """Data collection (the paper's Appendix): ``n_trajectories`` of ``duration`` s sampled every ``dt`` s
    on the plant, ``x(0) ~ U[x0_low, x0_high]``, a fresh ``u ~ U[u_low, u_high]`` held over each step.
    ``measurement_noise``: standard deviation of white noise added to every *recorded* plant state (the
    simulation itself is exact), the recorded data a sensor would give."""

    n_trajectories: int = Field(gt=0)
    duration: float = Field(gt=0)
    dt: float = Field(0.01, gt=0)
    x0_low: list[float]
    x0_high: list[float]
    u_low: list[float]
    u_high: list[float]
    measurement_noise: float = Field(0.0, ge=0)
    #: RK4 steps of the true plant per sampling step: "auto" chooses them from its local stiffness
    #: (:func:`flatres.integration.choose_substeps`; 1 for a non-stiff plant), a number is checked
    plant_substeps: Substeps = "auto"
    #: "box": u ~ U[u_low, u_high]; "hold": u = u_hold(x_k) + U[u_low, u_high] around the nominal input that holds
    #: the state still (:func:`flatres.simulate.holding_input`; an arm's gravity compensation)
    inputs: Literal["box", "hold"] = "box"

    @property
    def n_steps(self) -> int:
        """Number of sampling steps ``duration / dt`` per trajectory (the paper's T − 1)."""
        n = round(self.duration / self.dt)
        if n < 1 or abs(n * self.dt - self.duration) > 1e-9 * max(1.0, self.duration):
            raise ValueError(f"duration {self.duration} s is not a whole number of steps of {self.dt} s")
        return n

    @model_validator(mode="after")
    def _boxes(self) -> "DataConfig":
        for name, lo, hi in (("x0", self.x0_low, self.x0_high), ("u", self.u_low, self.u_high)):
            if len(lo) != len(hi):
                raise ValueError(f"{name}_low has {len(lo)} entries but {name}_high has {len(hi)}")
            bad = [i for i, (a, b) in enumerate(zip(lo, hi)) if a > b]
            if bad:
                raise ValueError(f"{name}_low > {name}_high at entries {bad}: {[lo[i] for i in bad]} > "
                                 f"{[hi[i] for i in bad]}")
        self.n_steps  # noqa: B018 - validates duration / dt
        return self


class SmoothingConfig(_Strict):
    """Smoothing of recorded data before the finite difference of the residual targets (Section 5).

    ``method``: ``"none"`` (the paper's finite difference), ``"savgol"`` (Savitzky–Golay: a local
    least-squares polynomial of degree ``order`` over ``window`` samples, on the actual times) or
    ``"spline"`` (a cubic smoothing spline, penalty ``lam``, chosen by generalised cross-validation
    when ``None``).  What is smoothed is in :func:`flatres.train.residual_targets`.
    """

    method: Literal["none", "savgol", "spline"] = "none"
    window: int = Field(15, ge=3)
    order: int = Field(2, ge=1)
    lam: float | None = Field(None, gt=0)

    @model_validator(mode="after")
    def _window(self) -> "SmoothingConfig":
        if self.window % 2 != 1:
            raise ValueError(f"smoothing window must be odd (a centred window of samples), got {self.window}")
        if not self.order < self.window:
            raise ValueError(f"smoothing order {self.order} must be below the window {self.window}")
        return self


class TrainConfig(_Strict):
    """The shared trainer (Section 5, eq. ``loss-fn``): Adam on the squared residual error.

    ``targets``: ``"euler"`` is the paper's one-step finite difference
    ``(x_{k+1} − x_k)/dt − f̄(x_k, u_k)``; ``"rk4"`` is the published implementation's
    ``(x_{k+1} − RK4_f̄(x_k, u_k))/dt``, which removes the discretisation bias of the
    nominal part.
    The loss is eq. ``loss-fn`` with each output dimension divided by its standard
    deviation on the training set (``normalise=True``): the same minimiser for an
    exact fit, and a loss of order one, which Adam needs — on the raw scale (targets of
    order 1e-2 m/s²) the gradients fall to the size of Adam's ε and the fit stalls at a
    relative error of about 1e-2 (measured on the quadrotor: raw-scale MSE 7.7e-6 vs
    3e-8 with the normalised loss, clean targets, same 20 epochs).  ``loss="raw"`` keeps the
    raw scale, as the published implementation does, to reproduce its figures.
    ``smoothing`` (:class:`SmoothingConfig`) smooths recorded data before the finite difference.
    """

    #: widths of the hidden layers of each block's network (whole numbers >= 1; the commands refuse a network
    #: whose parameters and optimiser state would exceed ``--memory-budget``: :func:`flatres.budget.estimate_network`)
    hidden: list[int] = [32]
    activation: str = "gelu"
    lr: float = Field(4e-3, gt=0)
    #: Adam's L2 coefficient, 0 … 1: the (normalised) loss is of order one, a larger decay only drives the weights to 0
    #: (and a huge one overflows the gradient)
    weight_decay: float = Field(3e-6, ge=0)
    batch_size: int = Field(128, gt=0)
    epochs: int = Field(20, gt=0)
    #: the fraction of the transitions held out for the validation loss, 0 <= val_fraction < 1; with 0 there is no
    #: validation: training uses every transition and the report's ``val_loss`` entries are ``None`` (``null`` in
    #: JSON), never NaN.  With a positive fraction the data must give at least one validation transition
    #: (:func:`flatres.train.min_transitions`)
    val_fraction: float = Field(0.2, ge=0, lt=1)
    targets: Literal["euler", "rk4"] = "euler"
    #: the state a step's target is paired with: "start" (x_k, the paper's) or "midpoint" ((x_k + x_{k+1})/2,
    #: which removes the O(dt) bias of a finite difference: :func:`flatres.train.residual_targets`)
    targets_at: Literal["start", "midpoint"] = "start"
    dtype: Literal["float32", "float64"] = "float32"
    normalise: bool = True
    loss: Literal["normalised", "raw"] = "normalised"
    #: angle inputs (``PureFeedbackSystem.periodic``) enter learned blocks as (cos, sin) features
    periodic_features: bool = True
    #: model acceptance (:mod:`flatres.acceptance`): held-out trajectories (None: a tenth of the data's, at
    #: least 20) and the largest accepted ratio of the learned to the nominal one-step error on them
    held_out_trajectories: int | None = Field(None, gt=0)
    accept_ratio: float = Field(1.0, gt=0)
    #: smoothing before differentiating (recorded, noisy data); ``"savgol"`` alone stands for ``{method: savgol}``
    smoothing: SmoothingConfig = SmoothingConfig()
    #: images of every training trajectory under random elements of the system's symmetries
    #: (``PureFeedbackSystem.symmetries``, :func:`flatres.symmetry.augment`) added to the data before the targets;
    #: 0: none.  A system without symmetries refuses a positive value
    augment: int = Field(0, ge=0, le=100)

    @field_validator("smoothing", mode="before")
    @classmethod
    def _smoothing_name(cls, v):
        return {"method": v} if isinstance(v, str) else v

    @field_validator("hidden")
    @classmethod
    def _hidden(cls, v: list[int]) -> list[int]:
        if not v or any(h < 1 for h in v):
            raise ValueError(f"hidden must list at least one positive layer width, got {v}")
        return v

    @field_validator("weight_decay")
    @classmethod
    def _weight_decay(cls, v: float) -> float:
        if v > 1:
            raise ValueError(f"weight_decay must be between 0 and 1 (Adam's L2 coefficient on a loss of order one), "
                             f"got {v:g}")
        return v


class OpenLoopConfig(_Strict):
    """Open-loop evaluation (Section 6.1): RK4 step ``dt`` of the rollout on the true dynamics;
    ``true_tolerance``: largest error (flat-output units) accepted for the true residual's map,
    whose open loop is exact up to the integration error (Theorem 3); above it the run fails.

    ``horizon``: over how long the error ``e`` is averaged: ``"reference"`` (the reference's duration,
    the paper's protocol) or ``"growth"`` for a plant without open-loop stability — the first time at
    which the true plant's linearisation along the reference amplifies an initial deviation by
    ``growth_limit`` (:func:`flatres.experiments.open_loop.growth_horizon`), at most the duration;
    ``horizons``: further horizons (s) at which the error is reported beside it; ``duration``: the open loop
    rolls out over the first ``duration`` s of each reference only (``None``: the whole reference), for a plant
    whose open loop leaves any meaningful region soon after (a quadrotor on a simulator that it cannot leave)."""

    dt: float = Field(0.01, gt=0)
    true_tolerance: float = Field(1e-6, gt=0)
    duration: float | None = Field(None, gt=0)
    plant_substeps: Substeps = "auto"
    horizon: Literal["reference", "growth"] = "reference"
    growth_limit: float = Field(2.0, gt=1)
    horizons: list[float] = []

    @field_validator("horizons")
    @classmethod
    def _horizons(cls, v: list[float]) -> list[float]:
        if any(not h > 0 for h in v):
            raise ValueError(f"horizons must be positive times in s, got {v}")
        return sorted(set(v))


class NMPCConfig(_Strict):
    """NMPC baseline (Section 6): ``horizon`` steps of ``dt`` s (each ``substeps`` RK4 steps), weights
    ``track`` on the sub-states ``x_1, x_2, …`` (one weight per tracked sub-state), ``R`` on the raw
    plant input, ``terminal`` on the flat output at the end of the horizon; IPOPT ``tol``, ``max_iter``
    and initial barrier parameter ``mu_init`` (small, for warm starts).

    How the solver is built (:class:`flatres.control.nmpc.NMPC`): ``hessian`` — IPOPT's ``"exact"`` Hessian of
    the Lagrangian (second derivatives through the model and the residual's twin), the ``"gauss-newton"``
    one of the least-squares cost (first derivatives only), or ``"limited-memory"`` (L-BFGS); ``jit`` — compile
    the stage Function and its derivatives to C (``"on"``), interpret them (``"off"``), or ``"auto"``: compile
    when the expressions to compile are at most ``jit_max_size`` SX instructions, with ``-O0`` above
    :data:`flatres.control.nmpc.JIT_FULL_OPT_MAX` of them, so that the C build stays bounded;
    ``jit_opt_level``: the C compiler's ``-O`` level (``"on"``, and ``"auto"`` for small expressions).

    ``solver``: IPOPT's interior point (``"ipopt"``, the default), Fatrop's structure-exploiting interior point
    for optimal control (``"fatrop"``), or a real-time iteration (``"sqp-rti"``: one SQP step per update, one QP
    warm-started from the shifted plan); ``"fatrop"`` needs ``hessian = "exact"``, ``"sqp-rti"`` ``"exact"`` or
    ``"gauss-newton"``."""

    horizon: int = Field(20, gt=0)
    dt: float = Field(0.01, gt=0)
    substeps: int = Field(1, gt=0)
    track: list[float] = [1.0]
    R: float = Field(1e-3, ge=0)
    terminal: float = Field(0.0, ge=0)
    max_iter: int = Field(100, gt=0)
    tol: float = Field(1e-6, gt=0)
    mu_init: float = Field(1e-6, gt=0)
    state_bounds: dict[str, tuple[float, float]] = {}
    hessian: Literal["exact", "gauss-newton", "limited-memory"] = "exact"
    jit: Literal["on", "off", "auto"] = "auto"
    jit_opt_level: int = Field(1, ge=0, le=3)
    jit_max_size: int = Field(2_000_000, gt=0)
    #: the input cost ``‖u − u_ref‖²_R`` relative to the flat feed-forward ``u_ref = Ψ̂(jet_ref)`` of the model the
    #: NMPC predicts with (``True``), or on the raw input ``‖u‖²_R`` as the paper's (``False``)
    input_reference: bool = False
    #: the first solve starts from the flat feed-forward trajectory ``x_ref = Φ̂(jet)`` (``"flat"``), or from the
    #: measured state and input held over the horizon (``"hold"``, the paper's)
    warm_start: Literal["hold", "flat"] = "hold"
    #: one weight per tracked coordinate (overrides ``track``'s per-sub-state weights), and one per input
    #: (overrides the scalar ``R``)
    state_weights: list[float] | None = None
    input_weights: list[float] | None = None
    #: the NLP solver (:class:`flatres.control.nmpc.NMPC`): ``"ipopt"``, ``"fatrop"`` or ``"sqp-rti"``
    solver: Literal["ipopt", "fatrop", "sqp-rti"] = "ipopt"

    @field_validator("track")
    @classmethod
    def _track(cls, v: list[float]) -> list[float]:
        if not v or any(w < 0 for w in v):
            raise ValueError(f"track needs at least one non-negative weight, got {v}")
        return v

    @model_validator(mode="after")
    def _solver_hessian(self) -> "NMPCConfig":
        if self.solver == "fatrop" and self.hessian != "exact":
            raise ValueError(f"solver = 'fatrop' needs hessian 'exact', got {self.hessian!r} (CasADi's Fatrop "
                             "interface takes no Hessian of its own and has no quasi-Newton one)")
        if self.solver == "sqp-rti" and self.hessian == "limited-memory":
            raise ValueError("solver = 'sqp-rti' needs hessian 'exact' or 'gauss-newton', got 'limited-memory' "
                             "(the real-time iteration's one step would start L-BFGS from the identity at every "
                             "update)")
        return self


class SensorFault(_Strict):
    """A fault injected into the closed loop's measurement (robustness tests): at control step ``step`` the
    plant state entry ``state`` (by name) reads ``value`` ("nan", "inf" or "-inf")."""

    step: int = Field(ge=0)
    state: str
    value: Literal["nan", "inf", "-inf"] = "nan"


class ClosedLoopConfig(_Strict):
    """Closed-loop tracking (Section 6.2): the flat controller's gains (exactly one of ``gains``
    ``k_0 … k_{r-1}``, ``continuous_poles``, ``controller_poles`` — discrete, on the chain discretised
    exactly at ``dt``), the observer's discrete poles, the flat-state source, noise standard deviations
    (per plant state and per plant input; empty for none) and the NMPC baseline."""

    dt: float = Field(0.01, gt=0)
    gains: list[float] | None = None
    continuous_poles: list[float] | None = None
    controller_poles: list[float] | None = None
    observer_poles: list[float] | None = None
    flat_state: Literal["observer", "forward-map"] = "observer"
    meas_noise_std: list[float] = []
    input_noise_std: list[float] = []
    nmpc: NMPCConfig = NMPCConfig()
    #: the strong NMPC baseline (row ``nmpc``; the paper's is ``nmpc-paper``): ``None`` derives it from the system
    #: in time units (:func:`flatres.control.nmpc.strong_config`)
    nmpc_strong: NMPCConfig | None = None
    backend: Literal["c", "buffer"] = "c"
    #: a non-finite measurement, reference or input: stop the run ("raise") or hold the last finite input
    on_nonfinite: Literal["raise", "hold"] = "raise"
    #: RK4 steps of the true plant per control period ("auto": from its stiffness along the references)
    plant_substeps: Substeps = "auto"
    sensor_faults: list[SensorFault] = []
    #: the flatness controller's design: ``"lqg"`` (sampled-data LQR gains and a Kalman filter from the noise
    #: model, :func:`flatres.control.design.lqg_design`; nothing to tune) or ``"paper"`` (the gains or poles
    #: above and the Luenberger observer, as the paper's Section 6).  With ``"paper"`` the rows ``flat-lqg``
    #: (learned) and the true model's ``flat-lqg`` add the LQG design beside it
    design: Literal["lqg", "paper"] = "lqg"
    #: the LQG design's bandwidth ω in rad/s (``None``: the largest that the inputs' headroom admits)
    bandwidth: float | None = Field(None, gt=0)
    #: the LQG design's largest bandwidth in rad/s (``None``: the sampled-data rule ``2π / (10 dt)``): for a plant
    #: with an actuator lag that the model does not have (RotorPy's motors), whose phase lag the chain cannot see
    bandwidth_max: float | None = Field(None, gt=0)
    #: the LQG design's Kalman-filter speed, a multiple of the bandwidth ω (the process-noise floor makes the
    #: filter at least this fast; ``None``: the one of :data:`flatres.control.design.ESTIMATOR_SPEEDS` with the
    #: smallest predicted spread).  The prediction holds the noise model only, not the model's error, which a
    #: faster filter rejects sooner
    estimator_speed: float | None = Field(None, gt=0)
    #: the computation delay in s between the measurement and the new input (simulated, and compensated by the
    #: LQG design); ``0 ≤ delay < dt``
    delay: float = Field(0.0, ge=0)
    #: also run the fast NMPC (row ``nmpc-fast``: the strong NMPC's problem with a real-time iteration)
    fast_nmpc: bool = True
    #: the LQG design's integral action on the flat output's error (``ν −= K_ι ∫ (y − y_ref) dt``, the LQR of the
    #: chain extended by the integral; frozen while the input is clipped): it rejects what a model error adds as a
    #: slowly varying disturbance
    integral: bool = True
    #: also run ``flat-mpc`` (the linear MPC on the flat chain, :mod:`flatres.control.flat_mpc`) on the NMPC's seeds
    flat_mpc: bool = True
    #: s: every closed loop flies each reference started from rest, accelerating to the reference's pace over this
    #: lead-in (:meth:`flatres.reference.Reference.from_rest`; the run is ``lead_in / 2`` longer), from the rest
    #: state at ``y_ref(0)``.  Where the real plant's state along the moving reference is unknown (an external
    #: plant), the start from rest is one that every model agrees on; ``None``: the reference as it is, started
    #: from its state under the true model's flat map (the nominal one's without a true residual)
    lead_in: float | None = Field(None, ge=0)

    @model_validator(mode="after")
    def _one_gain_source(self) -> "ClosedLoopConfig":
        n = sum(x is not None for x in (self.gains, self.continuous_poles, self.controller_poles))
        if self.design == "paper" and n != 1:
            raise ValueError("design 'paper': give exactly one of gains, continuous_poles or controller_poles")
        if n > 1:
            raise ValueError("give at most one of gains, continuous_poles or controller_poles")
        if self.design == "paper" and self.flat_state == "observer" and self.observer_poles is None:
            raise ValueError("flat_state 'observer' needs observer_poles")
        if self.delay >= self.dt:
            raise ValueError(f"delay = {self.delay:g} s: the computation delay must be shorter than dt = {self.dt:g} s")
        if any(s < 0 for s in self.meas_noise_std + self.input_noise_std):
            raise ValueError("noise standard deviations must be non-negative")
        return self


class ReferenceConfig(_Strict):
    """A reference trajectory by name with its parameters (a plugin turns it into a :class:`Reference`);
    ``duration`` defaults to one ``period``."""

    name: str
    period: float = Field(gt=0)
    duration: float | None = Field(None, gt=0)
    params: dict[str, float] = {}


class PaperFigure(_Strict):
    """A figure the paper reports, to print beside flatres' own."""

    reference: str
    model: str
    mean: float
    std: float | None = None
    source: str = "paper, Table 1"


class PlanningConfig(_Strict):
    """The planning experiment (``flatres reproduce SYSTEM --part planning``): ``pairs`` start/goal pairs drawn
    with ``seed`` — the start uniform in ``start_box`` (flat-output coordinates; empty: the middle half of the
    plugin's ``check_region``), the goal at a flat-output distance uniform in ``distance`` in a uniform random
    direction, both inside the region — each planned in ``duration`` s.  ``endpoint_state`` fixes further
    coordinates at both endpoints (the unicycle's speed), ``align`` names a heading coordinate set to the
    direction from start to goal; ``request`` overrides fields of the plan request (``flatres.planning``).  With
    ``within_data`` (the default) a pair is kept only when its unconstrained plan keeps the coordinates that the
    learned residual reads inside the data's sampling box ``data.x0_low … x0_high``, where the model was trained."""

    pairs: int = Field(10, gt=0)
    seed: int = Field(0, ge=0, le=MAX_SEED)
    duration: float = Field(3.0, gt=0)
    distance: tuple[float, float] = (0.5, 1.5)
    start_box: dict[str, tuple[float, float]] = {}
    endpoint_state: dict[str, float] = {}
    align: str | None = None
    request: dict[str, object] = {}
    #: draw only pairs whose unconstrained plan keeps the learned blocks' inputs inside the data's sampling box
    within_data: bool = True

    @model_validator(mode="after")
    def _ranges(self) -> "PlanningConfig":
        a, b = self.distance
        if not 0 < a <= b:
            raise ValueError(f"distance must be 0 < low <= high, got {self.distance}")
        return self


class CurvesConfig(_Strict):
    """The data and noise curves (``flatres reproduce SYSTEM --part curves``): the learned model's open-loop error
    (Section 6.1) over seeds against the number of training trajectories ``n_trajectories`` (the measurement noise
    and smoothing as configured), and against the measurement noise ``noise`` (``data.measurement_noise``: the std
    of white noise on every recorded plant state) with each smoothing method of ``smoothing``
    (``train.smoothing.method``; the configuration's ``data.n_trajectories``)."""

    n_trajectories: list[int] = [100, 300, 1000, 5000]
    noise: list[float] = [0.0, 1e-4, 1e-3]
    smoothing: list[Literal["none", "savgol", "spline"]] = ["none", "savgol"]

    @model_validator(mode="after")
    def _values(self) -> "CurvesConfig":
        for name, values in (("n_trajectories", self.n_trajectories), ("noise", self.noise),
                             ("smoothing", self.smoothing)):
            if not values:
                raise ValueError(f"curves.{name} needs at least one value")
            if len(set(values)) != len(values):
                raise ValueError(f"curves.{name} gives a value twice: {values}")
        if any(n < 1 for n in self.n_trajectories):
            raise ValueError(f"curves.n_trajectories must be positive, got {self.n_trajectories}")
        if any(not (s >= 0 and s != float("inf")) for s in self.noise):
            raise ValueError(f"curves.noise must be finite and non-negative (standard deviations), got {self.noise}")
        return self


class AdaptationConfig(_Strict):
    """The estimator of :mod:`flatres.adapt` (an extended Kalman filter on the last layer's ``θ``).

    * ``forgetting`` λ ∈ (0, 1]: ``P ← P / λ`` before every update (the memory is about ``dt / (1 − λ)`` s),
      applied only while ``trace P / λ`` stays at most ``trace P_0`` (the guard against wind-up when the data do
      not excite ``θ``);
    * ``initial_std``: the prior standard deviation of every entry of ``θ`` about ``θ_0``, relative to the rms of
      that block's trained last layer (``P_0`` diagonal); with the trace bound it is the estimator's gain;
    * ``bound``: the box ``|θ − θ_0| ≤ bound · rms(θ_0 of the block)`` onto which every update is projected;
    * ``bias_std``, ``bias_bound``: the same two for the last layer's biases ``b_L`` (``None``: as the weights);
    * ``noise_std``: the standard deviation of each measured plant state's one-step prediction error (measurement
      noise at both ends and what the model misses), one per plant state, or one for all; ``None`` derives it from
      the closed loop's measurement noise, ``√2 σ_meas``, with the floor ``noise_floor``;
    * ``smoothing``: the controller flies on ``θ̄``, ``θ̂`` through a first-order low-pass of this time constant, so
      that the flat map's feed-forward (which reads the residual's derivatives) does not move with every update's
      noise in ``θ̂``."""

    forgetting: float = Field(0.995, gt=0, le=1)
    initial_std: float = Field(2.0, gt=0)
    bound: float = Field(5.0, gt=0)
    noise_std: list[float] | None = None
    noise_floor: float = Field(1e-4, gt=0)
    #: the time constant (s) of the low-pass filter from the estimate θ̂ to the θ̄ that the flat map uses (0: θ̂)
    smoothing: float = Field(0.5, ge=0)
    #: the prior standard deviation of the last layer's biases ``b_L`` (same unit as ``initial_std``; None: it); a
    #: bias moves the block's output by a constant and leaves its derivatives, so it can be given more room
    bias_std: float | None = Field(None, gt=0)
    #: the box of the biases (same unit as ``bound``; None: ``bound``)
    bias_bound: float | None = Field(None, gt=0)


class DriftConfig(_Strict):
    """A true plant that drifts during a run (:class:`flatres.adapt.DriftingPlant`): the plant of the
    configuration with the parameters ``before`` until ``t_start``, with ``after`` from ``t_end``, the dynamics
    blended linearly in between (a step when ``t_end = t_start``; ``t_end = None``: the reference's end, a ramp over
    the run).  Both empty: no drift (the check that adaptation costs nothing when there is nothing to learn).  The
    tracking error "after the change" is measured from ``t_start``."""

    name: str = Field(min_length=1)
    before: dict[str, float | str] = {}
    after: dict[str, float | str] = {}
    t_start: float = Field(0.0, ge=0)
    t_end: float | None = None

    @model_validator(mode="after")
    def _times(self) -> "DriftConfig":
        if self.t_end is not None and self.t_end < self.t_start:
            raise ValueError(f"drift {self.name}: t_end = {self.t_end:g} s is before t_start = {self.t_start:g} s")
        return self


class AdaptationExperimentConfig(_Strict):
    """``flatres reproduce SYSTEM --part adaptation``: the closed loops of ``flat-learned`` (the static model),
    ``flat-adaptive`` (:mod:`flatres.adapt`) and the NMPC with the static model under each drift, on ``references``
    (empty: all of the configuration's)."""

    estimator: AdaptationConfig = AdaptationConfig()
    drifts: list[DriftConfig]
    references: list[str] = []
    #: also fly ``flat-adaptive`` in the closed-loop part, on the configuration's own plant (a row of
    #: ``closed_loop.json`` beside ``flat-learned`` and the NMPC; its C build adds some 20 s per seed)
    closed_loop_row: bool = False

    @field_validator("drifts")
    @classmethod
    def _unique(cls, v: list[DriftConfig]) -> list[DriftConfig]:
        names = [d.name for d in v]
        if not v or len(set(names)) != len(names):
            raise ValueError(f"expected at least one drift, each with its own name; got {names}")
        return v


class ExperimentConfig(_Strict):
    """One named configuration of a system's experiment (for quad2d: ``paper``, the published implementation's
    settings, and ``paper-text``, the paper's text)."""

    system: str
    name: str
    description: str = ""
    params: dict[str, float | str] = {}
    residual: dict[int, list[int]]
    data: DataConfig
    train: TrainConfig = TrainConfig()
    open_loop: OpenLoopConfig = OpenLoopConfig()
    closed_loop: ClosedLoopConfig | None = None
    #: the reference trajectories of the evaluations (Section 6), at least one
    references: list[ReferenceConfig]
    planning: PlanningConfig = PlanningConfig()
    curves: CurvesConfig = CurvesConfig()
    paper_figures: list[PaperFigure] = []
    #: named conditions of an external plant (:class:`flatres.plant.ExternalPlant`, for example a wind): the open
    #: and closed loops run every reference under the plant's defaults and again under each of these, their rows
    #: labelled ``REFERENCE+NAME``; empty: the defaults only
    plant_conditions: dict[str, dict[str, float | str | bool | list[float]]] = {}
    #: the drift scenarios of ``--part adaptation`` (:class:`AdaptationExperimentConfig`); None: the part is refused
    adaptation: AdaptationExperimentConfig | None = None
    #: the parts that ``flatres reproduce SYSTEM --part all`` runs, in this order
    all_parts: list[Literal["open-loop", "closed-loop", "baselines"]] = ["open-loop", "closed-loop"]

    @field_validator("plant_conditions")
    @classmethod
    def _condition_names(cls, v: dict) -> dict:
        for name in v:
            if not name or "+" in name or name != name.strip():
                raise ValueError(f"plant condition name {name!r}: expected a non-empty name without '+' or spaces "
                                 "around it (rows are labelled REFERENCE+NAME)")
        return v

    @field_validator("references")
    @classmethod
    def _some_reference(cls, v: list[ReferenceConfig]) -> list[ReferenceConfig]:
        if not v:
            raise ValueError("at least one reference is needed (the evaluations of Section 6 track it), got none")
        return v


# --------------------------------------------------------------------------- dotted overrides
def _parse_value(text: str):
    """A ``--set`` value: JSON when it parses (numbers, true/false, null, lists, objects), else the string.

    A string is never read as a number afterwards (:func:`strict_numbers`): ``--set train.lr=1_0`` is refused
    (JSON numbers have no digit separators), and ``Infinity``/``NaN`` are refused by the finite-number check."""
    import json

    try:
        return json.loads(text)
    except ValueError:
        return text


def _free_keys(model_cls, path: list[str]) -> bool:
    """Whether the dict at ``path`` inside ``model_cls`` takes keys of the user's choosing (a ``dict`` field)."""
    import types
    import typing

    cls = model_cls
    for i, key in enumerate(path):
        if cls is None or not (isinstance(cls, type) and issubclass(cls, BaseModel)):
            return False
        f = cls.model_fields.get(key)
        if f is None:
            return False
        ann = f.annotation
        is_union = typing.get_origin(ann) in (typing.Union, types.UnionType)
        args = [a for a in typing.get_args(ann) if a is not type(None)] if is_union else [ann]
        nxt = None
        for a in args:
            origin = typing.get_origin(a) or a
            if origin is dict:
                if i == len(path) - 1:
                    return True
                return False
            if origin is list:
                inner = typing.get_args(a)
                nxt = inner[0] if inner else None  # list indices are not in the walked path
            elif isinstance(a, type) and issubclass(a, BaseModel):
                nxt = a
        cls = nxt
    return False


def with_overrides(config: BaseModel, overrides: dict[str, object]) -> BaseModel:
    """The configuration with each dotted key replaced (``{"train.lr": 1e-3, "references.1.period": 5}``),
    validated again by its pydantic model; an unknown key is refused with its dotted path."""
    data = config.model_dump(mode="json")
    cls = type(config)
    for key, value in overrides.items():
        parts = key.split(".")
        if not all(parts):
            raise ValueError(f"--set {key}: empty part in the dotted key")
        node = data
        walked: list[str] = []
        for depth, part in enumerate(parts):
            last = depth == len(parts) - 1
            where = ".".join(parts[:depth]) or "the configuration"
            if isinstance(node, list):
                if not part.lstrip("-").isascii() or not part.lstrip("-").isdigit():  # int() reads 1_0 and ١ too
                    raise ValueError(f"--set {key}: {where} is a list; expected an index, got {part!r}")
                idx = int(part)
                if not -len(node) <= idx < len(node):
                    raise ValueError(f"--set {key}: {where} has {len(node)} entries, no index {idx}")
                if last:
                    node[idx] = value
                else:
                    node = node[idx]
                continue
            if not isinstance(node, dict):
                raise ValueError(f"--set {key}: {where} is a value, not a section")
            if part not in node and not _free_keys(cls, walked):
                known = ", ".join(sorted(node)) or "none"
                raise ValueError(f"--set {key}: unknown key {'.'.join(parts[: depth + 1])!r}; keys of {where}: {known}")
            walked.append(part)
            if last:
                node[part] = value
            else:
                if node.get(part) is None:
                    raise ValueError(f"--set {key}: {'.'.join(parts[: depth + 1])} is not set in this configuration")
                node = node[part]
    return cls.model_validate(data)


# --------------------------------------------------------------------------- configuration files
def _strip_none(obj):
    """TOML has no null: drop ``None`` entries (every such field defaults to ``None``)."""
    if isinstance(obj, dict):
        return {k: _strip_none(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list):
        return [_strip_none(v) for v in obj]
    return obj


def config_to_toml(config: BaseModel) -> str:
    """The resolved configuration as TOML (``flatres config show``); reading it back gives the same configuration."""
    import tomli_w

    data = _strip_none(config.model_dump(mode="json"))
    head = (f"# flatres configuration of system {data.get('system')!r}, named {data.get('name')!r}\n"
            "# use it with: flatres … --config-file FILE.toml (unknown keys are refused)\n")
    return head + tomli_w.dumps(data)


def config_from_text(text: str, model_cls: type[BaseModel], source: str = "<text>") -> BaseModel:
    """Parse a TOML (or JSON, when it starts with ``{``) configuration and validate it with ``model_cls``.

    Numbers are what the format says: TOML's own digit separators (``epochs = 1_000``) are TOML syntax and give the
    number 1000; a text (``lr = "1_0"``) or a boolean where a number is expected is refused (:func:`strict_numbers`),
    and so are NaN and infinities."""
    import json
    import tomllib

    stripped = text.lstrip()
    try:
        data = json.loads(text) if stripped.startswith("{") else tomllib.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"{source}: not valid TOML or JSON ({e})") from None
    return model_cls.model_validate(data)


# --------------------------------------------------------------------------- comparability with a named protocol
#: the parts of a configuration that make its results comparable with the figures of its named protocol
PROTOCOL_KEYS = ("params", "residual", "data", "train", "open_loop", "closed_loop", "references")


def _diff(a, b, path: str, out: list[str], limit: int) -> None:
    if len(out) >= limit:
        return
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            _diff(a.get(k), b.get(k), f"{path}.{k}" if path else str(k), out, limit)
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b) and any(
            isinstance(x, (dict, list)) for x in a + b):
        for i, (x, y) in enumerate(zip(a, b)):
            _diff(x, y, f"{path}.{i}", out, limit)
    elif a != b:
        def short(v):
            t = repr(v)
            return t if len(t) <= 24 else t[:21] + "…"

        out.append(f"{path} ({short(b)} → {short(a)})")


def protocol_differences(config: BaseModel, protocol: BaseModel | None, limit: int = 8) -> list[str]:
    """The settings (dotted keys, ``protocol value → this value``) in which ``config`` differs from the named
    ``protocol`` it carries the figures of (its ``paper_figures``); ``["not a named configuration"]`` without one."""
    if protocol is None:
        return [f"configuration {getattr(config, 'name', '?')!r} is not one of the system's named configurations"]
    a = config.model_dump(mode="json")
    b = protocol.model_dump(mode="json")
    out: list[str] = []
    for key in PROTOCOL_KEYS:
        _diff(a.get(key), b.get(key), key, out, limit)
    return out


def named_protocol(plugin, name: str) -> BaseModel | None:
    """The plugin's named configuration ``name`` (with its typed parameters), or ``None`` when it has none: the
    protocol a run's figures are compared with (:func:`protocol_differences`)."""
    try:
        return plugin.config(name)
    except KeyError:
        return None
