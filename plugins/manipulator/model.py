"""The arm's rigid-body model from one URDF (the nominal ``f̄_2``, ``h_2`` of Assumptions 1 and 3), in two engines.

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
Pinocchio uses one coordinate per joint as adam does; their position range for the boxes
is one turn, ``[−π, π]``), every other movable joint is made ``fixed`` at its zero
position, ``fixed`` joints stay, and the URDF's defaults (origin, axis) are written out.
Revolute, continuous and prismatic joints are actuated; adam-robotics 0.5 gets prismatic
joints wrong, and :mod:`._adam` corrects it.  After loading, :func:`cross_check` holds the
two engines equal on a few states; any URDF the plugin cannot read faithfully is refused
with a :class:`~flatres.errors.UsageError` naming the joint, its type and the file.
Gravity is ``(0, 0, −g)`` with ``g = 9.80665`` m/s² in both (Pinocchio's default 9.81 is
overridden).  The base is fixed: adam's floating base transform is the identity, its base
velocity zero, and only the joint blocks of its matrices are used.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np
import pinocchio as pin

from flatres.errors import UsageError

G_STANDARD = 9.80665
#: joint types with one coordinate that the plugin can actuate
MOVABLE = ("revolute", "continuous", "prismatic")
#: every joint type of the URDF format; ``fixed`` joints are kept, ``floating`` and ``planar`` ones refused
URDF_JOINT_TYPES = (*MOVABLE, "fixed", "floating", "planar")
#: what the plugin reads, for the messages of its errors
SUPPORTED = ("a fixed-base arm whose joints are revolute, continuous or prismatic (actuated, or fixed at zero "
             "when not selected) or fixed")
#: position limit given to ``continuous`` joints (they have none) in the prepared URDF: wide, it never binds
CONTINUOUS_LIMIT = 1.0e4
#: the position range of a ``continuous`` joint for the data and check boxes (:attr:`Arm.lower`): one turn around 0
CONTINUOUS_RANGE = (-math.pi, math.pi)
SHIPPED_URDF = Path(__file__).resolve().parent / "urdf" / "arm3.urdf"


@dataclass(frozen=True)
class PreparedURDF:
    """A URDF text whose movable joints are exactly the selected ones (:func:`prepare_urdf`).

    ``kinds[j]`` is ``"revolute"`` or ``"prismatic"`` (the unit of ``q_j``: rad or m), ``continuous[j]``
    whether joint ``j`` was ``continuous`` in the file (a revolute joint without limits); ``damping[j]`` and
    ``friction[j]`` the joint's ``<dynamics damping friction>`` (0 where the file gives none; neither engine
    reads them, the true residual's friction may: :func:`flatres_manipulator.residual_params`).
    """

    path: str
    xml: str
    joints: tuple[str, ...]
    kinds: tuple[str, ...]
    continuous: tuple[bool, ...]
    damping: tuple[float, ...] = ()
    friction: tuple[float, ...] = ()


def _numbers(e: ET.Element, attr: str, n: int, default: str, where: str) -> list[float]:
    """The ``n`` finite numbers of attribute ``attr`` of ``e`` (``default`` when it is absent), or a UsageError."""
    text = e.get(attr, default)
    try:
        values = [float(t) for t in text.split()]
    except ValueError:
        values = []
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise UsageError(f"manipulator: {where}: <{e.tag} {attr}={text!r}> is not {n} finite number"
                         f"{'s' if n > 1 else ''}")
    return values


def _complete_origin(parent: ET.Element, where: str) -> None:
    """Write the URDF's default pose (``xyz = rpy = 0``) where ``<origin>`` or its attributes are left out: adam
    0.5 fails on a missing ``<origin>``, Pinocchio takes the identity."""
    o = parent.find("origin")
    if o is None:
        o = ET.SubElement(parent, "origin")
    for attr in ("xyz", "rpy"):
        _numbers(o, attr, 3, "0 0 0", where)
        o.set(attr, o.get(attr, "0 0 0"))


def _check_inertial(link: ET.Element, where: str) -> None:
    """A link's ``<inertial>`` has a mass and the six inertia moments (Pinocchio would otherwise make the link
    massless, with a message on stderr only, and adam refuse the file); its ``<origin>`` is completed."""
    inertial = link.find("inertial")
    if inertial is None:
        return
    mass = inertial.find("mass")
    if mass is None:
        raise UsageError(f"manipulator: {where}: <inertial> has no <mass value=…>")
    if _numbers(mass, "value", 1, "", where)[0] < 0:
        raise UsageError(f"manipulator: {where}: negative mass {mass.get('value')}")
    inertia = inertial.find("inertia")
    if inertia is None:
        raise UsageError(f"manipulator: {where}: <inertial> has no <inertia ixx=… ixy=… ixz=… iyy=… iyz=… izz=…>")
    for attr in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz"):
        if inertia.get(attr) is None:
            raise UsageError(f"manipulator: {where}: <inertia> has no {attr}")
        _numbers(inertia, attr, 1, "", where)
    _complete_origin(inertial, where)


def _prepare_movable(j: ET.Element, kind: str, where: str) -> None:
    """Check a selected joint's ``<axis>`` and ``<limit>`` and make both engines read them alike.

    The axis defaults to the URDF's ``(1, 0, 0)`` and is written normalised (the URDF format asks for a unit
    axis; Pinocchio normalises it, adam 0.5 uses the numbers as given, and their models then differ).  A
    ``revolute`` or ``prismatic`` joint needs ``<limit>`` with ``lower < upper``, ``effort`` and ``velocity`` (the
    URDF format requires it; Pinocchio's parser refuses the file otherwise); a ``continuous`` joint becomes
    ``revolute`` with the limits ``±CONTINUOUS_LIMIT``, which never bind (Pinocchio then uses one coordinate
    for it, as adam does).
    """
    axis = j.find("axis")
    if axis is None:
        axis = ET.SubElement(j, "axis")
    a = np.array(_numbers(axis, "xyz", 3, "1 0 0", where))
    norm = float(np.linalg.norm(a))
    if norm < 1e-9:
        raise UsageError(f"manipulator: {where}: its axis {axis.get('xyz')!r} is zero; a {kind} joint needs a "
                         "direction")
    if axis.get("xyz") is None or abs(norm - 1.0) > 1e-12:
        axis.set("xyz", " ".join(repr(float(v)) for v in a / norm))
    lim = j.find("limit")
    if kind == "continuous":
        j.set("type", "revolute")
        if lim is None:
            lim = ET.SubElement(j, "limit")
        lim.set("lower", str(-CONTINUOUS_LIMIT))
        lim.set("upper", str(CONTINUOUS_LIMIT))
        for attr in ("effort", "velocity"):
            lim.set(attr, lim.get(attr, "0"))
            _numbers(lim, attr, 1, "", where)
        return
    if lim is None:
        raise UsageError(f"manipulator: {where} has no <limit>: the URDF format requires lower, upper, effort and "
                         f"velocity for a {kind} joint (a revolute joint without limits is 'continuous')")
    for attr in ("effort", "velocity"):
        if lim.get(attr) is None:
            raise UsageError(f"manipulator: {where}: <limit> has no {attr} (the URDF format requires it)")
        _numbers(lim, attr, 1, "", where)
    lower, upper = (_numbers(lim, attr, 1, "0", where)[0] for attr in ("lower", "upper"))
    if not lower < upper:
        raise UsageError(f"manipulator: {where}: its position limits [{lower}, {upper}] leave it no motion "
                         "(need lower < upper)")


def prepare_urdf(path: str | os.PathLike, joints: str | list[str] | tuple[str, ...] = "") -> PreparedURDF:
    """Read a URDF and keep movable only the selected joints: the coordinates ``x_1 = q`` of Assumption 1.

    All non-mimic 1-DoF joints by default.

    ``joints``: joint names, a list or one comma-separated string; empty selects every
    ``revolute``, ``continuous`` or ``prismatic`` joint without ``<mimic>``.  Unselected movable
    joints become ``fixed`` at zero (Pinocchio's and adam's zero configuration agree there);
    ``fixed`` joints anywhere in the tree (between two actuated ones, too) are kept.
    Floating and planar joints, and types the URDF format does not know, are refused with a
    :class:`~flatres.errors.UsageError` naming the joint, its type and the file.  The text is made
    explicit where the URDF format has defaults that the two engines read differently
    (:func:`_prepare_movable`, :func:`_complete_origin`, :func:`_check_inertial`).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"manipulator: no URDF at {p}")
    try:
        root = ET.parse(p).getroot()
    except ET.ParseError as e:
        raise UsageError(f"manipulator: {p} is not valid XML: {e}") from None
    if root.tag != "robot":
        raise UsageError(f"manipulator: {p} is not a URDF (root element <{root.tag}>)")
    if isinstance(joints, str):
        wanted = [j.strip() for j in joints.split(",") if j.strip()]
    else:
        wanted = list(joints)
    all_joints: dict[str, ET.Element] = {}
    for j in root.findall("joint"):
        name = j.get("name")
        if not name or name in all_joints:
            what = "a joint without a name" if not name else f"two joints named {name!r}"
            raise UsageError(f"manipulator: {p.name} has {what}")
        all_joints[name] = j
    unknown = [j for j in wanted if j not in all_joints]
    if unknown:
        raise UsageError(f"manipulator: joints {unknown} are not in {p.name}; its joints are {sorted(all_joints)}")
    for name, j in all_joints.items():
        kind = j.get("type")
        if kind not in URDF_JOINT_TYPES:
            raise UsageError(f"manipulator: joint {name!r} of {p} has type {kind!r}, which is not a URDF joint type "
                             f"({', '.join(URDF_JOINT_TYPES)}); the plugin reads {SUPPORTED}")
        if kind in ("floating", "planar"):
            raise UsageError(f"manipulator: joint {name!r} of {p} is {kind}; the plugin reads {SUPPORTED}")
    if not wanted:
        wanted = [n for n, j in all_joints.items() if j.get("type") in MOVABLE and j.find("mimic") is None]
    for name in wanted:
        j = all_joints[name]
        if j.get("type") not in MOVABLE:
            raise UsageError(f"manipulator: joint {name!r} of {p.name} is {j.get('type')} and cannot be actuated; "
                             f"choose among its {', '.join(MOVABLE)} joints")
        if j.find("mimic") is not None:
            raise UsageError(f"manipulator: joint {name} mimics another joint and cannot be actuated on its own")
    if not wanted:
        raise UsageError(f"manipulator: {p.name} has no movable joint; the plugin reads {SUPPORTED}")
    for link in root.findall("link"):
        _check_inertial(link, f"link {link.get('name')!r} of {p.name}")
    kinds, continuous, damping, friction = {}, {}, {}, {}
    for name, j in all_joints.items():
        kind = j.get("type")
        dyn = j.find("dynamics")
        damping[name], friction[name] = 0.0, 0.0
        if dyn is not None:
            where = f"joint {name!r} of {p.name}"
            damping[name] = _numbers(dyn, "damping", 1, "0", where)[0]
            friction[name] = _numbers(dyn, "friction", 1, "0", where)[0]
            if damping[name] < 0 or friction[name] < 0:
                raise UsageError(f"manipulator: {where}: <dynamics damping={dyn.get('damping')!r} "
                                 f"friction={dyn.get('friction')!r}> must not be negative")
        for e in j.findall("dynamics"):  # damping/friction (and vendors' extra attributes) are used by neither engine
            j.remove(e)
        _complete_origin(j, f"joint {name!r} ({kind}) of {p.name}")
        if kind not in MOVABLE:
            continue
        if name not in wanted:
            j.set("type", "fixed")
            for tag in ("axis", "limit", "mimic", "safety_controller", "calibration"):
                for e in j.findall(tag):
                    j.remove(e)
            continue
        _prepare_movable(j, kind, f"joint {name!r} ({kind}) of {p.name}")
        kinds[name] = "prismatic" if kind == "prismatic" else "revolute"
        continuous[name] = kind == "continuous"
    xml = ET.tostring(root, encoding="unicode")
    # Pinocchio's joint order (depth-first over the tree) is the coordinate order of both engines
    order = [n for n in _pinocchio_from_xml(xml, p).names[1:]]
    return PreparedURDF(str(p.resolve()), xml, tuple(order), tuple(kinds[n] for n in order),
                        tuple(continuous[n] for n in order), tuple(damping[n] for n in order),
                        tuple(friction[n] for n in order))


