"""Fully actuated arm from a URDF: Pinocchio for the plant and the truth, adam-robotics for the CasADi model.

Pure-feedback form (the paper's Assumption 1) with ``m`` actuated joints and ``r = 2``:
``x_1 = q``, ``x_2 = q̇``, ``u = τ``;

* ``f̄_1(q, q̇) = q̇``, ``h_1(q, ṗ) = ṗ``;
* ``f̄_2(q, q̇, τ) = M(q)⁻¹ (τ − h(q, q̇))`` (forward dynamics, ABA) and
  ``h_2(q, q̇, q̈) = M(q) q̈ + h(q, q̇)`` (inverse dynamics, RNEA), where ``M`` (CRBA) and the bias
  ``h = C(q, q̇) q̇ + g(q)`` are adam-robotics' CasADi functions of the URDF (:mod:`.model`);
* regularity (Assumption 2): ``D_{x_2} f̄_1 = I`` and ``D_τ f̄_2 = M(q)⁻¹``, invertible everywhere.

The plant is the pure-feedback state itself (``(q, q̇)``, input ``τ``) with the URDF's effort
limits (``effort_default`` where the URDF gives none).  The *true* plant is simulated by
Pinocchio (:class:`.model.PinocchioPlant`, ``SystemPlugin.true_plant``).

**True residual** (Definition 1, lower-triangular: ``Δ_1 = 0``, ``Δ_2`` reads ``q`` and ``q̇`` only)::

    Δ_2(q, q̇) = M(q)⁻¹ τ_Δ(q, q̇),
    τ_Δ = − F_v q̇ − F_c tanh(q̇ / ε) + J(q)ᵀ m_p (g⃗ − J̇(q, q̇) q̇)

* ``F_v`` (``friction_viscous``, N m s/rad) viscous joint friction, ``F_c`` (``friction_coulomb``,
  N m) Coulomb friction smoothed with ``ε`` (``coulomb_eps``, rad/s) so that ``Δ`` is smooth
  (C^∞, as the composer needs ``C^r``); the same coefficients on every joint (in N s/m, N and m/s on
  a prismatic joint, whose ``q`` is in m and ``τ`` a force in N);
* an unmodelled payload of mass ``m_p`` (``payload_mass``, kg) at the origin of the tool frame
  (``tool``; empty: the link frame farthest from the last joint), ``J`` the 3 × m Jacobian of
  that point's velocity in world axes, ``g⃗ = (0, 0, −g)``: the payload's weight and the
  velocity-product (centripetal and Coriolis) force ``−m_p J̇ q̇`` of a point mass, mapped to
  joint torques by ``Jᵀ`` and to accelerations by the *nominal* ``M(q)⁻¹``.  The payload's
  inertial force ``−m_p J q̈`` is left out on purpose: it would make ``Δ_2`` depend on ``τ``
  (through ``q̈``), which Definition 1 forbids (the true system would not keep the nominal
  flat structure); the true plant is defined as nominal + this ``Δ``, exactly, in both engines.

The URDF is a parameter (``params["urdf"]``, ``flatres … --urdf PATH``); every per-joint quantity
(sampling boxes, noise, check region, references) is generated from the loaded arm, so a URDF with
another number of joints runs end to end.  The configurations ``ur5`` and ``panda`` (the Panda's 7
arm joints, fingers fixed) appear when the optional extra ``flatres[robots]`` (example-robot-data)
is installed.

**On MuJoCo** (``params["plant"] = "mujoco"``, the configurations ``mujoco``, ``mujoco-armature``, ``mujoco-both``,
``ur5-mujoco`` and ``panda-mujoco``; the optional extra ``flatres[mujoco]``): the real plant is MuJoCo reading the
same URDF (:mod:`.mujoco_plant`), with its own damping, dry friction (``frictionloss``) and rotor inertia
(``armature``) per joint and no payload; it has no analytic true residual.  Before any run the engine
cross-check holds it equal to the nominal model with those three at zero (:func:`mujoco_cross_check`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from pydantic import BaseModel, model_validator

from flatres.config import (
    ClosedLoopConfig,
    DataConfig,
    ExperimentConfig,
    NMPCConfig,
    OpenLoopConfig,
    ReferenceConfig,
    TrainConfig,
)
from flatres.errors import UsageError
from flatres.plugins import SystemPlugin, hookimpl
from flatres.reference import Reference
from flatres.residual import AnalyticResidual, ResidualStructure
from flatres.system import PlantView, PureFeedbackSystem

from .model import (
    G_STANDARD,
    SHIPPED_URDF,
    Arm,
    ResidualParams,
    load_arm,
    residual_torque_expr,
    true_plant,
)

#: every parameter of the experiment, with its default (units in the comments); ``urdf`` is set per config.
#: Robot-dependent numbers default to ``"auto"`` or to a rule on the URDF's limits (:func:`derived_defaults`);
#: a value the user sets replaces the derived one.
DEFAULT_PARAMS: dict[str, float | str] = {
    "urdf": str(SHIPPED_URDF),
    "joints": "",  # comma-separated actuated joints; empty: every non-mimic 1-DoF joint
    "tool": "",  # link carrying the payload; empty: the link frame farthest from the last joint
    "gravity": G_STANDARD,  # m/s², in Pinocchio and adam alike
    # per-joint numbers are in the joint's unit: rad (N m) for a revolute joint, m (N) for a prismatic one.
    # Friction of the true plant, per joint: a number (every joint), comma-separated numbers (one per joint) or
    # "auto": the URDF's <dynamics damping friction> where it declares a positive value, else the fractions below
    "friction_viscous": "auto",  # F_v, N m s/rad (N s/m); auto: viscous_fraction × effort / velocity limit
    "friction_coulomb": "auto",  # F_c, N m (N); auto: coulomb_fraction × effort
    "coulomb_eps": "auto",  # ε of tanh(q̇/ε), rad/s (m/s); auto: coulomb_eps_fraction × velocity limit
    "viscous_fraction": 0.01,  # viscous friction torque at the velocity limit, as a fraction of the effort limit
    "coulomb_fraction": 0.01,  # Coulomb friction, as a fraction of the effort limit
    "coulomb_eps_fraction": 1 / 15,  # ε as a fraction of the velocity limit (0.2 rad/s at 3 rad/s)
    "payload_mass": 0.3,  # m_p, kg
    "effort_default": 1000.0,  # torque limit (N m) of a joint whose URDF gives none (effort 0)
    "velocity_default": 3.0,  # rad/s (m/s) for the friction rules of a joint whose URDF gives no velocity limit
    # data and check boxes, per joint: q ∈ c ± w, q̇ ∈ ±dq_max, τ around gravity compensation
    "q_halfwidth": 0.6,  # w, rad (m) (at most 90 % of half the joint's range, [-π, π] for a continuous joint;
    #                      c = 0 moved inside the limits)
    "dq_max": 0.7,  # rad/s (m/s) (at most 90 % of the URDF's velocity limit)
    "tau_acc_margin": 2.0,  # rad/s²: torque box = gravity range ± (this × max M_jj + friction)
    # closed-loop noise (standard deviations): measured q, measured q̇, applied τ
    "noise_q": 1e-3,  # rad
    "noise_dq": 1e-2,  # rad/s
    "noise_tau": 1e-2,  # N m
    # controllers in time units (1/s, s); the discrete poles and horizon steps follow the control period
    "controller_rates": "189.71199848858813, 160.94379124341003",  # flat controller: poles exp(−rate·dt)
    "observer_rates": "10.536051565782628, 7.257069283483537",  # Luenberger observer: poles exp(−rate·dt)
    "nmpc_horizon_s": 0.2,  # NMPC prediction horizon, s (steps = horizon / closed_loop.nmpc.dt)
    # NMPC input weight R = (this / τ_hold)², τ_hold the largest holding torque of any joint over the position box:
    # holding the heaviest load costs as much as a tracking error of this many rad (m), on any robot
    "nmpc_input_cost": 0.02,
    # the real plant: "pinocchio" (nominal + the true residual above, by Pinocchio) or "mujoco" (MuJoCo's own
    # physics from the same URDF, flatres[mujoco]: :mod:`.mujoco_plant`; no payload, no analytic true residual)
    "plant": "pinocchio",
    # MuJoCo's joint effects, per joint (a number, one per joint, or "auto"): damping (N m s/rad), frictionloss
    # (N m) and armature (kg m²); auto: damping = the viscous friction F_v above, frictionloss = the Coulomb F_c,
    # armature = effort / armature_accel
    "mujoco_damping": "auto",
    "mujoco_frictionloss": "auto",
    "mujoco_armature": "auto",
    "armature_accel": 1000.0,  # rad/s² at which the effort limit accelerates the rotor alone (auto armature)
    "mujoco_timestep": 0.001,  # s, MuJoCo's own step (the data's and the controller's periods are multiples)
    "mujoco_integrator": "implicitfast",  # euler, implicit, implicitfast or rk4
}

#: parameters written by the configuration itself (outputs, :class:`ManipulatorConfig`): the derived friction and,
#: for every list field generated from the parameters, the value it was generated with
DERIVED_KEYS = ("derived_friction_viscous", "derived_friction_coulomb", "derived_coulomb_eps",
                "derived_mujoco_damping", "derived_mujoco_frictionloss", "derived_mujoco_armature")
#: list fields generated from the parameters: (section, field) -> record key in ``params``
GENERATED = {("data", "x0_low"): "derived_x0_low", ("data", "x0_high"): "derived_x0_high",
             ("data", "u_low"): "derived_u_low", ("data", "u_high"): "derived_u_high",
             ("closed_loop", "meas_noise_std"): "derived_meas_noise_std",
             ("closed_loop", "input_noise_std"): "derived_input_noise_std",
             ("closed_loop", "controller_poles"): "derived_controller_poles",
             ("closed_loop", "observer_poles"): "derived_observer_poles",
             ("nmpc", "horizon"): "derived_nmpc_horizon", ("nmpc", "R"): "derived_nmpc_R"}


def _params(config: ExperimentConfig | dict) -> dict[str, Any]:
    P = config.params if isinstance(config, ExperimentConfig) else config
    known = set(DEFAULT_PARAMS) | set(DERIVED_KEYS) | set(GENERATED.values())
    unknown = sorted(set(P) - known)
    if unknown:
        raise UsageError(f"manipulator: unknown parameters {unknown}; known: {sorted(DEFAULT_PARAMS)}")
    return {**DEFAULT_PARAMS, **{k: v for k, v in P.items() if k in DEFAULT_PARAMS}}


def _numbers(text: float | str, name: str) -> list[float]:
    """A parameter given as a number or as comma-separated numbers."""
    if isinstance(text, (int, float)):
        vals = [float(text)]
    else:
        try:
            vals = [float(t) for t in str(text).replace(";", ",").split(",") if t.strip()]
        except ValueError:
            raise UsageError(f"manipulator: parameter {name} = {text!r} is not a number or a comma-separated list of "
                             "numbers") from None
    if not vals or not all(math.isfinite(v) for v in vals):
        raise UsageError(f"manipulator: parameter {name} = {text!r} needs finite numbers")
    return vals


def _per_joint(P: dict, name: str, m: int, auto: np.ndarray, joints: tuple[str, ...]) -> np.ndarray:
    """Parameter ``name`` for each of the ``m`` joints: ``auto`` for "auto", a number for all, or one per joint."""
    v = P[name]
    if isinstance(v, str) and v.strip().lower() == "auto":
        return np.asarray(auto, float)
    vals = _numbers(v, name)
    if len(vals) == 1:
        return np.full(m, vals[0])
    if len(vals) != m:
        raise UsageError(f"manipulator: parameter {name} lists {len(vals)} values; the arm has {m} joints "
                         f"({', '.join(joints)}); give one number, one per joint, or 'auto'")
    return np.asarray(vals, float)


def arm_of(config: ExperimentConfig | dict) -> Arm:
    """The arm (nominal model of Assumption 1) that a configuration's ``urdf``, ``joints``, ``tool`` and
    ``gravity`` describe (cached)."""
    P = _params(config)
    return load_arm(str(P["urdf"]), str(P["joints"]), str(P["tool"]), float(P["gravity"]))


def residual_params(config: ExperimentConfig | dict) -> ResidualParams:
    """The true residual's ``F_v``, ``F_c``, ``ε`` per joint and ``m_p`` (Definition 1's ``Δ_2``, module docstring),
    with the derived defaults of :func:`derived_defaults`."""
    R = joint_ranges(config)
    return ResidualParams(tuple(R.viscous), tuple(R.coulomb), tuple(R.eps), float(_params(config)["payload_mass"]))


PLANTS = ("pinocchio", "mujoco")


def plant_kind(config: ExperimentConfig | dict) -> str:
    """Which engine simulates the real plant: ``"pinocchio"`` (nominal + the true residual of Definition 1) or
    ``"mujoco"`` (:mod:`.mujoco_plant`); a MuJoCo plant with a payload is refused (MuJoCo's arm carries none)."""
    P = _params(config)
    kind = str(P["plant"]).strip().lower()
    if kind not in PLANTS:
        raise UsageError(f"manipulator: plant = {P['plant']!r}; choose one of {', '.join(PLANTS)}")
    if kind == "mujoco" and float(P["payload_mass"]) != 0:
        raise UsageError(f"manipulator: payload_mass = {P['payload_mass']} is part of the Pinocchio plant's true "
                         "residual; the MuJoCo plant carries no payload: set payload_mass=0 with plant=mujoco")
    return kind


def mujoco_effects(config: ExperimentConfig | dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MuJoCo's per-joint ``dof_damping``, ``dof_frictionloss`` and ``dof_armature`` of a configuration
    (:mod:`.mujoco_plant`): ``mujoco_damping``, ``mujoco_frictionloss``, ``mujoco_armature`` as numbers, or "auto":
    the Pinocchio plant's derived viscous ``F_v`` and Coulomb ``F_c`` (scaled to each joint's effort limit,
    :func:`derived_defaults`) and ``effort / armature_accel``."""
    P = _params(config)
    R = joint_ranges(config)
    arm = arm_of(config)
    out = []
    for key, auto in (("mujoco_damping", R.viscous), ("mujoco_frictionloss", R.coulomb),
                      ("mujoco_armature", R.armature)):
        v = _per_joint(P, key, arm.m, auto, arm.joints)
        if np.any(v < 0):
            raise UsageError(f"manipulator: {key} = {P[key]!r} must be >= 0 on every joint, got {v.tolist()}")
        out.append(v)
    return out[0], out[1], out[2]


def mujoco_settings(config: ExperimentConfig | dict):
    """The :class:`.mujoco_plant.MujocoSettings` of a configuration: the arm's prepared URDF, its joints, gravity,
    :func:`mujoco_effects`, ``mujoco_timestep`` and ``mujoco_integrator``; refused without MuJoCo installed."""
    import importlib.util

    if importlib.util.find_spec("mujoco") is None:
        raise UsageError("system manipulator: plant=mujoco needs MuJoCo, which is not installed; install it with "
                         "pip install 'flatres[mujoco]'")
    from .mujoco_plant import MujocoSettings

    P = _params(config)
    arm = arm_of(config)
    d, f, a = mujoco_effects(config)
    return MujocoSettings(arm.urdf.xml, arm.urdf.path, arm.joints, arm.gravity, tuple(d), tuple(f), tuple(a),
                          float(P["mujoco_timestep"]), str(P["mujoco_integrator"]).strip().lower())


def mujoco_cross_check(config: ExperimentConfig, settings=None):
    """The engine cross-check of a configuration (:func:`.mujoco_plant.engine_cross_check`): MuJoCo with damping,
    frictionloss and armature at zero against the nominal model (Assumption 1's ``f̄``), one step of the data's
    period ``data.dt`` from 200 states of the data's box with the data's torques; ``settings`` replaces the
    configuration's MuJoCo settings (a MuJoCo model that differs from the URDF)."""
    from flatres.simulate import holding_input

    from .mujoco_plant import engine_cross_check

    settings = settings if settings is not None else mujoco_settings(config)
    system = Manipulator().build(config)
    d = config.data
    hold = holding_input(system) if d.inputs == "hold" else None
    return engine_cross_check(settings, system, d.x0_low, d.x0_high, d.u_low, d.u_high, d.dt, u_hold=hold)


def mujoco_true_plant(config: ExperimentConfig, settings=None):
    """The real plant on MuJoCo (:class:`.mujoco_plant.MujocoPlant`) once :func:`mujoco_cross_check` holds; a pair
    that disagrees beyond the tolerance is refused naming the joint with the largest difference."""
    from .mujoco_plant import MujocoPlant

    settings = settings if settings is not None else mujoco_settings(config)
    key = (settings, tuple(config.data.x0_low), tuple(config.data.x0_high), tuple(config.data.u_low),
           tuple(config.data.u_high), config.data.dt, config.data.inputs)
    if key not in _MJ_PLANTS:
        chk = mujoco_cross_check(config, settings)
        if not chk.ok:
            raise UsageError(
                f"manipulator: MuJoCo and the nominal model of {settings.path} disagree: with damping, "
                f"frictionloss and armature at zero, one step of {chk.dt:g} s differs by {chk.worst:.3g} at joint "
                f"{chk.worst_joint} (tolerance {chk.tol:g}; per joint: "
                + ", ".join(f"{j} {v:.3g}" for j, v in zip(chk.joints, chk.per_joint))
                + "); MuJoCo's URDF import read something differently from Pinocchio's and adam's (a fused, "
                "dropped or inferred element), or the MuJoCo model is not this URDF's")
        _MJ_PLANTS[key] = MujocoPlant(settings)
    return _MJ_PLANTS[key]


_MJ_PLANTS: dict = {}


@dataclass(frozen=True)
class JointRanges:
    """What the arm's limits and the parameters give per joint (:func:`derived_defaults`): the data's positions
    ``center ± half``, velocities ``±dq``, torques ``[u_low, u_high]``, torque limits ``effort``, and the true
    plant's friction ``viscous``, ``coulomb``, ``eps``."""

    center: np.ndarray
    half: np.ndarray
    dq: np.ndarray
    u_low: np.ndarray
    u_high: np.ndarray
    effort: np.ndarray
    viscous: np.ndarray
    coulomb: np.ndarray
    eps: np.ndarray
    du: np.ndarray
    hold_max: float = 0.0
    armature: np.ndarray | None = None


def joint_ranges(config: ExperimentConfig | dict) -> JointRanges:
    """The derived defaults of :func:`derived_defaults` for a configuration (cached by its parameters and the
    URDF's modification time)."""
    P = _params(config)
    path = Path(str(P["urdf"]))
    mtime = path.stat().st_mtime if path.is_file() else 0.0  # a changed file gives fresh ranges
    return _joint_ranges(tuple(sorted(P.items())), mtime)


derived_defaults = joint_ranges


@lru_cache(maxsize=32)
def _joint_ranges(items: tuple, mtime: float) -> JointRanges:
    """The robot-derived defaults (the data protocol of the paper's Appendix and the true residual of
    Definition 1, for any arm).

    * **Position box** ``c ± w``: ``w = min(q_halfwidth, 0.9 (q_max − q_min)/2)``, ``c = 0`` moved inside the
      limits (``[q_min, q_max]`` the URDF's range, one turn ``[−π, π]`` for a ``continuous`` joint:
      :attr:`.model.Arm.lower`).
    * **Velocity box** ``±min(dq_max, 0.9 v_max)``.
    * **Friction** of the true plant, per joint: the URDF's ``<dynamics damping friction>`` where positive,
      else ``F_c = coulomb_fraction · effort`` and ``F_v = viscous_fraction · effort / v_max`` (the friction
      torque at full speed is that fraction of the effort limit); ``ε = coulomb_eps_fraction · v_max``.  A
      joint without an effort limit uses its largest holding torque over the position box (plus
      ``tau_acc_margin · max M_jj``) in place of the effort, and ``velocity_default`` in place of ``v_max``.
      Relative to each joint's own limits, a light distal link gets a light friction, and the true plant stays
      smooth (``F_c/(ε M_jj)`` is the friction's local rate near a velocity reversal).
    * **Torque box** around the nominal holding torque (``DataConfig.inputs = "hold"``, the default: random
      torques around gravity compensation at the current state, :func:`flatres.simulate.holding_input`):
      ``±du`` with ``du = tau_acc_margin · max M_jj + F_c + F_v dq + max |τ_payload(q)|`` over the position
      box (400 sampled configurations, its centre and corners), so that the data's torques cover the true
      holding torque and those that accelerate the arm along the references, while the accelerations stay
      ``tau_acc_margin``-sized on every link, light or heavy.  The absolute box (``inputs = "box"``): the range
      over the position box of the nominal ``g(q)`` and of the true holding torque ``g(q) − τ_Δ(q, 0)`` widened
      by ``tau_acc_margin · max M_jj + F_c + F_v dq``, clipped to the effort limits.  (A torque range as wide as
      the gravity load's over the box gives a light distal link accelerations of hundreds of rad/s² at
      configurations where the range is far from its holding torque, and finite-difference targets
      (eq. ``loss-fn``) with an error of order ``dt · ∂Δ/∂q̇ · q̈``.)

    Every number is in its joint's unit (rad or m, N m or N).
    """
    P = dict(items)
    arm = arm_of(P)
    m = arm.m
    lo, hi = arm.lower, arm.upper
    w = np.minimum(float(P["q_halfwidth"]), 0.9 * (hi - lo) / 2)
    c = np.clip(0.0, lo + w, hi - w)
    vlim = arm.velocity_limit
    dq = np.where(vlim > 0, np.minimum(float(P["dq_max"]), 0.9 * vlim), float(P["dq_max"]))
    effort_urdf = arm.effort_limit
    effort = np.where(effort_urdf > 0, effort_urdf, float(P["effort_default"]))
    rng = np.random.default_rng(0)
    Q = np.vstack([c, c - w, c + w, rng.uniform(c - w, c + w, size=(400, m))])
    q = ca.SX.sym("q", m)
    z = ca.SX.zeros(m)
    g = arm.bias(q, z)
    payload_only = ResidualParams(0.0, 0.0, 1.0, float(P["payload_mass"]))  # at q̇ = 0 friction vanishes
    static = ca.Function("static", [q], [g, g - residual_torque_expr(arm, q, z, payload_only), ca.diag(arm.M(q))])
    gn, gt, Md = (np.asarray(a).T for a in static.map(Q.shape[0])(Q.T))
    tmin = np.minimum(gn.min(0), gt.min(0))
    tmax = np.maximum(gn.max(0), gt.max(0))
    acc = float(P["tau_acc_margin"]) * Md.max(0)
    # the torque scale of the friction rules: the effort limit, or what the joint needs when the URDF gives none
    holding = np.maximum(np.abs(tmin), np.abs(tmax)) + acc
    scale = np.where(effort_urdf > 0, effort_urdf, holding)
    v_ref = np.where(vlim > 0, vlim, float(P["velocity_default"]))
    damping = np.asarray(arm.urdf.damping or (0.0,) * m, float)
    friction = np.asarray(arm.urdf.friction or (0.0,) * m, float)
    Fv = _per_joint(P, "friction_viscous", m,
                    np.where(damping > 0, damping, float(P["viscous_fraction"]) * scale / v_ref), arm.joints)
    Fc = _per_joint(P, "friction_coulomb", m,
                    np.where(friction > 0, friction, float(P["coulomb_fraction"]) * scale), arm.joints)
    eps = _per_joint(P, "coulomb_eps", m, float(P["coulomb_eps_fraction"]) * v_ref, arm.joints)
    if np.any(Fv < 0) or np.any(Fc < 0) or not np.all(eps > 0):
        raise UsageError(f"manipulator: friction must be >= 0 and its smoothing ε > 0; got friction_viscous "
                         f"{Fv.tolist()}, friction_coulomb {Fc.tolist()}, coulomb_eps {eps.tolist()}")
    margin = acc + Fc + Fv * dq
    du = margin + np.abs(gt - gn).max(0)
    hold_max = float(np.max(np.maximum(np.abs(tmin), np.abs(tmax))))
    accel = float(P["armature_accel"])
    if not (math.isfinite(accel) and accel > 0):
        raise UsageError(f"manipulator: armature_accel = {P['armature_accel']!r} must be a positive acceleration "
                         "(rad/s²)")
    armature = scale / accel
    return JointRanges(c, w, dq, np.maximum(tmin - margin, -effort), np.minimum(tmax + margin, effort), effort,
                       Fv, Fc, eps, du, hold_max, armature)


def _fmt_list(v) -> str:
    return ", ".join(repr(float(a)) for a in np.atleast_1d(v))


def _same(a, b) -> bool:
    """Whether a field's value equals its recorded generated value (both numbers or lists of numbers)."""
    try:
        return np.array_equal(np.asarray(a, float).ravel(), np.asarray(b, float).ravel())
    except (TypeError, ValueError):
        return False


class ManipulatorConfig(ExperimentConfig):
    """An :class:`~flatres.config.ExperimentConfig` whose robot-dependent numbers follow the URDF.

    Whenever it is validated (built, re-validated with another ``params["urdf"]`` as the command line's ``--urdf``
    does, or after ``--set``), the fields listed in :data:`GENERATED` are generated from the parameters and the
    arm (:func:`derived_defaults`): the data's ``x0``/``u`` boxes, the closed loop's noise vectors, the flat
    controller's and observer's discrete poles (``exp(−rate · dt)`` of ``controller_rates``/``observer_rates``)
    and the NMPC's horizon in steps (``nmpc_horizon_s / dt``).  The value each field was generated with is
    recorded in ``params["derived_…"]``, and the friction the true plant uses in ``params["derived_friction_…"]``,
    so that the resolved configuration shows them.  A field whose value differs from its record was set by the
    user: it is kept (and no longer generated).  Change the robot-dependent numbers through the parameters.
    """

    @model_validator(mode="before")
    @classmethod
    def _per_joint_lists(cls, data: Any) -> Any:
        if isinstance(data, BaseModel):
            data = data.model_dump()
        if not isinstance(data, dict) or "params" not in data or "data" not in data:
            return data
        data = dict(data)
        raw = dict(data["params"])
        P = _params(raw)
        R = joint_ranges(P)
        m = R.center.size
        params = {k: v for k, v in raw.items() if k in DEFAULT_PARAMS}
        params.update({"derived_friction_viscous": _fmt_list(R.viscous),
                       "derived_friction_coulomb": _fmt_list(R.coulomb), "derived_coulomb_eps": _fmt_list(R.eps)})
        if plant_kind(P) == "mujoco":
            for key, v in zip(("damping", "frictionloss", "armature"), mujoco_effects(P)):
                params[f"derived_mujoco_{key}"] = _fmt_list(v)
        sections = {}
        for name in ("data", "closed_loop"):
            sec = data.get(name)
            sections[name] = sec.model_dump() if isinstance(sec, BaseModel) else (
                dict(sec) if sec is not None else None)
        cl = sections["closed_loop"]
        nm = None
        if cl is not None:
            nm = cl.get("nmpc")
            nm = nm.model_dump() if isinstance(nm, BaseModel) else dict(nm) if nm is not None else {}
            cl["nmpc"] = nm
        hold = sections["data"].get("inputs", "box") == "hold"
        want: dict[tuple[str, str], Any] = {
            ("data", "x0_low"): np.r_[R.center - R.half, -R.dq].tolist(),
            ("data", "x0_high"): np.r_[R.center + R.half, R.dq].tolist(),
            ("data", "u_low"): (-R.du if hold else R.u_low).tolist(),
            ("data", "u_high"): (R.du if hold else R.u_high).tolist(),
        }
        if cl is not None:
            dt = float(cl.get("dt", 0.01))
            want[("closed_loop", "meas_noise_std")] = [float(P["noise_q"])] * m + [float(P["noise_dq"])] * m
            want[("closed_loop", "input_noise_std")] = [float(P["noise_tau"])] * m
            for fld, key in (("controller_poles", "controller_rates"), ("observer_poles", "observer_rates")):
                rates = _numbers(P[key], key)
                if any(r <= 0 for r in rates):
                    raise UsageError(f"manipulator: {key} = {P[key]!r} must be positive rates (1/s)")
                want[("closed_loop", fld)] = [math.exp(-r * dt) for r in rates]
            ndt = float(nm.get("dt", 0.01))
            hs = float(P["nmpc_horizon_s"])
            if not hs > 0:
                raise UsageError(f"manipulator: nmpc_horizon_s = {hs} must be a positive time (s)")
            want[("nmpc", "horizon")] = max(1, int(round(hs / ndt)))
            ec = float(P["nmpc_input_cost"])
            if not ec >= 0:
                raise UsageError(f"manipulator: nmpc_input_cost = {ec} must be >= 0 (rad)")
            want[("nmpc", "R")] = (ec / R.hold_max) ** 2 if R.hold_max > 0 else 0.0
        for (sec, fld), value in want.items():
            key = GENERATED[(sec, fld)]
            target = nm if sec == "nmpc" else sections[sec]
            current = target.get(fld)
            recorded = raw.get(key)
            # generated unless the user changed it since: no record yet (first validation), or still the record
            # (an empty list the user sets, no noise for example, differs from the record and is kept)
            untouched = current is None or recorded is None or (
                recorded != "set" and _same(current, _numbers(recorded, key)))
            if untouched:
                if sec == "closed_loop" and fld == "controller_poles":
                    # the poles are one of the exclusive gain sources: the generated poles replace the others
                    if cl.get("gains") is None and cl.get("continuous_poles") is None:
                        target[fld] = value
                        params[key] = _fmt_list(value)
                    else:
                        params[key] = "set"
                    continue
                target[fld] = value
                params[key] = str(value) if fld == "horizon" else _fmt_list(value)  # R: repr, exact
            else:
                params[key] = "set"  # the user's value, kept
        data["params"] = params
        data["data"] = sections["data"]
        if cl is not None:
            data["closed_loop"] = cl
        return data


# --------------------------------------------------------------------------- configurations
#: flat controller (Section 6): poles of the r = 2 chain per joint, given in time units (``controller_rates``,
#: ``observer_rates``: discrete pole ``exp(−rate · dt)`` on the chain's exact discretisation at the control
#: period; at 100 Hz 0.15 and 0.2, i.e. 190 and 161 /s): stiff feedback on the chain; the Luenberger observer
#: measuring q and q̇ is slow (0.9 and 0.93 at 100 Hz: time constants 0.095 s and 0.14 s), so it filters the
#: measurement noise and leans on the (learned) model's prediction.  The flat controller cancels the arm's
#: dynamics through Ψ̂ = M(q) ν + h + …, so the chain it acts on is the same for every arm and the rates need no
#: robot's numbers.  Chosen by a sweep on seed 0 of the shipped arm (faster observers or slower controllers
#: track worse, faster controllers with fast observers destabilise); the NMPC's weights were swept the same
#: way and the strongest setting found is the baseline: horizon 0.2 s (``nmpc_horizon_s``), track q
#: (weight 1) and q̇ (0.001), terminal weight 10 on q, IPOPT to 1e-8, and a small weight R on the raw torque
#: (it would otherwise pull the plan away from gravity compensation): R = (nmpc_input_cost / τ_hold)², about
#: 1e-6 on the shipped arm, and in inverse proportion to the squared holding torque on another robot (the UR5's
#: NMPC with the true model and no noise tracked the first second of sines to 0.013 rad with the shipped
#: arm's R = 1e-6, and to 1.9e-4 rad with R scaled, 6.9e-8).


def _closed_loop() -> ClosedLoopConfig:
    # the poles, the noise vectors and the NMPC's horizon in steps are generated from the parameters
    return ClosedLoopConfig(
        dt=0.01, controller_poles=[0.5, 0.5], observer_poles=[0.5, 0.5], flat_state="observer",
        meas_noise_std=[], input_noise_std=[],
        # Gauss-Newton Hessian of the least-squares tracking cost: first derivatives only, so that the solver
        # of a 6- or 7-joint arm builds in bounded time (the exact one compiles second derivatives of the
        # rigid-body dynamics through the learned network); jit chosen from the expression size
        nmpc=NMPCConfig(horizon=1, dt=0.01, substeps=1, track=[1.0, 0.001], R=1e-6, terminal=10.0,
                        max_iter=100, tol=1e-8, mu_init=1e-6, hessian="gauss-newton", jit="auto"),
    )


def make_config(name: str = "default", description: str = "", **params: float | str) -> ManipulatorConfig:
    """A manipulator experiment (Sections 5 and 6 protocol; parameters: :data:`DEFAULT_PARAMS`); per-joint lists
    follow the URDF."""
    P = {**DEFAULT_PARAMS, **params}
    return ManipulatorConfig(
        system="manipulator",
        name=name,
        description=description or f"fully actuated arm from {P['urdf']}",
        params=P,
        residual={2: [1, 2]},
        # 1 kHz sampling, as arm controllers and encoders run: the finite-difference targets' O(dt)
        # bias (eq. loss-fn) stays small next to the residual (at 100 Hz it is 5-10x larger); torques
        # drawn around gravity compensation at the current state (inputs="hold"), so that every link,
        # light or heavy, sees accelerations of tau_acc_margin (derived_defaults)
        data=DataConfig(n_trajectories=20000, duration=0.01, dt=0.001, x0_low=[], x0_high=[], u_low=[], u_high=[],
                        inputs="hold"),
        # one hidden layer of 32 GELU units, as the paper's quadrotor: the NMPC baseline carries the
        # network's exact twin inside its RK4 steps and exact Hessian, which a deeper network makes
        # too large to compile (a [64, 64] network: > 20 min of gcc, 1.2 s per interpreted solve)
        # targets paired with the step's midpoint: a step's finite difference is the mean of Δ over it, and
        # the friction of a light link changes Δ fast enough that pairing it with x_k leaves a bias that
        # was the floor of the loss (normalised loss 0.05 → 0.004 on the planar 4-link arm, 30 epochs)
        train=TrainConfig(hidden=[32], activation="gelu", lr=3e-3, weight_decay=1e-6, batch_size=512,
                          epochs=30, val_fraction=0.2, targets="rk4", targets_at="midpoint"),
        # an arm away from its hanging pose is open-loop unstable: the error is scored over the growth horizon
        # (OpenLoopConfig, flatres.experiments.open_loop.growth_horizon) and reported at 0.5, 1 and 2 s
        open_loop=OpenLoopConfig(dt=0.01, horizon="growth", horizons=[0.5, 1.0, 2.0]),
        closed_loop=_closed_loop(),
        references=[ReferenceConfig(name="sines", period=8.0, params={"amplitude": 0.8}),
                    ReferenceConfig(name="multisine", period=8.0, params={"amplitude": 0.8})],
    )


def erd_urdf(robot: str) -> str:
    """Path of an example-robot-data robot's URDF (the optional extra ``robots``), without loading it; the
    arm's nominal model (Assumption 1) is then built from it like any URDF."""
    from os.path import join

    from example_robot_data.robots_loader import ROBOTS, getModelPath

    L = ROBOTS[robot]
    rel = join(L.path, L.urdf_subpath, L.urdf_filename)
    return join(getModelPath(rel), rel)


def _erd_configs() -> dict[str, ManipulatorConfig]:
    try:
        ur5, panda = erd_urdf("ur5"), erd_urdf("panda")
    except (ImportError, KeyError, OSError):
        return {}
    # friction, boxes, references and controllers all come from the robot (derived defaults); only the payload
    # and the tool frame are chosen here
    panda_joints = ",".join(f"panda_joint{i}" for i in range(1, 8))
    return {
        "ur5": make_config("ur5", "UR5 (example-robot-data), 6 joints, 2 kg payload at tool0", urdf=ur5,
                           tool="tool0", payload_mass=2.0),
        "panda": make_config("panda", "Franka Panda (example-robot-data), the 7 arm joints, fingers fixed, "
                             "1 kg payload at the hand's TCP", urdf=panda, joints=panda_joints, payload_mass=1.0),
        "ur5-mujoco": make_config("ur5-mujoco", "UR5 (example-robot-data) on MuJoCo: damping and frictionloss",
                                  urdf=ur5, **MUJOCO_ROWS["mujoco"]),
        "panda-mujoco": make_config("panda-mujoco", "Franka Panda's 7 arm joints (example-robot-data) on MuJoCo: "
                                    "damping and frictionloss", urdf=panda, joints=panda_joints,
                                    **MUJOCO_ROWS["mujoco"]),
    }


#: the MuJoCo plant's three rows (:mod:`.mujoco_plant`): damping and frictionloss (lower-triangular in (q, q̇)),
#: armature (it scales how τ enters: not lower-triangular) and both; effects left "auto" follow the effort limits
MUJOCO_ROWS: dict[str, dict[str, float | str]] = {
    "mujoco": {"plant": "mujoco", "payload_mass": 0.0, "mujoco_armature": 0.0},
    "mujoco-armature": {"plant": "mujoco", "payload_mass": 0.0, "mujoco_damping": 0.0, "mujoco_frictionloss": 0.0},
    "mujoco-both": {"plant": "mujoco", "payload_mass": 0.0},
}
MUJOCO_DESCRIPTIONS = {
    "mujoco": "the shipped 3-link arm (or --urdf) on MuJoCo: damping and frictionloss, no armature",
    "mujoco-armature": "the shipped 3-link arm (or --urdf) on MuJoCo: armature only (not lower-triangular)",
    "mujoco-both": "the shipped 3-link arm (or --urdf) on MuJoCo: damping, frictionloss and armature",
}


@lru_cache(maxsize=1)
def _configs() -> dict[str, ManipulatorConfig]:
    return {"default": make_config("default", "the arm of the urdf parameter (by default the shipped 3-link spatial "
                                   "arm, urdf/arm3.urdf), joint friction and a 0.3 kg payload at the tool"),
            **{k: make_config(k, MUJOCO_DESCRIPTIONS[k], **v) for k, v in MUJOCO_ROWS.items()},
            **_erd_configs()}


class Manipulator(SystemPlugin):
    """A fully actuated arm from a URDF (the paper's Section 2 remark: fully actuated manipulators are flat)."""

    name = "manipulator"
    description = "fully actuated arm from a URDF (Pinocchio plant, adam-robotics CasADi model); friction + payload"
    #: the closed loop's noise, the controllers' rates and the NMPC's settings, and their generated records: a
    #: model trained beside one of them is a model of the others (a residual is checked against the rest)
    evaluation_params = frozenset({
        "noise_q", "noise_dq", "noise_tau", "controller_rates", "observer_rates", "nmpc_horizon_s", "nmpc_input_cost",
        "derived_meas_noise_std", "derived_input_noise_std", "derived_controller_poles", "derived_observer_poles",
        "derived_nmpc_horizon", "derived_nmpc_R"})
    default_config = "default"

    def configs(self) -> dict[str, ExperimentConfig]:
        """``default`` (the shipped 3-link arm), its MuJoCo rows ``mujoco``, ``mujoco-armature``, ``mujoco-both``
        and, with example-robot-data installed, ``ur5``, ``panda``, ``ur5-mujoco`` and ``panda-mujoco``."""
        return {k: v.model_copy(deep=True) for k, v in _configs().items()}

    def build(self, config: ExperimentConfig) -> PureFeedbackSystem:
        """The nominal arm in pure-feedback form (Assumption 1) with its inverse maps (Assumption 3)."""
        arm = arm_of(config)
        R = joint_ranges(config)
        m = arm.m
        M, bias = arm.M, arm.bias

        def f1(xs):  # q̇ = x_2
            return xs[1]

        def f2(xs):  # q̈ = M(q)⁻¹ (τ − h(q, q̇)): ABA
            q, dq, tau = xs
            return ca.solve(M(q), tau - bias(q, dq))

        def h1(xs, xd):  # x_2 = ẋ_1
            return xd

        def h2(xs, xd):  # τ = M(q) q̈ + h(q, q̇): RNEA
            q, dq = xs
            return ca.mtimes(M(q), xd) + bias(q, dq)

        qn = tuple(f"q{j + 1}" for j in range(m))
        dqn = tuple(f"dq{j + 1}" for j in range(m))
        tn = tuple(f"tau{j + 1}" for j in range(m))
        lin = [k == "prismatic" for k in arm.urdf.kinds]
        units = {}
        for j in range(m):
            units[qn[j]] = "m" if lin[j] else "rad"
            units[dqn[j]] = "m/s" if lin[j] else "rad/s"
            units[tn[j]] = "N" if lin[j] else "N m"
        plant = PlantView(
            state_index=tuple(range(2 * m)),
            input_source=tuple(("u", j) for j in range(m)),
            state_names=qn + dqn, input_names=tn,
            input_lower=tuple(float(-e) for e in R.effort), input_upper=tuple(float(e) for e in R.effort),
        )
        joints = ", ".join(f"{a}={b}" for a, b in zip(qn, arm.joints))
        return PureFeedbackSystem(
            name="manipulator", m=m, r=2, f_bar=(f1, f2), h=(h1, h2),
            substate_names=(qn, dqn), input_names=tn, plant=plant,
            description=f"{self.description}; {arm.urdf.path}: {joints}; tool {arm.tool}",
            units=units,
        )

    def true_residual(self, config: ExperimentConfig) -> AnalyticResidual:
        """``Δ_2(q, q̇) = M(q)⁻¹ τ_Δ(q, q̇)``: friction and payload (module docstring; Definition 1)."""
        if plant_kind(config) == "mujoco":
            raise NotImplementedError("the MuJoCo plant's physics has no analytic residual here")
        arm = arm_of(config)
        rp = residual_params(config)

        def delta2(q, dq):
            return ca.solve(arm.M(q), residual_torque_expr(arm, q, dq, rp))

        return AnalyticResidual(ResidualStructure(r=2, blocks={2: (1, 2)}), arm.m, {2: delta2},
                                name="manipulator-friction-payload")

    def true_plant(self, config: ExperimentConfig):
        """The true arm simulated by Pinocchio: ``(q, q̇), τ ↦ (q̇, ABA(q, q̇, τ + τ_Δ))``
        (eq. ``joint-dynamics-perturbed``, ``f̄ + Δ`` with the true residual); with ``plant = "mujoco"``
        the arm on MuJoCo (:func:`mujoco_true_plant`, an :class:`~flatres.plant.ExternalPlant`), after the engine
        cross-check."""
        if plant_kind(config) == "mujoco":
            return mujoco_true_plant(config)
        return true_plant(arm_of(config), residual_params(config))

    def plant_check(self, config: ExperimentConfig):
        """With ``plant = "mujoco"``: the engine cross-check (:func:`mujoco_cross_check`), for ``flatres check``."""
        if plant_kind(config) != "mujoco":
            return None
        chk = mujoco_cross_check(config)
        return chk.table(), chk.ok

    def check_region(self, config: ExperimentConfig) -> dict[str, tuple[float, float]]:
        """The data's position and velocity boxes and the torque limits: where Assumptions 2 and 3 are checked."""
        R = joint_ranges(config)
        box = {}
        for j in range(R.center.size):
            box[f"q{j + 1}"] = (float(R.center[j] - R.half[j]), float(R.center[j] + R.half[j]))
            box[f"dq{j + 1}"] = (float(-R.dq[j]), float(R.dq[j]))
            box[f"tau{j + 1}"] = (float(-R.effort[j]), float(R.effort[j]))
        return box

    def reference(self, rc: ReferenceConfig, config: ExperimentConfig) -> Reference:
        """Joint-space references per joint, ``c_j + a w_j s_j(t)`` (Section 6 references, for the arm).

        ``sines``: ``s_j = sin(ωt + φ_j)``; ``multisine``: ``s_j = 0.6 sin(ωt + φ_j) + 0.4 sin(2ωt + 2φ_j + π/3)``;
        ``ω = 2π/T``, ``φ_j = 2π j/m``, ``a = params["amplitude"]`` (fraction of the half-width ``w_j``
        of the data's position box, default 0.8), so that ``|s_j| ≤ 1`` keeps the reference inside it.
        """
        R = joint_ranges(config)
        m = R.center.size
        a = float(rc.params.get("amplitude", 0.8))
        if not 0 < a < 1:
            raise UsageError(f"manipulator: reference amplitude must be in (0, 1) of the data box, got {a}")
        unknown = set(rc.params) - {"amplitude"}
        if unknown:
            raise UsageError(f"manipulator: unknown reference parameters {sorted(unknown)}")
        w = 2 * math.pi / rc.period
        phi = ca.DM([2 * math.pi * j / m for j in range(m)])
        c = ca.DM(R.center)
        amp = ca.DM(a * R.half)
        duration = rc.duration if rc.duration is not None else rc.period
        if rc.name == "sines":
            def expr(t):
                return c + amp * ca.sin(w * t + phi)
        elif rc.name == "multisine":
            def expr(t):
                return c + amp * (0.6 * ca.sin(w * t + phi) + 0.4 * ca.sin(2 * w * t + 2 * phi + math.pi / 3))
        else:
            raise KeyError(f"system manipulator: unknown reference {rc.name!r}; choose sines or multisine")
        arm = arm_of(config)
        return Reference(rc.name, m, duration, expr,
                         f"{rc.name} of {Path(arm.urdf.path).name} ({', '.join(arm.joints)}), amplitude {a} of the "
                         f"data box, period {rc.period} s")


@hookimpl
def flatres_systems():
    """Register the manipulator (a pure-feedback system of Assumption 1 with r = 2)."""
    return [Manipulator()]
