"""MuJoCo as the arm's real plant: an independent physics engine reading the same URDF as the nominal model.

:class:`MujocoPlant` is an :class:`~flatres.plant.ExternalPlant` over the arm's plant view ``(q, q̇), τ``
(eq. ``joint-dynamics-perturbed``'s ``x_p⁺ = Φ_dt(x_p, u_p)``, the torque held over ``dt``).  It loads the
*prepared* URDF (:func:`flatres_manipulator.model.prepare_urdf`: the selected joints movable, the others fixed,
``<dynamics>`` removed) into MuJoCo (:func:`mujoco_xml`: visual and collision geometry dropped, inertias taken from
``<inertial>`` only, none inferred from geometry or balanced), applies the torque as generalised forces
(``qfrc_applied``) and steps MuJoCo's own integrator (``implicitfast`` by default) at its own time step (1 ms by
default) under the zero-order hold.  Its joint effects are MuJoCo's, not flatres':

* ``dof_damping`` ``d_j``: viscous damping ``−d_j q̇_j`` (lower-triangular: it reads ``x_2 = q̇``);
* ``dof_frictionloss`` ``f_j``: dry (Coulomb) friction, a constraint that MuJoCo's solver resolves (lower-
  triangular in ``(q, q̇)`` while the joint slides);
* ``dof_armature`` ``a_j``: rotor inertia added to the diagonal of ``M(q)``, so that
  ``q̈ = (M(q) + A)⁻¹ (τ − h)`` and the residual ``q̈ − f̄_2`` depends on ``τ``: not lower-triangular
  (Definition 1).

The plant has no hidden state: a step is a function of ``(q, q̇, τ)`` alone (MuJoCo's warm start is disabled).
Contacts and joint limits are disabled: the nominal model has neither, and the data and references stay inside
the limits.

:func:`engine_cross_check` holds MuJoCo and the nominal model equal with the three effects at zero: one step of
the data's period from random states of the data box, with the same integrator (RK4 at MuJoCo's time step) in
both engines, so that the difference is the engines' physics, not their integrators; a difference above the
tolerance is refused naming the joint with the largest one.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from flatres.errors import UsageError
from flatres.plant import ExternalPlant

try:  # the extra flatres[mujoco]
    import mujoco
except ImportError as e:  # pragma: no cover - the plugin refuses before importing this module
    raise UsageError("flatres_manipulator.mujoco_plant needs MuJoCo: pip install 'flatres[mujoco]'") from e

__all__ = ["MujocoSettings", "MujocoPlant", "CrossCheck", "mujoco_xml", "mujoco_model", "engine_cross_check",
           "INTEGRATORS", "CROSS_CHECK_TOL"]

#: MuJoCo's integrators by their MJCF names
INTEGRATORS = {"euler": mujoco.mjtIntegrator.mjINT_EULER, "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
               "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST, "rk4": mujoco.mjtIntegrator.mjINT_RK4}
#: the engine cross-check's tolerance on the one-step state difference (rad and rad/s; m and m/s)
CROSS_CHECK_TOL = 1e-6


@dataclass(frozen=True)
class MujocoSettings:
    """What the MuJoCo plant is built from: the prepared URDF text and its joints (in the order of ``q``), gravity
    ``g`` (m/s², along −z), per-joint ``damping`` (N m s/rad), ``frictionloss`` (N m) and ``armature`` (kg m²)
    (N s/m, N and kg on a prismatic joint), MuJoCo's ``timestep`` (s) and ``integrator`` (:data:`INTEGRATORS`)."""

    xml: str
    path: str
    joints: tuple[str, ...]
    gravity: float
    damping: tuple[float, ...]
    frictionloss: tuple[float, ...]
    armature: tuple[float, ...]
    timestep: float = 1e-3
    integrator: str = "implicitfast"

    def __post_init__(self) -> None:
        m = len(self.joints)
        for name in ("damping", "frictionloss", "armature"):
            v = tuple(float(a) for a in getattr(self, name))
            if len(v) != m or not all(math.isfinite(a) and a >= 0 for a in v):
                raise UsageError(f"manipulator: MuJoCo {name} {list(v)} must be {m} finite numbers >= 0, one per "
                                 f"joint ({', '.join(self.joints)})")
            object.__setattr__(self, name, v)
        if not (math.isfinite(self.timestep) and self.timestep > 0):
            raise UsageError(f"manipulator: mujoco_timestep = {self.timestep!r} must be a positive time (s)")
        if self.integrator not in INTEGRATORS:
            raise UsageError(f"manipulator: mujoco_integrator = {self.integrator!r}; choose one of "
                             f"{', '.join(INTEGRATORS)}")

    def without_extras(self, integrator: str | None = None) -> MujocoSettings:
        """The same arm with damping, frictionloss and armature at zero (the cross-check's pair), optionally with
        another integrator."""
        z = (0.0,) * len(self.joints)
        return MujocoSettings(self.xml, self.path, self.joints, self.gravity, z, z, z, self.timestep,
                              integrator or self.integrator)


