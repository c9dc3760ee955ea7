"""The arm's rigid-body model from one URDF, in two engines (DESIGN.md §2).

* **Pinocchio** loads the URDF into a ``Model`` (fixed base) and is the numeric truth:
  CRBA ``M(q)``, ``nonLinearEffects`` ``h(q, q̇) = C(q, q̇) q̇ + g(q)``, ABA, RNEA, the tool's
  frame Jacobian and classical acceleration.  It also simulates the *true* plant
  (:class:`PinocchioPlant`, a numeric ``casadi.Callback``).
* **adam-robotics** (CasADi backend) builds the same ``M(q)`` and ``h(q, q̇)`` as SX
  expressions from the same URDF text, so that the nominal blocks ``f̄_2 = M⁻¹(τ − h)``
  (forward dynamics, ABA) and ``h_2 = M q̈ + h`` (inverse dynamics, RNEA) are CasADi
  graphs (exact derivatives for the composer, the NMPC's Hessian and generated C).

Both engines read one *prepared* URDF text (:func:`prepare_urdf`): the selected joints
stay movable (``continuous`` joints become ``revolute`` with wide limits, so that
Pinocchio uses one coordinate per joint as adam does), every other movable joint is
made ``fixed`` at its zero position.  Gravity is ``(0, 0, −g)`` with ``g = 9.80665`` m/s²
in both (Pinocchio's default 9.81 is overridden).  The base is fixed: adam's floating
base transform is the identity, its base velocity zero, and only the joint blocks of
its matrices are used.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np
import pinocchio as pin

G_STANDARD = 9.80665
#: joint types with one coordinate that the plugin can actuate
MOVABLE = ("revolute", "continuous", "prismatic")
#: position limit given to ``continuous`` joints (they have none): wide, it never binds
CONTINUOUS_LIMIT = 1.0e4
SHIPPED_URDF = Path(__file__).resolve().parent / "urdf" / "arm3.urdf"


@dataclass(frozen=True)
class PreparedURDF:
    """A URDF text whose movable joints are exactly the selected ones (:func:`prepare_urdf`)."""

    path: str
    xml: str
    joints: tuple[str, ...]
    kinds: tuple[str, ...]


def prepare_urdf(path: str | os.PathLike, joints: str | list[str] | tuple[str, ...] = "") -> PreparedURDF:
    """Read a URDF and keep movable only the selected joints: the coordinates ``x_1 = q`` of Assumption 1.

    All non-mimic 1-DoF joints by default.

    ``joints``: joint names, a list or one comma-separated string; empty selects every
    ``revolute``, ``continuous`` or ``prismatic`` joint without ``<mimic>``.  Unselected movable
    joints become ``fixed`` at zero (Pinocchio's and adam's zero configuration agree there).
    Floating and planar joints are refused: the plugin is for fixed-base arms.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"manipulator: no URDF at {p}")
    try:
        root = ET.parse(p).getroot()
    except ET.ParseError as e:
        raise ValueError(f"manipulator: {p} is not valid XML: {e}") from None
    if root.tag != "robot":
        raise ValueError(f"manipulator: {p} is not a URDF (root element <{root.tag}>)")
    if isinstance(joints, str):
        wanted = [j.strip() for j in joints.split(",") if j.strip()]
    else:
        wanted = list(joints)
    all_joints = {j.get("name"): j for j in root.findall("joint")}
    unknown = [j for j in wanted if j not in all_joints]
    if unknown:
        raise ValueError(f"manipulator: joints {unknown} are not in {p.name}; its joints are {sorted(all_joints)}")
    for name, j in all_joints.items():
        if j.get("type") in ("floating", "planar"):
            raise ValueError(f"manipulator: joint {name} of {p.name} is {j.get('type')}; the plugin needs a "
                             "fixed-base arm with 1-DoF joints")
    if not wanted:
        wanted = [n for n, j in all_joints.items() if j.get("type") in MOVABLE and j.find("mimic") is None]
    for name in wanted:
        j = all_joints[name]
        if j.get("type") not in MOVABLE:
            raise ValueError(f"manipulator: joint {name} is {j.get('type')}, not one of {MOVABLE}")
        if j.find("mimic") is not None:
            raise ValueError(f"manipulator: joint {name} mimics another joint and cannot be actuated on its own")
    if not wanted:
        raise ValueError(f"manipulator: {p.name} has no movable joint")
    kinds = {}
    for j in all_joints.values():  # damping/friction (and vendors' extra attributes) are used by neither engine
        for e in j.findall("dynamics"):
            j.remove(e)
    for name, j in all_joints.items():
        kind = j.get("type")
        if kind not in MOVABLE:
            continue
        if name not in wanted:
            j.set("type", "fixed")
            for tag in ("axis", "limit", "mimic", "safety_controller", "calibration"):
                for e in j.findall(tag):
                    j.remove(e)
            continue
        if kind == "continuous":
            j.set("type", "revolute")
            lim = j.find("limit")
            if lim is None:
                lim = ET.SubElement(j, "limit")
            lim.set("lower", str(-CONTINUOUS_LIMIT))
            lim.set("upper", str(CONTINUOUS_LIMIT))
            lim.set("effort", lim.get("effort", "0"))
            lim.set("velocity", lim.get("velocity", "0"))
        kinds[name] = "prismatic" if kind == "prismatic" else "revolute"
    xml = ET.tostring(root, encoding="unicode")
    # Pinocchio's joint order (depth-first over the tree) is the coordinate order of both engines
    order = [n for n in pin.buildModelFromXML(xml).names[1:]]
    return PreparedURDF(str(p.resolve()), xml, tuple(order), tuple(kinds[n] for n in order))


