"""Unicycle, dynamically extended once, with rolling resistance and a heading drift (m = 2, r = 2).

Pure-feedback form (the paper's Assumption 1, eq. ``flat-PFF``) with the speed extended once:

* ``x_1 = p = (p_x, p_y)``, ``x_2 = (v, θ)``, ``u = (a, ω)``;
* ``ṗ = f̄_1(p, (v, θ)) = v (cos θ, sin θ)``, ``(v̇, θ̇) = f̄_2(x_1, x_2, u) = (a, ω)``.

Regularity (Assumption 2): ``det D_{(v,θ)} f̄_1 = v`` and ``D_u f̄_2 = I``, so the model is flat
with flat output ``y = p`` wherever ``v ≠ 0``.  Inverse maps (Assumption 3, eq. ``defn-of-g``):
``h_1(p, ṗ) = (‖ṗ‖, atan2(ṗ_y, ṗ_x))``, valid for ``v > 0`` and ``θ ∈ (−π, π]``, and
``h_2(x_1, x_2, ẋ_2) = ẋ_2``.  ``‖ṗ‖`` is written ``sqrt(ṗ·ṗ + ε²)``, ``ε = 1e-6`` m/s, so that its
derivative exists at ``ṗ = 0`` (DESIGN.md §6); this changes the speed by at most ``ε²/(2v)``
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

References (configuration ``default``): the built-in lemniscate (``a = b = 1.2`` m, ``T = 8`` s)
rotated by ``−π/2`` and the built-in unit circle (``T = 7`` s) rotated by ``π`` (a ``rotation``
parameter, :func:`rotated`); their speeds stay in ``[0.66, 0.95]`` m/s, inside the data's
``[0.4, 1.5]`` m/s.  ``line`` (a straight line with a constant acceleration, :func:`line`) is
there to show the regularity check.  Every reference is checked when it is built
(:func:`check_reference`): one whose speed falls to ``v_min`` or below (in particular one that
passes through ``v = 0``) is rejected with a ``ValueError`` naming the time where it happens.

Heading branch.  ``h_1`` returns ``θ`` on the branch ``(−π, π]`` of ``atan2`` (Assumption 3 holds
there), while the plant integrates an unwrapped ``θ``.  The rotated lemniscate keeps its heading
inside ``[−2.36, 2.36]``, so ``Φ̂`` and the plant agree on it for any residual.  The circle's
heading turns through ``2π`` (plant: ``−π/2 … 3π/2``) and leaves the branch at ``t = 3T/4``; from
there ``Φ̂_2`` and the plant's ``θ`` differ by ``2π``.  This is harmless for the true residual
(it does not depend on ``θ``) and for ``f̄`` (periodic in ``θ``); a learned ``Δ̂_2`` is not periodic
by construction, so the data's heading range covers both representatives, ``(−π, π]`` (read by
``Φ̂``/``Ψ̂``, hence the flatness controller and the open loop) and ``−π/2 … 3π/2`` (read by the
NMPC's prediction model), with a margin.  For the same reason the NMPC tracks ``x_1`` only: a
reference for ``x_2 = (v, θ)`` taken from ``Φ̂_2`` jumps by ``2π`` where the plant's heading does not.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
from pydantic import BaseModel
from scipy.optimize import minimize_scalar

from flatres.config import (
    ClosedLoopConfig,
    DataConfig,
    ExperimentConfig,
    NMPCConfig,
    ReferenceConfig,
    TrainConfig,
)
from flatres.flatmap import compose
from flatres.plugins import SystemPlugin, hookimpl
from flatres.reference import Reference
from flatres.regularity import check_model
from flatres.residual import AnalyticResidual, LowerTriangularResidual, ResidualStructure
from flatres.system import PlantView, PureFeedbackSystem

#: ε of the smooth norm and the smooth absolute value, m/s (DESIGN.md §6)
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
    """``sqrt(w·w + ε²)``: ``‖w‖`` with a derivative at ``w = 0`` (DESIGN.md §6), used in ``h_1`` (Assumption 3)."""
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


def rotated(reference: Reference, angle: float) -> Reference:
    """The reference rotated about the origin by ``angle`` rad: ``R(angle) y_ref(t)`` (Section 6); its heading
    ``atan2(ẏ_y, ẏ_x)`` is shifted by ``angle``."""
    if angle == 0.0:
        return reference
    R = ca.DM([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    base = reference.expr
    # the description names the rotation: references are compared (and their jets cached) by it
    return Reference(reference.name, reference.m, reference.duration, lambda t: ca.mtimes(R, base(t)),
                     f"{reference.description}, rotated by {angle:.6g} rad")


class ReferenceCheck(BaseModel):
    """Result of :func:`check_reference`: the smallest speed ``v = Φ̂_2[0]`` along the reference and when."""

    reference: str
    n_points: int
    min_speed: float
    t_min_speed: float
    v_min: float


def check_reference(system: PureFeedbackSystem, reference: Reference, residual: LowerTriangularResidual | None = None,
                    v_min: float = PARAMS["v_min"], dt: float = 0.005) -> ReferenceCheck:
    """Regularity of the unicycle along a reference (Assumption 2 on the states of Theorem 3's ``Φ̂``).

    Evaluates ``(x, u) = (Φ̂(jet), Ψ̂(jet))`` on a grid of step ``dt`` over the reference and raises
    ``ValueError`` naming the time where

    * the speed ``v = Φ̂_2[0]`` falls to ``v_min`` or below (``det D_{(v,θ)} f̄_1 = v``: near ``v = 0``
      the system is not flat and ``Ψ̂`` grows like ``1/v²``); the time of the smallest speed is
      refined by a bounded scalar minimisation of ``Φ̂_2[0](t)``; a point where the flat map is not
      finite (``ṗ_ref = 0`` exactly, where ``ω = (ṗ_x p̈_y − ṗ_y p̈_x)/v²`` is 0/0) counts as ``v = 0``,
    * or :func:`flatres.regularity.check_model` (Assumptions 2 and 3) fails at a point.

    Returns the smallest speed and its time otherwise.
    """
    if reference.m != system.m:
        raise ValueError(f"reference {reference.name} has m={reference.m}, system {system.name} has m={system.m}")
    T = reference.duration
    n = max(2, int(math.ceil(T / dt)) + 1)
    t = np.linspace(0.0, T, n)
    fm = compose(system, residual)
    x, u = fm.state_and_input(reference.jet(t, system.r))
    finite = np.isfinite(x).all(1) & np.isfinite(u).all(1)
    # where the reference stops exactly, ω = (ṗ_x p̈_y − ṗ_y p̈_x)/v² is 0/0: count that point as v = 0
    speed = np.where(finite, x[:, 2], 0.0)
    k = int(np.argmin(speed))
    if speed[k] <= v_min:
        t_first = t[np.flatnonzero(speed <= v_min)[0]]
        jet_fn = reference.jet_function(system.r - 1)

        def sp(tt):  # v = Φ̂_2[0] at time tt
            return float(np.asarray(fm.phi(jet_fn(tt)))[2, 0])

        lo, hi = t[max(k - 1, 0)], t[min(k + 1, n - 1)]
        opt = minimize_scalar(sp, bounds=(lo, hi), method="bounded", options={"xatol": 1e-10})
        t_star, v_star = (float(opt.x), float(opt.fun)) if opt.fun < speed[k] else (float(t[k]), float(speed[k]))
        where = (f"passes through v = 0 at t = {t_star:.4f} s (speed {v_star:.1e} m/s there)" if v_star < 10 * NORM_EPS
                 else f"slows to v = {v_star:.4g} m/s at t = {t_star:.4f} s")
        nonfinite = "" if finite.all() else \
            f" (the flat map is not finite at t = {t[np.flatnonzero(~finite)[0]]:.4f} s)"
        raise ValueError(
            f"reference {reference.name} {where}{nonfinite}; its speed is at or below v_min = {v_min} m/s from "
            f"t = {t_first:.4f} s. The unicycle is not flat where v = 0 (Assumption 2: det D_(v,θ) f̄_1 = v) "
            f"and h_1 = (‖ṗ‖, atan2(ṗ_y, ṗ_x)) needs v > 0: choose a reference whose speed stays above "
            f"v_min = {v_min} m/s")
    rep = check_model(system, np.hstack([x, u]))
    if not rep.ok:
        ex = np.asarray(rep.failing_examples[0])
        hit = np.flatnonzero(np.all(np.hstack([x, u]) == ex, axis=1))
        tb = t[hit[0]] if hit.size else float("nan")
        raise ValueError(f"reference {reference.name}: Assumption 2 or 3 fails along it, first at t = {tb:.4f} s "
                         f"({rep.n_failed} of {rep.n_points} points; singular set: {'; '.join(rep.singular_set)})")
    return ReferenceCheck(reference=reference.name, n_points=n, min_speed=float(speed[k]),
                          t_min_speed=float(t[k]), v_min=v_min)


# --------------------------------------------------------------------------- configurations
#: data: initial plant state box (p_x, p_y, v, θ) and the input box (a, ω) sampled at every step.
#: θ covers both the atan2 branch (−π, π] of Φ̂ (open loop, flatness controller) and the unwrapped
#: heading the plant integrates on the circle, −π/2 … 3π/2 (NMPC), with a margin (module docstring).
X0_LOW = [-1.6, -1.6, 0.4, -3.7]
X0_HIGH = [1.6, 1.6, 1.5, 5.3]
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
            "Δ̂_2(p, (v, θ)); references with speed in [0.66, 0.95] m/s"),
        params=dict(PARAMS),
        residual={2: [1, 2]},
        data=DataConfig(n_trajectories=3000, duration=0.5, dt=0.01, x0_low=X0_LOW, x0_high=X0_HIGH,
                        u_low=U_LOW, u_high=U_HIGH),
        train=TrainConfig(hidden=[32], activation="gelu", lr=4e-3, weight_decay=3e-6, batch_size=128,
                          epochs=20, val_fraction=0.2, targets="rk4"),
        # the lemniscate's heading stays inside the atan2 branch (−π, π]; the circle's leaves it (module docstring)
        references=[ReferenceConfig(name="lemniscate", period=8.0,
                                    params={"a": 1.2, "b": 1.2, "rotation": -math.pi / 2}),
                    ReferenceConfig(name="circle", period=7.0, params={"rotation": math.pi})],
        closed_loop=ClosedLoopConfig(
            dt=0.01,
            continuous_poles=list(CONTROLLER_POLES),
            observer_poles=list(OBSERVER_POLES),
            flat_state="observer",
            **NOISE,
            # NMPC baseline on the same learned model: 1 s horizon (20 RK4 steps of 0.05 s), position tracked
            # (x_2's heading reference jumps by 2π on the circle, module docstring), R on (a, ω) small enough
            # not to pull ω below the turn rate the references need, terminal weight 1.  Horizons 0.4–1.5 s,
            # steps 0.01–0.1 s, R 1e-6 … 1e-3 and terminal weights 0 … 10 were tried: none tracked better.
            nmpc=NMPCConfig(horizon=20, dt=0.05, substeps=1, track=[1.0], R=1e-5, terminal=1.0),
        ),
    )


class Unicycle(SystemPlugin):
    """The unicycle with the speed extended once (m = 2, r = 2), flat output ``p`` (Assumption 1)."""

    name = "unicycle"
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
        """Box over ``(p_x, p_y, v, θ, a, ω)`` where Assumptions 2 and 3 hold: ``v > 0``, ``θ`` inside ``(−π, π)``."""
        return {"px": (-2.0, 2.0), "py": (-2.0, 2.0), "v": (0.2, 2.5), "theta": (-3.1, 3.1),
                "a": (-3.0, 3.0), "omega": (-5.0, 5.0)}

    def reference(self, rc: ReferenceConfig, config: ExperimentConfig) -> Reference:
        """Built-in ``circle``/``lemniscate`` or :func:`line`, optionally turned by a ``rotation`` parameter (rad,
        :func:`rotated`), and checked by :func:`check_reference` (Assumption 2: ``v`` stays above ``v_min``)."""
        params = dict(rc.params)
        angle = float(params.pop("rotation", 0.0))
        if rc.name == "line":
            ref = line(rc.period, duration=rc.duration, **params)
        else:
            ref = super().reference(rc.model_copy(update={"params": params}), config)
        ref = rotated(ref, angle)
        check_reference(self.build(config), ref, v_min=float(config.params["v_min"]))
        return ref


@hookimpl
def flatres_systems():
    """Register the unicycle."""
    return [Unicycle()]
