"""Unicycle, dynamically extended once, with rolling resistance and a heading drift (m = 2, r = 2).

Pure-feedback form (the paper's Assumption 1, eq. ``flat-PFF``) with the speed extended once:

* ``x_1 = p = (p_x, p_y)``, ``x_2 = (v, θ)``, ``u = (a, ω)``;
* ``ṗ = f̄_1(p, (v, θ)) = v (cos θ, sin θ)``, ``(v̇, θ̇) = f̄_2(x_1, x_2, u) = (a, ω)``.

Regularity (Assumption 2): ``det D_{(v,θ)} f̄_1 = v`` and ``D_u f̄_2 = I``, so the model is flat
with flat output ``y = p`` wherever ``v ≠ 0``.  Inverse maps (Assumption 3, eq. ``defn-of-g``):
``h_1(p, ṗ) = (‖ṗ‖, atan2(ṗ_y, ṗ_x))``, valid for ``v > 0`` and ``θ ∈ (−π, π]``, and
``h_2(x_1, x_2, ẋ_2) = ẋ_2``.  ``‖ṗ‖`` is written ``sqrt(ṗ·ṗ + ε²)``, ``ε = 1e-6`` m/s, so that its
derivative exists at ``ṗ = 0`` (CasADi's norm_2 has a NaN derivative at zero); this
changes the speed by at most ``ε²/(2v)``
(``5e-13`` m/s at ``v = 1``).

The plant is the pure-feedback model itself: its plant view selects every coordinate (state
``(p_x, p_y, v, θ)``, input ``(a, ω)``) only to give the input limits ``|a| ≤ a_max``,
``|ω| ≤ omega_max``.

True residual (Definition 1, lower-triangular: ``Δ_1 = 0``, ``Δ_2`` reads ``p`` and ``(v, θ)``)::

    Δ_2(p, (v, θ)) = ( −R(v),  v κ(p) )
    R(v)  = μ_rr g tanh(v / v_s) + c_v v + c_d v sqrt(v² + ε²)          rolling resistance, m/s²
    κ(p)  = κ_0 + κ_1 exp(−‖p − p_c‖² / (2 σ²))                          heading drift, 1/m

* ``R`` is the longitudinal resistance of a wheeled robot divided by its mass: Coulomb rolling
  resistance ``μ_rr g`` (smoothed through zero speed over ``v_s``), a viscous term ``c_v v``
  (bearings, motor back-EMF losses) and a quadratic term ``c_d v |v|`` (air drag).  ``R`` is odd in
  ``v``, increasing, and ``−R(v) v < 0`` for ``v ≠ 0``: it always opposes the motion.
* The heading drift is a curvature bias: a yaw rate ``v κ(p)`` proportional to the speed (a
  wheel does not turn the vehicle at rest), with a constant part ``κ_0`` (a misaligned wheel /
  unequal wheel radii) and a patch of floor of width ``σ`` around ``p_c`` (a cross-slope or a
  carpet edge that pulls the robot to one side) adding ``κ_1``.

Default values (configuration ``default``): ``g = 9.81`` m/s², ``μ_rr = 0.015``, ``v_s = 0.05`` m/s,
``c_v = 0.05`` 1/s, ``c_d = 0.03`` 1/m; ``κ_0 = 0.03`` 1/m, ``κ_1 = 0.2`` 1/m,
``p_c = (0.5, 0.3)`` m, ``σ = 0.5`` m.  At the references' ``v ≈ 0.9`` m/s the resistance is about
0.22 m/s² and the yaw drift 0.03–0.21 rad/s.

References (configuration ``default``): the built-in lemniscate (``a = b = 1.2`` m, ``T = 8`` s) and the
built-in unit circle (``T = 7`` s), whose heading starts at ``π/2`` and turns through ``2π``.
``line`` (a straight line with a constant acceleration, :func:`line`) is there to show the
framework's reference admission: one whose speed comes within ``v_min`` of ``v = 0`` is refused,
naming the time where it happens.

Heading.  ``h_1`` returns ``θ`` on the branch ``(−π, π]`` of ``atan2``, while the plant integrates
a continuous ``θ``.  The system declares ``θ`` periodic (period ``2π``, ``PureFeedbackSystem.periodic``):
the framework unwraps ``Φ̂``'s heading along a reference onto the plant's branch, wraps heading
errors and costs, and learned blocks read ``θ`` through ``(cos θ, sin θ)``, so a learned ``Δ̂_2`` is
periodic in ``θ`` like ``f̄`` and the true ``Δ_2``.  The singular set ``v = 0`` is declared with the
margin ``v_min``.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
from pydantic import BaseModel, ConfigDict, NonNegativeFloat, PositiveFloat

from flatres.config import (
    ClosedLoopConfig,
    DataConfig,
    ExperimentConfig,
    NMPCConfig,
    PlanningConfig,
    ReferenceConfig,
    TrainConfig,
)
from flatres.plugins import SystemPlugin, hookimpl
from flatres.reference import Reference
from flatres.residual import AnalyticResidual, ResidualStructure
from flatres.system import PlantView, PureFeedbackSystem, SingularSet

#: ε of the smooth norm and the smooth absolute value, m/s (CasADi's norm_2 has a NaN derivative at zero)
NORM_EPS = 1e-6

#: parameters of the ``default`` configuration (units in the module docstring)
PARAMS: dict[str, float] = {
    "g": 9.81,
    "mu_rr": 0.015, "v_s": 0.05, "c_v": 0.05, "c_d": 0.03,              # rolling resistance R(v)
    "kappa_0": 0.03, "kappa_1": 0.2, "patch_x": 0.5, "patch_y": 0.3, "patch_sigma": 0.5,  # κ(p)
    "a_max": 4.0, "omega_max": 6.0,                                     # plant input limits
    "v_min": 0.1,                                                       # regularity margin of references
}


# --------------------------------------------------------------------------- smooth helpers
def smooth_norm(w, eps: float = NORM_EPS):
    """``sqrt(w·w + ε²)``: ``‖w‖`` with a derivative at ``w = 0`` (``norm_2``'s is NaN there), used in ``h_1``
    (Assumption 3)."""
    return ca.sqrt(ca.dot(w, w) + eps**2)


def rolling_resistance(v, params: dict) -> object:
    """``R(v) = μ_rr g tanh(v/v_s) + c_v v + c_d v sqrt(v² + ε²)``, the speed entry ``−R`` of ``Δ_2`` (Definition 1).

    Odd and increasing in ``v``, so ``−R(v)`` opposes the motion; smooth through ``v = 0``.
    Works on CasADi expressions and on numpy arrays.
    """
    mu, g, vs = float(params["mu_rr"]), float(params["g"]), float(params["v_s"])
    cv, cd = float(params["c_v"]), float(params["c_d"])
    if isinstance(v, (ca.SX, ca.MX, ca.DM)):
        return mu * g * ca.tanh(v / vs) + cv * v + cd * v * ca.sqrt(v**2 + NORM_EPS**2)
    v = np.asarray(v, float)
    return mu * g * np.tanh(v / vs) + cv * v + cd * v * np.sqrt(v**2 + NORM_EPS**2)


def drift_curvature(p, params: dict) -> object:
    """``κ(p) = κ_0 + κ_1 exp(−‖p − p_c‖²/(2σ²))`` (1/m): the heading drift ``θ̇ = v κ(p)`` of ``Δ_2`` (Definition 1).

    ``p`` is a CasADi 2-vector, or a numpy array of shape ``(..., 2)``.
    """
    k0, k1 = float(params["kappa_0"]), float(params["kappa_1"])
    cx, cy, s = float(params["patch_x"]), float(params["patch_y"]), float(params["patch_sigma"])
    if isinstance(p, (ca.SX, ca.MX, ca.DM)):
        d2 = (p[0] - cx) ** 2 + (p[1] - cy) ** 2
        return k0 + k1 * ca.exp(-d2 / (2 * s**2))
    p = np.asarray(p, float)
    d2 = (p[..., 0] - cx) ** 2 + (p[..., 1] - cy) ** 2
    return k0 + k1 * np.exp(-d2 / (2 * s**2))


# --------------------------------------------------------------------------- references
def line(period: float, v0: float = 1.0, accel: float = 0.0, heading: float = 0.0, x0: float = 0.0,
         y0: float = 0.0, duration: float | None = None) -> Reference:
    """Straight line ``p(t) = p_0 + (v_0 t + accel t²/2)(cos ψ, sin ψ)`` (a flat-output reference, Section 6).

    Its speed ``|v_0 + accel t|`` passes through zero at ``t = −v_0/accel`` when that lies in the
    reference's time span: such a reference is rejected by :func:`check_reference`.
    """
    c, s = math.cos(heading), math.sin(heading)

    def expr(t):
        d = v0 * t + 0.5 * accel * t**2
        return ca.vertcat(x0 + c * d, y0 + s * d)

    return Reference("line", 2, duration if duration is not None else period, expr,
                     f"straight line from ({x0}, {y0}) m, heading {heading} rad, v0 = {v0} m/s, "
                     f"acceleration {accel} m/s²")


# --------------------------------------------------------------------------- configurations
#: data: initial plant state box (p_x, p_y, v, θ) and the input box (a, ω) sampled at every step;
#: θ over one period (learned blocks read it through (cos θ, sin θ), module docstring)
X0_LOW = [-1.6, -1.6, 0.4, -math.pi]
X0_HIGH = [1.6, 1.6, 1.5, math.pi]
U_LOW = [-1.0, -2.5]
U_HIGH = [1.0, 2.5]


#: closed loop (Section 6.2), 100 Hz: continuous poles of each axis of the chain ÿ = ν (k_0 = 120 s⁻²,
#: k_1 = 22 s⁻¹); discrete observer poles of the 2-state chain (it measures y and ẏ = f̄_1 + Δ̂_1)
CONTROLLER_POLES = [-10.0, -12.0]
OBSERVER_POLES = [0.3, 0.35]
#: noise std: measurement of (p_x, p_y, v, θ) — motion capture 1 mm, wheel odometry 5 mm/s, heading
#: 5 mrad — and actuation of (a, ω): 0.02 m/s², 0.02 rad/s, white at the 100 Hz control rate
NOISE = {"meas_noise_std": [1e-3, 1e-3, 5e-3, 5e-3], "input_noise_std": [2e-2, 2e-2]}


def _default_config() -> ExperimentConfig:
    return ExperimentConfig(
        system="unicycle",
        name="default",
        description=(
            "unicycle dynamically extended once (x_1 = p, x_2 = (v, θ), u = (a, ω)); true residual: rolling "
            "resistance −R(v) on v̇ and a heading drift v κ(p) on θ̇ (see the plugin's docstring); learned: "
            "Δ̂_2(p, (cos θ, sin θ, v)); references: lemniscate and circle"),
        params=dict(PARAMS),
        residual={2: [1, 2]},
        data=DataConfig(n_trajectories=3000, duration=0.5, dt=0.01, x0_low=X0_LOW, x0_high=X0_HIGH,
                        u_low=U_LOW, u_high=U_HIGH),
        train=TrainConfig(hidden=[32], activation="gelu", lr=4e-3, weight_decay=3e-6, batch_size=128,
                          epochs=20, val_fraction=0.2, targets="rk4"),
        references=[ReferenceConfig(name="lemniscate", period=8.0, params={"a": 1.2, "b": 1.2}),
                    ReferenceConfig(name="circle", period=7.0)],
        # planning: state to state at 1 m/s, heading along the displacement (the unicycle is not flat at rest)
        planning=PlanningConfig(pairs=5, duration=4.0, distance=(1.0, 2.0), endpoint_state={"v": 1.0},
                                align="theta"),
        closed_loop=ClosedLoopConfig(
            dt=0.01,
            continuous_poles=list(CONTROLLER_POLES),
            observer_poles=list(OBSERVER_POLES),
            flat_state="observer",
            **NOISE,
            # NMPC baseline on the same learned model: 1 s horizon (20 RK4 steps of 0.05 s), position tracked and
            # the heading with weight 0.1 (a periodic cost: the heading winds up along the circle), R on (a, ω)
            # small enough not to pull ω below the turn rate the references need, terminal weight 1.  Horizons
            # 0.4–1.5 s, steps 0.01–0.1 s, R 1e-6 … 1e-3 and terminal weights 0 … 10 were tried: none tracked better.
            nmpc=NMPCConfig(horizon=20, dt=0.05, substeps=1, track=[1.0, 0.1], R=1e-5, terminal=1.0),
        ),
    )


class UnicycleParams(BaseModel):
    """Parameters of the unicycle's true residual, input limits and regularity margin (module docstring)."""

    model_config = ConfigDict(extra="forbid")

    g: PositiveFloat = PARAMS["g"]  #: m/s²
    mu_rr: NonNegativeFloat = PARAMS["mu_rr"]  #: Coulomb rolling resistance coefficient
    v_s: PositiveFloat = PARAMS["v_s"]  #: smoothing speed of the Coulomb term, m/s
    c_v: NonNegativeFloat = PARAMS["c_v"]  #: viscous resistance, 1/s
    c_d: NonNegativeFloat = PARAMS["c_d"]  #: quadratic (air) drag, 1/m
    kappa_0: float = PARAMS["kappa_0"]  #: constant heading drift, 1/m
    kappa_1: float = PARAMS["kappa_1"]  #: heading drift of the floor patch, 1/m
    patch_x: float = PARAMS["patch_x"]  #: patch centre, m
    patch_y: float = PARAMS["patch_y"]  #: patch centre, m
    patch_sigma: PositiveFloat = PARAMS["patch_sigma"]  #: patch width, m
    a_max: PositiveFloat = PARAMS["a_max"]  #: acceleration limit, m/s²
    omega_max: PositiveFloat = PARAMS["omega_max"]  #: turn-rate limit, rad/s
    v_min: NonNegativeFloat = PARAMS["v_min"]  #: margin of the singular set v = 0, m/s


class Unicycle(SystemPlugin):
    """The unicycle with the speed extended once (m = 2, r = 2), flat output ``p`` (Assumption 1)."""

    name = "unicycle"
    params_model = UnicycleParams
    description = "unicycle, speed extended once, with rolling resistance and a position-dependent heading drift"
    default_config = "default"

    def configs(self) -> dict[str, ExperimentConfig]:
        """The named configurations: ``default``."""
        return {"default": _default_config()}

    def build(self, config: ExperimentConfig) -> PureFeedbackSystem:
        """The nominal model ``f̄_1 = v (cos θ, sin θ)``, ``f̄_2 = (a, ω)`` (eq. ``flat-PFF``) and ``h_1``, ``h_2``
        (Assumption 3, eq. ``defn-of-g``)."""
        P = config.params
        a_max, w_max = float(P["a_max"]), float(P["omega_max"])

        def f1(xs):  # ṗ = v (cos θ, sin θ)
            v, th = xs[1][0], xs[1][1]
            return ca.vertcat(v * ca.cos(th), v * ca.sin(th))

        def f2(xs):  # (v̇, θ̇) = (a, ω)
            return xs[2]

        def h1(xs, xd):  # (v, θ) from ṗ, valid for v > 0 and θ ∈ (−π, π]
            return ca.vertcat(smooth_norm(xd), ca.atan2(xd[1], xd[0]))

        def h2(xs, xd):
            return xd

        plant = PlantView(
            state_index=(0, 1, 2, 3), input_source=(("u", 0), ("u", 1)),
            state_names=("px", "py", "v", "theta"), input_names=("a", "omega"),
            input_lower=(-a_max, -w_max), input_upper=(a_max, w_max),
        )
        return PureFeedbackSystem(
            name="unicycle", m=2, r=2, f_bar=(f1, f2), h=(h1, h2),
            substate_names=(("px", "py"), ("v", "theta")), input_names=("a", "omega"),
            plant=plant, description=self.description,
            units={"px": "m", "py": "m", "v": "m/s", "theta": "rad", "a": "m/s²", "omega": "rad/s"},
            periodic={"theta": 2 * math.pi},
            singular_sets=(SingularSet({"v": 0.0}, margin=float(P["v_min"]),
                                       reason="det D_(v,θ) f̄_1 = v: not flat at rest"),),
        )

    def true_residual(self, config: ExperimentConfig) -> AnalyticResidual:
        """``Δ_1 = 0``, ``Δ_2(p, (v, θ)) = (−R(v), v κ(p))`` (Definition 1; physics in the module docstring)."""
        P = dict(config.params)

        def delta2(p, x2):
            v = x2[0]
            return ca.vertcat(-rolling_resistance(v, P), v * drift_curvature(p, P))

        return AnalyticResidual(ResidualStructure(r=2, blocks={2: (1, 2)}), 2, {2: delta2},
                                name="unicycle-rolling-resistance-heading-drift")

    def check_region(self, config: ExperimentConfig) -> dict[str, tuple[float, float]]:
        """Box over ``(p_x, p_y, v, θ, a, ω)`` where Assumptions 2 and 3 hold: ``v > 0``, ``θ`` over a period."""
        return {"px": (-2.0, 2.0), "py": (-2.0, 2.0), "v": (0.2, 2.5), "theta": (-math.pi, math.pi),
                "a": (-3.0, 3.0), "omega": (-5.0, 5.0)}

    def reference(self, rc: ReferenceConfig, config: ExperimentConfig) -> Reference:
        """Built-in ``circle``/``lemniscate``, or :func:`line` (Section 6 flat-output references)."""
        if rc.name == "line":
            return line(rc.period, duration=rc.duration, **rc.params)
        return super().reference(rc, config)


@hookimpl
def flatres_systems():
    """Register the unicycle."""
    return [Unicycle()]