def mujoco_xml(prepared_xml: str) -> str:
    """The prepared URDF text (:func:`flatres_manipulator.model.prepare_urdf`) as MuJoCo reads it: every
    ``<visual>`` and ``<collision>`` removed (no meshes to find; the plant has no contacts), and MuJoCo's URDF
    compiler told to infer nothing: ``inertiafromgeom="false"`` (a link's mass and inertia are its ``<inertial>``,
    as Pinocchio reads them), ``balanceinertia="false"`` (an inertia that violates the triangle inequality is
    refused, not changed), ``fusestatic="false"`` and ``discardvisual="true"``."""
    root = ET.fromstring(prepared_xml)
    for link in root.findall("link"):
        for tag in ("visual", "collision"):
            for e in link.findall(tag):
                link.remove(e)
    for e in root.findall("mujoco"):
        root.remove(e)
    mj = ET.SubElement(root, "mujoco")
    ET.SubElement(mj, "compiler", {"discardvisual": "true", "fusestatic": "false", "inertiafromgeom": "false",
                                   "balanceinertia": "false", "angle": "radian"})
    return ET.tostring(root, encoding="unicode")


def mujoco_model(s: MujocoSettings) -> tuple[mujoco.MjModel, np.ndarray, np.ndarray]:
    """MuJoCo's model of the settings, with the ``qpos`` and ``dof`` addresses of the arm's joints (in the order of
    ``q``): gravity ``(0, 0, −g)``, the per-joint damping, frictionloss and armature, the time step and integrator;
    contacts, joint limits and the warm start disabled (module docstring).  A URDF that MuJoCo cannot compile is
    refused naming the file and MuJoCo's reason."""
    try:
        model = mujoco.MjModel.from_xml_string(mujoco_xml(s.xml))
    except ValueError as e:
        raise UsageError(f"manipulator: MuJoCo cannot read {s.path} as a URDF: {e}") from None
    names = [model.joint(i).name for i in range(model.njnt)]
    missing = [j for j in s.joints if j not in names]
    extra = [n for n in names if n not in s.joints]
    if missing or extra:
        raise UsageError(f"manipulator: MuJoCo's model of {s.path} has the joints {names}, the nominal model "
                         f"{list(s.joints)}; MuJoCo's URDF import "
                         + (f"dropped {missing}" if missing else f"added {extra}"))
    ids = [model.joint(j).id for j in s.joints]
    if any(int(model.jnt_type[i]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
           for i in ids):
        raise UsageError(f"manipulator: MuJoCo's model of {s.path} has a joint that is neither hinge nor slide")
    qadr = np.array([model.jnt_qposadr[i] for i in ids], int)
    vadr = np.array([model.jnt_dofadr[i] for i in ids], int)
    model.opt.gravity[:] = [0.0, 0.0, -float(s.gravity)]
    model.opt.timestep = float(s.timestep)
    model.opt.integrator = int(INTEGRATORS[s.integrator])
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_LIMIT
                                  | mujoco.mjtDisableBit.mjDSBL_WARMSTART)
    model.dof_damping[vadr] = s.damping
    model.dof_frictionloss[vadr] = s.frictionloss
    model.dof_armature[vadr] = s.armature
    return model, qadr, vadr


