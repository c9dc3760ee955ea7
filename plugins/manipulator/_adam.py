"""adam-robotics' CasADi model of a URDF, with its prismatic joints done as the URDF specification says.

adam-robotics 0.5 (the version this project pins) mishandles a ``prismatic`` joint in two ways;
both were found by holding its ``M(q)`` and ``h(q, q̇)`` against Pinocchio's CRBA and
``nonLinearEffects`` on an arm with one revolute and one prismatic joint:

1. **Motion subspace of the wrong size.**  ``StdJoint.motion_subspace`` stacks the axis with three
   ``zeros(3)`` blocks, a 12 × 1 column instead of the 6 × 1 ``S = (a; 0)`` (adam's spatial
   vectors are ``(linear; angular)``), so every algorithm fails inside CasADi with
   ``Matrix product with incompatible dimensions. Lhs is 6x6 and rhs is 12x1``.
2. **Axis in the wrong frame.**  ``SpatialMath.H_prismatic_joint`` places the child at
   ``p = xyz + q a``, but the URDF gives the axis ``a`` in the *joint* frame, which the joint's
   ``<origin rpy>`` rotates: the child's origin is ``p = xyz + q R(rpy) a``.  The two agree only
   when ``rpy = 0``; with the subspace patched alone, ``M`` still differed from CRBA by 0.38 %
   (relative) on the test's revolute–prismatic arm, whose slide's joint frame is rotated, and the
   Jacobian of a vertical lift whose joint frame is turned by 90° pointed sideways.

:class:`PrismaticFixedJoint` overrides exactly these three methods for prismatic joints and
delegates every other joint type to adam unchanged, so a revolute-only arm (the shipped one)
gets adam's own expressions, bit for bit.  :func:`kindyn` builds adam's
``KinDynComputations`` and replaces its rigid-body algorithms with ones over this joint class;
everything downstream (CRBA, RNEA, forward kinematics) is still adam's code.  The tests hold the
result equal to Pinocchio to 1e-10 (``tests/test_manipulator_joints.py``).
"""

from __future__ import annotations

import numpy as np
from adam.casadi import KinDynComputations
from adam.core import RBDAlgorithms
from adam.model import Model
from adam.model.std_factories.std_joint import StdJoint
from adam.model.std_factories.std_model import URDFModelFactory


class PrismaticFixedJoint(StdJoint):
    """adam's joint with the URDF's prismatic semantics: child origin ``xyz + q R(rpy) a``, subspace ``(a; 0)``.

    The joint transform enters the nominal ``M(q)`` (CRBA) and bias ``h(q, q̇)`` of ``f̄_2`` and
    ``h_2`` (Assumptions 1 and 3 for the arm).
    """

    def __init__(self, joint, math, idx=None) -> None:
        super().__init__(joint, math, idx)
        if self.type == "prismatic":
            # the joint axis in the parent link's axes: the direction in which q moves the child's origin
            self._parent_axis = self.math.R_from_RPY(self.origin.rpy) @ self.axis

    def homogeneous(self, q):
        """The child link's pose in the parent's frame, ``[R(rpy), xyz + q R(rpy) a]`` for a prismatic joint."""
        if self.type == "prismatic":
            return self.math.H_prismatic_joint(self.origin.xyz, self.origin.rpy, self._parent_axis, q)
        return super().homogeneous(q)

    def spatial_transform(self, q):
        """The motion transform from the parent's frame to the child's (the inverse of :meth:`homogeneous`)."""
        if self.type == "prismatic":
            return self.math.X_prismatic_joint(self.origin.xyz, self.origin.rpy, self._parent_axis, q)
        return super().spatial_transform(q)

    def motion_subspace(self):
        """``S = (a; 0)`` (6 × 1, linear part first, in the child's axes) for a prismatic joint."""
        if self.type == "prismatic":
            z = self.math.zeros(1)
            return self.math.vertcat(self.axis[0], self.axis[1], self.axis[2], z, z, z)
        return super().motion_subspace()


class _Factory(URDFModelFactory):
    """adam's URDF factory whose joints are :class:`PrismaticFixedJoint`."""

    def build_joint(self, joint) -> PrismaticFixedJoint:
        return PrismaticFixedJoint(joint, self.math)


def kindyn(xml: str, joints: list[str], gravity: float) -> KinDynComputations:
    """adam's CasADi ``KinDynComputations`` of a URDF text (the nominal ``M``, ``h`` of ``f̄_2``, ``h_2``), gravity
    ``(0, 0, −g)``, with :class:`PrismaticFixedJoint` in place of adam's joint class."""
    kd = KinDynComputations(xml, list(joints), gravity=np.array([0.0, 0.0, -gravity, 0.0, 0.0, 0.0]))
    math = kd.rbdalgos.math
    model = Model.build(factory=_Factory(xml, math), joints_name_list=list(joints))
    kd.rbdalgos = RBDAlgorithms(model=model, math=math)
    kd.NDoF = kd.rbdalgos.NDoF
    return kd
