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

#: every parameter of the experiment, with its default (units in the comments); ``urdf`` is set per config
DEFAULT_PARAMS: dict[str, float | str] = {
    "urdf": str(SHIPPED_URDF),
    "joints": "",  # comma-separated actuated joints; empty: every non-mimic 1-DoF joint
    "tool": "",  # link carrying the payload; empty: the link frame farthest from the last joint
    "gravity": G_STANDARD,  # m/s², in Pinocchio and adam alike
    # per-joint numbers are in the joint's unit: rad (N m) for a revolute joint, m (N) for a prismatic one
    "friction_viscous": 0.3,  # F_v, N m s/rad (N s/m)
    "friction_coulomb": 0.5,  # F_c, N m (N)
    "coulomb_eps": 0.2,  # ε of tanh(q̇/ε), rad/s (m/s) (RK4 at 10 ms resolves velocity reversals)
    "payload_mass": 0.3,  # m_p, kg
    "effort_default": 1000.0,  # torque limit (N m) of a joint whose URDF gives none (effort 0)
    # data and check boxes, per joint: q ∈ c ± w, q̇ ∈ ±dq_max, τ around gravity compensation
    "q_halfwidth": 0.6,  # w, rad (m) (at most 90 % of half the joint's range, [-π, π] for a continuous joint;
    #                      c = 0 moved inside the limits)
    "dq_max": 0.7,  # rad/s (m/s) (at most 90 % of the URDF's velocity limit)
    "tau_acc_margin": 2.0,  # rad/s²: torque box = gravity range ± (this × max M_jj + friction)
    # closed-loop noise (standard deviations): measured q, measured q̇, applied τ
    "noise_q": 1e-3,  # rad
    "noise_dq": 1e-2,  # rad/s
    "noise_tau": 1e-2,  # N m
}


def _params(config: ExperimentConfig | dict) -> dict[str, Any]:
    P = config.params if isinstance(config, ExperimentConfig) else config
    unknown = sorted(set(P) - set(DEFAULT_PARAMS))
    if unknown:
        raise UsageError(f"manipulator: unknown parameters {unknown}; known: {sorted(DEFAULT_PARAMS)}")
    return {**DEFAULT_PARAMS, **P}


def arm_of(config: ExperimentConfig | dict) -> Arm:
    """The arm (nominal model of Assumption 1) that a configuration's ``urdf``, ``joints``, ``tool`` and
    ``gravity`` describe (cached)."""
    P = _params(config)
    return load_arm(str(P["urdf"]), str(P["joints"]), str(P["tool"]), float(P["gravity"]))


def residual_params(config: ExperimentConfig | dict) -> ResidualParams:
    """The true residual's ``F_v``, ``F_c``, ``ε`` and ``m_p`` (Definition 1's ``Δ_2``, module docstring)."""
    P = _params(config)
    return ResidualParams(float(P["friction_viscous"]), float(P["friction_coulomb"]), float(P["coulomb_eps"]),
                          float(P["payload_mass"]))


@dataclass(frozen=True)
class JointRanges:
    """Per-joint boxes generated from the arm (the data protocol of the paper's Appendix): positions
    ``center ± half``, velocities ``±dq``, torques ``[u_low, u_high]``, torque limits ``effort``."""

    center: np.ndarray
    half: np.ndarray
    dq: np.ndarray
    u_low: np.ndarray
    u_high: np.ndarray
    effort: np.ndarray


def joint_ranges(config: ExperimentConfig | dict) -> JointRanges:
    """The sampling boxes of the data (the paper's Appendix protocol), generated per joint.

    Positions ``c ± w`` (``w = min(q_halfwidth, 0.9 (q_max − q_min)/2)``, ``c = 0`` moved inside the
    limits; ``[q_min, q_max]`` is the URDF's range, one turn ``[−π, π]`` for a ``continuous`` joint, which has
    none: :attr:`.model.Arm.lower`), velocities ``±min(dq_max, 0.9 v_max)``, and torques around gravity
    compensation: the range over the position box of both the nominal holding torque ``g(q)`` and the true one
    ``g(q) − τ_Δ(q, 0)`` (with the payload), widened by ``tau_acc_margin · max M_jj + F_c + F_v dq``
    so that the data's torques cover those that accelerate the arm along the references; clipped
    to the torque limits.  Every number is in its joint's unit (rad or m, N m or N).
    """
    P = _params(config)
    path = Path(str(P["urdf"]))
    mtime = path.stat().st_mtime if path.is_file() else 0.0  # a changed file gives fresh ranges
    return _joint_ranges(tuple(sorted(P.items())), mtime)