@dataclass(frozen=True)
class Arm:
    """One arm in both engines: Pinocchio model and adam's CasADi Functions of the same URDF.

    CasADi Functions (SX): ``M(q)`` (CRBA), ``bias(q, dq)`` (``h = C q̇ + g``, nonLinearEffects),
    ``tool_jacobian(q)`` (3 × m, linear velocity of the tool frame's origin in world axes) and
    ``tool_bias_acc(q, dq)`` (``J̇ q̇``, the tool origin's acceleration at ``q̈ = 0``).
    """

    urdf: PreparedURDF
    tool: str
    gravity: float
    model: pin.Model
    M: ca.Function
    bias: ca.Function
    tool_jacobian: ca.Function
    tool_bias_acc: ca.Function

    @property
    def m(self) -> int:
        """Number of actuated joints (the pure-feedback sub-state size ``m``)."""
        return len(self.urdf.joints)

    @property
    def joints(self) -> tuple[str, ...]:
        """URDF names of the actuated joints, in the order of ``q`` (Assumption 1's ``x_1``)."""
        return self.urdf.joints

    @property
    def lower(self) -> np.ndarray:
        """Lower position limits of ``q`` from the URDF."""
        return np.asarray(self.model.lowerPositionLimit, float).copy()

    @property
    def upper(self) -> np.ndarray:
        """Upper position limits of ``q`` from the URDF."""
        return np.asarray(self.model.upperPositionLimit, float).copy()

    @property
    def velocity_limit(self) -> np.ndarray:
        """Velocity limits of ``q̇`` (``x_2``) from the URDF (0 where it gives none)."""
        return np.asarray(self.model.velocityLimit, float).copy()

    @property
    def effort_limit(self) -> np.ndarray:
        """Torque limits of ``τ`` (``u``) from the URDF (0 where it gives none)."""
        return np.asarray(self.model.effortLimit, float).copy()

    def tool_frame_id(self) -> int:
        """Pinocchio's id of the tool frame, where the true residual's payload sits."""
        return self.model.getFrameId(self.tool)


def pinocchio_model(prepared: PreparedURDF, gravity: float = G_STANDARD) -> pin.Model:
    """Pinocchio's fixed-base ``Model`` of a prepared URDF (the numeric truth of ``f̄``), gravity ``(0, 0, −g)``."""
    model = pin.buildModelFromXML(prepared.xml)
    if model.nq != model.nv or model.nv != len(prepared.joints):
        raise ValueError(f"manipulator: Pinocchio built nq={model.nq}, nv={model.nv} for "
                         f"{len(prepared.joints)} selected joints of {prepared.path}")
    model.gravity.linear = np.array([0.0, 0.0, -gravity])
    return model