class MujocoPlant(ExternalPlant):
    """The arm on MuJoCo (module docstring): ``x_p = (q, q̇)``, ``u_p = τ`` held over ``dt`` while MuJoCo takes
    ``ceil(dt / timestep)`` steps of ``dt / ceil(dt / timestep)`` with its own integrator (eq.
    ``joint-dynamics-perturbed``'s ``Φ_dt``)."""

    def __init__(self, settings: MujocoSettings, seed: int = 0):
        self.settings = settings
        self.model, self._qadr, self._vadr = mujoco_model(settings)
        self._new_data()
        m = len(settings.joints)
        self.state_names = tuple(f"q{j + 1}" for j in range(m)) + tuple(f"dq{j + 1}" for j in range(m))
        self.input_names = tuple(f"tau{j + 1}" for j in range(m))
        effects = [f"{k} {'on' if any(getattr(settings, k)) else 'off'}"
                   for k in ("damping", "frictionloss", "armature")]
        self.description = (f"MuJoCo {mujoco.__version__}, {settings.integrator} at {settings.timestep:g} s, "
                            + ", ".join(effects))
        super().__init__(seed=seed)

    def _new_data(self) -> None:
        self.data = mujoco.MjData(self.model)
        self._views = (self.data.qpos, self.data.qvel, self.data.qfrc_applied)
        self._h = float(self.model.opt.timestep)

    def __getstate__(self):  # MjModel/MjData are rebuilt from the settings in another process
        d = dict(self.__dict__)
        for k in ("model", "data", "_qadr", "_vadr", "_views", "_h"):
            d.pop(k, None)
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self.model, self._qadr, self._vadr = mujoco_model(self.settings)
        self._new_data()

    def with_conditions(self, conditions=None, seed=None):
        """A fresh plant (its own ``MjData``); the MuJoCo plant knows no conditions."""
        new = super().with_conditions(conditions, seed)
        new.model = mujoco_model(self.settings)[0]
        new._new_data()
        return new

    def initial(self, x_p, rng):
        """The native state is the plant-view state ``(q, q̇)`` (no hidden state)."""
        return np.asarray(x_p, float).copy()

    def step(self, native, u_p, dt):
        """``(q, q̇)`` after ``dt`` with ``τ = u_p`` applied as generalised forces and held."""
        model, data = self.model, self.data
        m = len(self._vadr)
        x = np.asarray(native, float)
        n = max(1, int(math.ceil(dt / self.settings.timestep - 1e-9)))
        h = dt / n
        if h != self._h:
            model.opt.timestep = self._h = h
        # the whole state of this model: no actuators, no warm start (module docstring); mj_resetData is not needed
        data.time = 0.0
        qpos, qvel, qfrc = self._views
        qpos[self._qadr] = x[:m]
        qvel[self._vadr] = x[m:]
        qfrc[self._vadr] = u_p
        mujoco.mj_step(model, data, nstep=n)
        out = np.empty(2 * m)
        out[:m] = qpos[self._qadr]
        out[m:] = qvel[self._vadr]
        return out

    def view(self, native):
        """The native state is ``(q, q̇)``."""
        return native


@lru_cache(maxsize=16)
def cached_plant(settings: MujocoSettings) -> MujocoPlant:
    """One :class:`MujocoPlant` per settings (the pipeline asks for the true plant often)."""
    return MujocoPlant(settings)