@lru_cache(maxsize=32)
def _joint_ranges(items: tuple, mtime: float) -> JointRanges:
    P = dict(items)
    arm = arm_of(P)
    rp = residual_params(P)
    lo, hi = arm.lower, arm.upper
    w = np.minimum(float(P["q_halfwidth"]), 0.9 * (hi - lo) / 2)
    c = np.clip(0.0, lo + w, hi - w)
    vlim = arm.velocity_limit
    dq = np.where(vlim > 0, np.minimum(float(P["dq_max"]), 0.9 * vlim), float(P["dq_max"]))
    effort = arm.effort_limit
    effort = np.where(effort > 0, effort, float(P["effort_default"]))
    rng = np.random.default_rng(0)
    Q = np.vstack([c, c - w, c + w, rng.uniform(c - w, c + w, size=(400, arm.m))])
    q = ca.SX.sym("q", arm.m)
    z = ca.SX.zeros(arm.m)
    g = arm.bias(q, z)
    static = ca.Function("static", [q], [g, g - residual_torque_expr(arm, q, z, rp), ca.diag(arm.M(q))])
    gn, gt, Md = (np.asarray(a).T for a in static.map(Q.shape[0])(Q.T))
    tmin = np.minimum(gn.min(0), gt.min(0))
    tmax = np.maximum(gn.max(0), gt.max(0))
    margin = float(P["tau_acc_margin"]) * Md.max(0) + rp.coulomb + rp.viscous * dq
    return JointRanges(c, w, dq, np.maximum(tmin - margin, -effort), np.minimum(tmax + margin, effort), effort)


class ManipulatorConfig(ExperimentConfig):
    """An :class:`~flatres.config.ExperimentConfig` whose per-joint lists follow the URDF.

    Whenever it is validated (built, or re-validated with another ``params["urdf"]`` as the
    command line's ``--urdf`` does), the data's ``x0``/``u`` boxes and the closed loop's noise
    vectors are generated from the arm (:func:`joint_ranges`, ``noise_*`` parameters), so they have
    the arm's ``m``.  Set them through the parameters, not the lists.
    """

    @model_validator(mode="before")
    @classmethod
    def _per_joint_lists(cls, data: Any) -> Any:
        if isinstance(data, BaseModel):
            data = data.model_dump()
        if not isinstance(data, dict) or "params" not in data or "data" not in data:
            return data
        data = dict(data)
        P = _params(data["params"])
        R = joint_ranges(P)
        d = data["data"].model_dump() if isinstance(data["data"], BaseModel) else dict(data["data"])
        d.update(x0_low=(np.r_[R.center - R.half, -R.dq]).tolist(), x0_high=(np.r_[R.center + R.half, R.dq]).tolist(),
                 u_low=R.u_low.tolist(), u_high=R.u_high.tolist())
        data["data"] = d
        cl = data.get("closed_loop")
        if cl is not None:
            cl = cl.model_dump() if isinstance(cl, BaseModel) else dict(cl)
            m = R.center.size
            cl.update(meas_noise_std=[float(P["noise_q"])] * m + [float(P["noise_dq"])] * m,
                      input_noise_std=[float(P["noise_tau"])] * m)
            data["closed_loop"] = cl
        return data