def auto_tool(model: pin.Model) -> str:
    """The tool frame of the true residual's payload (Definition 1's ``Δ_2``) when none is named: of the
    link frames fixed to the last joint, the one farthest from it."""
    last = model.njoints - 1
    best, dist = None, -1.0
    for f in model.frames:
        if f.parentJoint == last and f.type == pin.FrameType.BODY:
            d = float(np.linalg.norm(f.placement.translation))
            if d > dist + 1e-12:
                best, dist = f.name, d
    if best is None:  # pragma: no cover - every joint has a child link
        raise ValueError("manipulator: no link frame after the last joint; name a tool frame")
    return best


def _adam_functions(prepared: PreparedURDF, tool: str, gravity: float):
    from adam.casadi import KinDynComputations

    kd = KinDynComputations(prepared.xml, list(prepared.joints),
                            gravity=np.array([0.0, 0.0, -gravity, 0.0, 0.0, 0.0]))
    n = len(prepared.joints)
    q = ca.SX.sym("q", n)
    dq = ca.SX.sym("dq", n)
    H = ca.SX.eye(4)  # fixed base: the base transform is the identity, its velocity zero
    v0 = ca.SX.zeros(6)
    M = kd.mass_matrix_fun()(H, q)[6:, 6:]
    M = 0.5 * (M + M.T)  # symmetric by construction; the average removes rounding asymmetry
    h = kd.bias_force_fun()(H, q, v0, dq)[6:]
    # the tool point's Jacobian and bias acceleration by differentiating adam's forward kinematics
    # (exact; adam's own jacobian_fun mis-shapes the Jacobian of a 2-joint robot in adam 0.5.0)
    p_tool = kd.forward_kinematics_fun(tool)(H, q)[:3, 3]
    J = ca.jacobian(p_tool, q)
    a0 = ca.jtimes(ca.mtimes(J, dq), q, dq)  # d/dt (J q̇) at q̈ = 0: J̇ q̇
    return (ca.Function("M", [q], [M], ["q"], ["M"]),
            ca.Function("bias", [q, dq], [h], ["q", "dq"], ["h"]),
            ca.Function("tool_jacobian", [q], [J], ["q"], ["J"]),
            ca.Function("tool_bias_acc", [q, dq], [a0], ["q", "dq"], ["a0"]))


@lru_cache(maxsize=16)
def _load(path: str, mtime: float, joints: str, tool: str, gravity: float) -> Arm:
    prepared = prepare_urdf(path, joints)
    model = pinocchio_model(prepared, gravity)
    tool_name = tool or auto_tool(model)
    if not model.existFrame(tool_name):
        raise ValueError(f"manipulator: no frame {tool_name!r} in {Path(path).name}")
    if model.frames[model.getFrameId(tool_name)].type != pin.FrameType.BODY:
        raise ValueError(f"manipulator: tool frame {tool_name!r} is not a link of {Path(path).name}")
    Mf, hf, Jf, af = _adam_functions(prepared, tool_name, gravity)
    return Arm(prepared, tool_name, gravity, model, Mf, hf, Jf, af)


def load_arm(urdf: str | os.PathLike, joints: str = "", tool: str = "", gravity: float = G_STANDARD) -> Arm:
    """The arm of a URDF: the nominal model's ``M``, ``h`` of ``f̄_2``/``h_2`` (Assumptions 1 and 3) in both engines.

    Cached by path, modification time, joints, tool and gravity.
    """
    p = Path(urdf).resolve()
    if not p.is_file():
        raise FileNotFoundError(f"manipulator: no URDF at {p}")
    return _load(str(p), p.stat().st_mtime, joints, tool, float(gravity))


# --------------------------------------------------------------------------- the true residual's physics
@dataclass(frozen=True)
class ResidualParams:
    """Parameters of the true residual (the plugin's module docstring gives the formula).

    ``viscous`` ``F_v`` (N m s/rad; N s/m for a prismatic joint), ``coulomb`` ``F_c`` (N m; N),
    ``eps`` ``ε`` of the smooth Coulomb law ``F_c tanh(q̇/ε)`` (rad/s; m/s), ``payload`` the
    payload's mass ``m_p`` (kg) at the tool frame's origin; the same for every joint.
    """

    viscous: float
    coulomb: float
    eps: float
    payload: float

    def __post_init__(self) -> None:
        if min(self.viscous, self.coulomb, self.payload) < 0:
            raise ValueError(f"manipulator: friction coefficients and payload mass must be >= 0, got {self}")
        if not self.eps > 0:
            raise ValueError(f"manipulator: the Coulomb smoothing ε must be positive, got {self.eps}")