def _pinocchio_from_xml(xml: str, path: Path) -> pin.Model:
    """Pinocchio's model of a prepared URDF text; its parser's refusal becomes a UsageError naming the file."""
    try:
        return pin.buildModelFromXML(xml)
    except (ValueError, RuntimeError) as e:
        raise UsageError(f"manipulator: Pinocchio cannot read {path} as a URDF ({e}; its parser printed the reason "
                         f"on stderr); the plugin reads {SUPPORTED}") from None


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
        """Lower end of the position range of ``q`` (the data and check boxes are drawn inside it): the URDF's
        limit, and ``−π`` for a ``continuous`` joint (:data:`CONTINUOUS_RANGE`: one turn around zero covers every
        configuration of a joint without limits; the wide ``±CONTINUOUS_LIMIT`` of the prepared URDF is only
        there to keep Pinocchio from binding it)."""
        return self._range()[0]

    @property
    def upper(self) -> np.ndarray:
        """Upper end of the position range of ``q``: the URDF's limit, ``+π`` for a ``continuous`` joint
        (:attr:`lower`)."""
        return self._range()[1]

    def _range(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.asarray(self.model.lowerPositionLimit, float).copy()
        hi = np.asarray(self.model.upperPositionLimit, float).copy()
        wraps = np.asarray(self.urdf.continuous, bool)
        lo[wraps], hi[wraps] = CONTINUOUS_RANGE
        return lo, hi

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
    model = _pinocchio_from_xml(prepared.xml, Path(prepared.path))
    if model.nq != model.nv or model.nv != len(prepared.joints):
        raise UsageError(f"manipulator: Pinocchio built nq={model.nq}, nv={model.nv} for "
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
        raise UsageError("manipulator: no link frame after the last joint; name a tool frame")
    return best


def _joint_list(prepared: PreparedURDF) -> str:
    return ", ".join(f"{n} ({'continuous' if c else k})"
                     for n, k, c in zip(prepared.joints, prepared.kinds, prepared.continuous))


def _adam_functions(prepared: PreparedURDF, tool: str, gravity: float):
    """adam's CasADi ``M(q)``, ``h(q, q̇)`` (of ``f̄_2``, ``h_2``) and the tool's ``J(q)``, ``J̇ q̇`` (of ``Δ_2``).

    A failure inside adam or CasADi (a URDF feature adam does not read) becomes a UsageError naming the file
    and its joints.
    """
    try:
        return _adam_functions_raw(prepared, tool, gravity)
    except (RuntimeError, TypeError, AttributeError, KeyError, IndexError, ValueError) as e:
        first = (str(e).strip().splitlines() or [""])[0]
        raise UsageError(f"manipulator: adam-robotics cannot build the CasADi model of {prepared.path} (actuated: "
                         f"{_joint_list(prepared)}; tool {tool!r}): {type(e).__name__}: {first}; the plugin reads "
                         f"{SUPPORTED}") from e


def _adam_functions_raw(prepared: PreparedURDF, tool: str, gravity: float):
    from ._adam import kindyn  # adam with its prismatic joints corrected (see that module)

    kd = kindyn(prepared.xml, list(prepared.joints), gravity)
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
        raise UsageError(f"manipulator: no frame {tool_name!r} in {Path(path).name}")
    if model.frames[model.getFrameId(tool_name)].type != pin.FrameType.BODY:
        raise UsageError(f"manipulator: tool frame {tool_name!r} is not a link of {Path(path).name}")
    Mf, hf, Jf, af = _adam_functions(prepared, tool_name, gravity)
    arm = Arm(prepared, tool_name, gravity, model, Mf, hf, Jf, af)
    cross_check(arm)
    return arm


#: relative tolerance of :func:`cross_check` (the engines agree to about 1e-14 on every arm tested)
CROSS_CHECK_TOL = 1e-8


def cross_check(arm: Arm, n_states: int = 3, tol: float = CROSS_CHECK_TOL) -> float:
    """Hold adam's ``M``, ``h``, tool ``J`` and ``J̇ q̇`` against Pinocchio's CRBA, nonLinearEffects, frame Jacobian
    and classical acceleration on a few states in the position range (the nominal ``f̄_2``, ``h_2`` and the true
    ``Δ_2`` in both engines); a difference above ``tol`` (relative, ``|a − b| / (1 + |b|)``) is a UsageError
    naming the quantity and the joints: the URDF uses something the two engines read differently.

    Returns the largest relative difference found.
    """
    model, data, m = arm.model, arm.model.createData(), arm.m
    fid = arm.tool_frame_id()
    rng = np.random.default_rng(0)
    lo, hi = np.maximum(arm.lower, -math.pi), np.minimum(arm.upper, math.pi)
    worst = 0.0
    for _ in range(n_states):
        q, v = rng.uniform(lo, hi), rng.uniform(-1.0, 1.0, m)
        Mp = pin.crba(model, data, q)
        Mp = np.triu(Mp) + np.triu(Mp, 1).T
        hp = pin.nonLinearEffects(model, data, q, v)
        Jp = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)[:3].reshape(3, m)
        pin.forwardKinematics(model, data, q, v, np.zeros(m))
        ap = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear
        for what, a, b in (("M(q) (CRBA)", arm.M(q), Mp), ("h(q, q̇) (nonLinearEffects)", arm.bias(q, v), hp),
                           (f"the Jacobian of tool {arm.tool}", arm.tool_jacobian(q), Jp),
                           (f"J̇ q̇ of tool {arm.tool}", arm.tool_bias_acc(q, v), ap)):
            a = np.asarray(a, float).reshape(np.shape(b))
            err = float(np.max(np.abs(a - b) / (1.0 + np.abs(b)), initial=0.0))
            if not err <= tol:
                raise UsageError(f"manipulator: adam-robotics and Pinocchio disagree on {what} of {arm.urdf.path} "
                                 f"by {err:.3g} (relative, tolerance {tol:g}) at q = {np.round(q, 4).tolist()}; "
                                 f"actuated: {_joint_list(arm.urdf)}; the plugin reads {SUPPORTED}")
            worst = max(worst, err)
    return worst


def load_arm(urdf: str | os.PathLike, joints: str = "", tool: str = "", gravity: float = G_STANDARD) -> Arm:
    """The arm of a URDF: the nominal model's ``M``, ``h`` of ``f̄_2``/``h_2`` (Assumptions 1 and 3) in both engines.

    Cached by path, modification time, joints, tool and gravity.
    """
    p = Path(urdf).resolve()
    if not p.is_file():
        raise FileNotFoundError(f"manipulator: no URDF at {p}")
    return _load(str(p), p.stat().st_mtime, joints, tool, float(gravity))


# --------------------------------------------------------------------------- the true residual's physics
def _per_joint(v) -> tuple[float, ...] | float:
    return tuple(float(a) for a in v) if isinstance(v, (tuple, list, np.ndarray)) else float(v)


@dataclass(frozen=True)
class ResidualParams:
    """Parameters of the true residual (the plugin's module docstring gives the formula).

    ``viscous`` ``F_v`` (N m s/rad; N s/m for a prismatic joint), ``coulomb`` ``F_c`` (N m; N),
    ``eps`` ``ε`` of the smooth Coulomb law ``F_c tanh(q̇/ε)`` (rad/s; m/s): each one number for every joint or
    a tuple with one per joint; ``payload`` the payload's mass ``m_p`` (kg) at the tool frame's origin.
    """

    viscous: tuple[float, ...] | float
    coulomb: tuple[float, ...] | float
    eps: tuple[float, ...] | float
    payload: float

    def __post_init__(self) -> None:
        for name in ("viscous", "coulomb", "eps"):
            object.__setattr__(self, name, _per_joint(getattr(self, name)))
        if min(np.min(self.viscous), np.min(self.coulomb), self.payload) < 0:
            raise UsageError(f"manipulator: friction coefficients and payload mass must be >= 0, got {self}")
        if not np.min(self.eps) > 0:
            raise UsageError(f"manipulator: the Coulomb smoothing ε must be positive, got {self.eps}")

    def arrays(self, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(F_v, F_c, ε)`` as arrays of the arm's ``m`` joints (a single number repeated)."""
        out = []
        for name in ("viscous", "coulomb", "eps"):
            a = np.asarray(getattr(self, name), float)
            if a.ndim == 0:
                a = np.full(m, float(a))
            if a.shape != (m,):
                raise UsageError(f"manipulator: {name} friction parameter has {a.size} entries for {m} joints")
            out.append(a)
        return out[0], out[1], out[2]


def residual_torque_expr(arm: Arm, q, dq, p: ResidualParams):
    """``τ_Δ(q, q̇) = −F_v q̇ − F_c tanh(q̇/ε) + J(q)ᵀ m_p (g − J̇ q̇)`` as a CasADi expression (adam's ``J``; the
    friction terms joint by joint).

    The true residual is ``Δ_2 = M(q)⁻¹ τ_Δ`` (Definition 1: it reads ``x_1 = q`` and ``x_2 = q̇`` only).
    """
    Fv, Fc, eps = (ca.DM(a) for a in p.arrays(arm.m))
    tau = -Fv * dq - Fc * ca.tanh(dq / eps)
    if p.payload > 0:
        gvec = ca.DM([0.0, 0.0, -arm.gravity])
        tau = tau + p.payload * ca.mtimes(arm.tool_jacobian(q).T, gvec - arm.tool_bias_acc(q, dq))
    return tau


def residual_torque_pin(arm: Arm, data: pin.Data, q: np.ndarray, dq: np.ndarray, p: ResidualParams) -> np.ndarray:
    """``τ_Δ(q, q̇)`` of :func:`residual_torque_expr` (Definition 1's ``Δ_2 = M⁻¹ τ_Δ``), numerically with
    Pinocchio's frame Jacobian and classical acceleration."""
    Fv, Fc, eps = p.arrays(arm.m)
    tau = -Fv * dq - Fc * np.tanh(dq / eps)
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
