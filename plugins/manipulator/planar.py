"""A planar serial arm as URDF text: ``n`` revolute joints about the world ``y`` axis, links along ``x``.

Used to try the plugin on a robot it was not tuned for (a light distal link, small effort limits), the
way a user would hand-write one.  Each link is a uniform thin rod of length ``L`` and mass ``m`` with its
centre of mass at ``L/2``, inertia about it ``m L²/12`` about the two axes across the rod and ``m r²/2``
along it (``r`` = ``radius``).  In the zero configuration the arm points horizontally, so that
gravity (``−z``) loads every joint; rotations about ``y`` move it in the vertical ``x``–``z`` plane.
"""

from __future__ import annotations

from collections.abc import Sequence

#: the planar 4-link arm of the manipulator tests and benchmarks (lengths m, masses kg, efforts N m, rad/s)
FOUR_LINK = {
    "lengths": (0.4, 0.35, 0.3, 0.25),
    "masses": (2.0, 1.5, 1.0, 0.5),
    "efforts": (80.0, 40.0, 15.0, 5.0),
    "velocity": 3.0,
}


def planar_arm_urdf(lengths: Sequence[float], masses: Sequence[float], efforts: Sequence[float],
                     velocity: float | Sequence[float], *, name: str = "planar_arm", radius: float = 0.03,
                     limit: float = 3.14159) -> str:
    """URDF text of a planar arm (module docstring): the nominal model of Assumption 1 for the plugin.

    ``efforts`` and ``velocity`` (one value or one per joint) are the URDF's ``<limit effort velocity>``;
    the position limits are ``±limit`` rad.  The last link's far end carries a massless ``tool`` link.
    """
    n = len(lengths)
    vel = [float(velocity)] * n if isinstance(velocity, (int, float)) else [float(v) for v in velocity]
    if not (len(masses) == len(efforts) == len(vel) == n) or n < 1:
        raise ValueError(f"planar arm: need one length, mass, effort and velocity per link, got {len(lengths)}, "
                         f"{len(masses)}, {len(efforts)}, {len(vel)}")
    if min(lengths) <= 0 or min(masses) <= 0 or min(efforts) <= 0 or min(vel) <= 0:
        raise ValueError("planar arm: lengths, masses, efforts and velocities must be positive")
    parts = [f'<?xml version="1.0"?>\n<robot name="{name}">',
             '  <link name="base"><inertial><origin xyz="0 0 0"/><mass value="5"/>'
             '<inertia ixx="0.05" ixy="0" ixz="0" iyy="0.05" iyz="0" izz="0.05"/></inertial></link>']
    parent, offset = "base", "0 0 0.5"
    for j, (L, m, e, v) in enumerate(zip(lengths, masses, efforts, vel), start=1):
        across = m * L * L / 12 + m * radius * radius / 4
        along = m * radius * radius / 2
        parts.append(f'  <joint name="joint{j}" type="revolute"><parent link="{parent}"/><child link="link{j}"/>'
                     f'<origin xyz="{offset}" rpy="0 0 0"/><axis xyz="0 1 0"/>'
                     f'<limit lower="{-limit}" upper="{limit}" effort="{e:g}" velocity="{v:g}"/></joint>')
        parts.append(f'  <link name="link{j}"><inertial><origin xyz="{L / 2:g} 0 0"/><mass value="{m:g}"/>'
                     f'<inertia ixx="{along:.10g}" ixy="0" ixz="0" iyy="{across:.10g}" iyz="0" izz="{across:.10g}"/>'
                     '</inertial></link>')
        parent, offset = f"link{j}", f"{L:g} 0 0"
    parts.append(f'  <joint name="flange" type="fixed"><parent link="{parent}"/><child link="tool"/>'
                 f'<origin xyz="{offset}"/></joint>')
    parts.append('  <link name="tool"><inertial><origin xyz="0 0 0"/><mass value="0.0"/>'
                 '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>')
    parts.append("</robot>\n")
    return "\n".join(parts)


def four_link_urdf() -> str:
    """The planar 4-link arm (:data:`FOUR_LINK`): lengths 0.4/0.35/0.3/0.25 m, masses 2/1.5/1/0.5 kg, effort
    limits 80/40/15/5 N m, velocity limits 3 rad/s."""
    return planar_arm_urdf(FOUR_LINK["lengths"], FOUR_LINK["masses"], FOUR_LINK["efforts"], FOUR_LINK["velocity"],
                           name="planar_4link")