def residual_torque_expr(arm: Arm, q, dq, p: ResidualParams):
    """``τ_Δ(q, q̇) = −F_v q̇ − F_c tanh(q̇/ε) + J(q)ᵀ m_p (g − J̇ q̇)`` as a CasADi expression (adam's ``J``).

    The true residual is ``Δ_2 = M(q)⁻¹ τ_Δ`` (Definition 1: it reads ``x_1 = q`` and ``x_2 = q̇`` only).
    """
    tau = -p.viscous * dq - p.coulomb * ca.tanh(dq / p.eps)
    if p.payload > 0:
        gvec = ca.DM([0.0, 0.0, -arm.gravity])
        tau = tau + p.payload * ca.mtimes(arm.tool_jacobian(q).T, gvec - arm.tool_bias_acc(q, dq))
    return tau


def residual_torque_pin(arm: Arm, data: pin.Data, q: np.ndarray, dq: np.ndarray, p: ResidualParams) -> np.ndarray:
    """``τ_Δ(q, q̇)`` of :func:`residual_torque_expr` (Definition 1's ``Δ_2 = M⁻¹ τ_Δ``), numerically with
    Pinocchio's frame Jacobian and classical acceleration."""
    tau = -p.viscous * dq - p.coulomb * np.tanh(dq / p.eps)
    if p.payload > 0:
        fid = arm.tool_frame_id()
        model = arm.model
        J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)[:3]
        pin.forwardKinematics(model, data, q, dq, np.zeros(model.nv))
        a0 = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear
        tau = tau + p.payload * J.T @ (np.array([0.0, 0.0, -arm.gravity]) - a0)
    return tau


class PinocchioPlant(ca.Callback):
    """The true arm ``ẋ_p = (q̇, ABA(q, q̇, τ + τ_Δ(q, q̇)))`` simulated by Pinocchio (eq. ``joint-dynamics-perturbed``).

    ABA is linear in the torque, so ``ABA(q, q̇, τ + τ_Δ) = f̄_2(q, q̇, τ) + M(q)⁻¹ τ_Δ = f̄_2 + Δ_2``:
    the same plant as the nominal model plus the true residual, evaluated by another engine.
    A numeric Callback (no derivatives): it is simulated, never differentiated.
    Keep a reference to it while a Function that calls it is alive (CasADi's rule for Callbacks);
    :func:`true_plant` caches them.
    """

    def __init__(self, name: str, arm: Arm, params: ResidualParams):
        ca.Callback.__init__(self)
        self.arm, self.params = arm, params
        self.data = arm.model.createData()
        self.n = arm.m
        self.construct(name, {})

    def get_n_in(self):
        return 2

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ("xp", "up")[i]

    def get_name_out(self, i):
        return "xpdot"

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(2 * self.n if i == 0 else self.n, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(2 * self.n, 1)

    def has_eval_buffer(self):
        return True

    def eval_buffer(self, arg, res):
        """``ẋ_p = (q̇, ABA(q, q̇, τ + τ_Δ))`` into the output buffer (eq. ``joint-dynamics-perturbed``)."""
        n = self.n
        x = np.frombuffer(arg[0], dtype=np.float64)
        tau = np.frombuffer(arg[1], dtype=np.float64)
        out = np.frombuffer(res[0], dtype=np.float64)
        q, dq = x[:n].copy(), x[n:].copy()
        tau_d = residual_torque_pin(self.arm, self.data, q, dq, self.params)
        out[:n] = dq
        out[n:] = pin.aba(self.arm.model, self.data, q, dq, tau + tau_d)
        return 0


_PLANTS: dict = {}


def true_plant(arm: Arm, params: ResidualParams) -> PinocchioPlant:
    """The :class:`PinocchioPlant` (eq. ``joint-dynamics-perturbed``) of an arm and residual parameters, cached
    (Callbacks must stay alive)."""
    key = (arm.urdf.path, arm.urdf.xml, arm.tool, arm.gravity, params)
    if key not in _PLANTS:
        _PLANTS[key] = PinocchioPlant(f"pinocchio_plant_{len(_PLANTS)}", arm, params)
    return _PLANTS[key]