# --------------------------------------------------------------------------- configurations
#: flat controller (Section 6): discrete poles of the r = 2 chain per joint, placed on its exact 100 Hz
#: discretisation (continuous equivalents −190 and −160 rad/s): stiff feedback on the chain; the
#: Luenberger observer measuring q and q̇ is slow (discrete poles 0.9, 0.93: time constants 0.1 s and
#: 0.14 s), so it filters the measurement noise and leans on the (learned) model's prediction.
#: Chosen by a sweep on seed 0 (faster observers or slower controllers track worse, faster
#: controllers with fast observers destabilise); the NMPC's weights were swept the same way and the
#: strongest setting found is the baseline: horizon 0.2 s, track q (weight 1) and q̇ (0.001),
#: terminal weight 10 on q, R = 1e-6 on the raw torque (small: it would otherwise pull the plan
#: away from gravity compensation), IPOPT to 1e-8.
CONTROLLER_POLES = [0.15, 0.2]
OBSERVER_POLES = [0.9, 0.93]


def _closed_loop() -> ClosedLoopConfig:
    return ClosedLoopConfig(
        dt=0.01, controller_poles=CONTROLLER_POLES, observer_poles=OBSERVER_POLES, flat_state="observer",
        # noise vectors are generated per joint from noise_q / noise_dq / noise_tau
        meas_noise_std=[], input_noise_std=[],
        nmpc=NMPCConfig(horizon=20, dt=0.01, substeps=1, track=[1.0, 0.001], R=1e-6, terminal=10.0,
                        max_iter=100, tol=1e-8, mu_init=1e-6),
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
        # bias (eq. loss-fn) stays small next to the residual (at 100 Hz it is 5-10x larger)
        data=DataConfig(n_trajectories=20000, duration=0.01, dt=0.001, x0_low=[], x0_high=[], u_low=[], u_high=[]),
        # one hidden layer of 32 GELU units, as the paper's quadrotor: the NMPC baseline carries the
        # network's exact twin inside its RK4 steps and exact Hessian, which a deeper network makes
        # too large to compile (a [64, 64] network: > 20 min of gcc, 1.2 s per interpreted solve)
        train=TrainConfig(hidden=[32], activation="gelu", lr=3e-3, weight_decay=1e-6, batch_size=512,
                          epochs=30, val_fraction=0.2, targets="rk4"),
        open_loop=OpenLoopConfig(dt=0.01),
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
    return {
        "ur5": make_config("ur5", "UR5 (example-robot-data), 6 joints, 2 kg payload at tool0", urdf=ur5,
                           tool="tool0", payload_mass=2.0, friction_viscous=1.0, friction_coulomb=2.0),
        "panda": make_config("panda", "Franka Panda (example-robot-data), the 7 arm joints, fingers fixed, "
                             "1 kg payload at the hand's TCP", urdf=panda,
                             joints=",".join(f"panda_joint{i}" for i in range(1, 8)), payload_mass=1.0,
                             friction_viscous=0.5, friction_coulomb=0.5),
    }


@lru_cache(maxsize=1)
def _configs() -> dict[str, ManipulatorConfig]:
    return {"default": make_config("default", "the arm of the urdf parameter (by default the shipped 3-link spatial "
                                   "arm, urdf/arm3.urdf), joint friction and a 0.3 kg payload at the tool"),
            **_erd_configs()}


class Manipulator(SystemPlugin):
    """A fully actuated arm from a URDF (the paper's Section 2 remark: fully actuated manipulators are flat)."""

    name = "manipulator"
    description = "fully actuated arm from a URDF (Pinocchio plant, adam-robotics CasADi model); friction + payload"
    default_config = "default"

    def configs(self) -> dict[str, ExperimentConfig]:
        """``default`` (the shipped 3-link arm) and, with example-robot-data installed, ``ur5`` and ``panda``."""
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
        arm = arm_of(config)
        rp = residual_params(config)

        def delta2(q, dq):
            return ca.solve(arm.M(q), residual_torque_expr(arm, q, dq, rp))

        return AnalyticResidual(ResidualStructure(r=2, blocks={2: (1, 2)}), arm.m, {2: delta2},
                                name="manipulator-friction-payload")

    def true_plant(self, config: ExperimentConfig):
        """The true arm simulated by Pinocchio: ``(q, q̇), τ ↦ (q̇, ABA(q, q̇, τ + τ_Δ))``
        (eq. ``joint-dynamics-perturbed``, ``f̄ + Δ`` with the true residual)."""
        return true_plant(arm_of(config), residual_params(config))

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