@dataclass(frozen=True)
class CrossCheck:
    """The engine cross-check's result: the largest one-step difference per joint (``q`` and ``q̇`` together),
    the worst joint, and the same difference with MuJoCo's own integrator (information: the integrators'
    difference, not the engines')."""

    joints: tuple[str, ...]
    per_joint: tuple[float, ...]
    own_integrator: tuple[float, ...]
    n_states: int
    dt: float
    timestep: float
    integrator: str
    tol: float

    @property
    def worst(self) -> float:
        """The largest one-step state difference (RK4 in both engines)."""
        return float(max(self.per_joint))

    @property
    def worst_joint(self) -> str:
        """The joint with the largest difference."""
        return self.joints[int(np.argmax(self.per_joint))]

    @property
    def ok(self) -> bool:
        """Whether the engines agree within the tolerance."""
        return self.worst <= self.tol

    def table(self) -> str:
        """The report ``flatres check manipulator --config mujoco`` prints."""
        lines = [f"engine cross-check (MuJoCo against the nominal model, damping, frictionloss and armature at zero): "
                 f"one step of {self.dt:g} s from {self.n_states} states of the data box, RK4 at {self.timestep:g} s "
                 f"in both engines",
                 f"  {'joint':24s} {'max |Δx|':>12s} {f'{self.integrator} (info)':>22s}"]
        for j, a, b in zip(self.joints, self.per_joint, self.own_integrator):
            lines.append(f"  {j:24s} {a:12.3g} {b:22.3g}")
        verdict = (f"agree: {self.worst:.3g} <= {self.tol:g}" if self.ok else
                   f"DISAGREE: {self.worst:.3g} > {self.tol:g} at joint {self.worst_joint}")
        lines.append(f"  {verdict}")
        return "\n".join(lines)


def engine_cross_check(settings: MujocoSettings, system, x_low, x_high, u_low, u_high, dt: float, u_hold=None,
                       n_states: int = 200, seed: int = 0, tol: float = CROSS_CHECK_TOL) -> CrossCheck:
    """One step of ``dt`` from ``n_states`` random states ``x ~ U[x_low, x_high]`` (the data box) with torques
    ``U[u_low, u_high]``, around ``u_hold(x)`` when it is given (the data's inputs), on MuJoCo with damping,
    frictionloss and armature at zero and on the nominal model's plant ``f̄`` (Assumption 1), both with RK4 at
    MuJoCo's time step (the nominal step by :func:`flatres.simulate.rk4_step`, CasADi); the largest
    ``|Δq_j|, |Δq̇_j|`` per joint.  The same with MuJoCo's own integrator is reported beside it."""
    from flatres.simulate import rk4_step

    rng = np.random.default_rng(seed)
    x_low, x_high, u_low, u_high = (np.asarray(a, float) for a in (x_low, x_high, u_low, u_high))
    X = rng.uniform(x_low, x_high, size=(n_states, x_low.size))
    U = rng.uniform(u_low, u_high, size=(n_states, u_low.size))
    if u_hold is not None:
        U = U + np.asarray(u_hold.map(n_states)(X.T)).T
    n = max(1, int(math.ceil(dt / settings.timestep - 1e-9)))
    nominal = np.asarray(rk4_step(system.plant_dynamics(), dt, n).map(n_states)(X.T, U.T)).T
    m = len(settings.joints)
    out = []
    for integ in ("rk4", settings.integrator):
        plant = MujocoPlant(settings.without_extras(integ))
        Xm = np.vstack([plant.step(X[k], U[k], dt) for k in range(n_states)])
        d = np.abs(Xm - nominal)
        d = np.where(np.isfinite(d), d, np.inf)
        out.append(tuple(float(max(d[:, j].max(), d[:, m + j].max())) for j in range(m)))
    return CrossCheck(settings.joints, out[0], out[1], n_states, float(dt), settings.timestep, settings.integrator,
                      tol)
