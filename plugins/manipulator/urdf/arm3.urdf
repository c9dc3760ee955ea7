<?xml version="1.0"?>
<!--
  flatres' default manipulator: a fully actuated 3-link spatial arm (yaw, shoulder pitch, elbow pitch).

  Links are uniform cylinders: mass m, radius a, length L along the link's x axis (link1: along z),
  inertia about the centre of mass Ixx = m a^2 / 2 (axial), Iyy = Izz = m (3 a^2 + L^2) / 12.
    link1  (turret)    m = 4.0 kg, a = 0.22 m, L = 0.10 m (vertical)
    link2  (upper arm) m = 2.0 kg, a = 0.04 m, L = 0.50 m
    link3  (forearm)   m = 1.5 kg, a = 0.05 m, L = 0.40 m
    tool   (wrist and flange) m = 0.3 kg, a 0.06 m cube, 0.40 m beyond the elbow
  The heavy turret keeps the yaw inertia above 0.1 kg m² when the arm hangs down.
  Home pose q = 0: the upper arm points 0.9 rad below the horizontal, the forearm a further 0.3 rad
  down (joint origins rotated about y), so that gravity is restoring around it (the open-loop
  dynamics are stable there, as for an arm working below its shoulder); q2 > 0 and q3 > 0 lower
  the links further (rotation about y).
  Joint limits: positions +-pi, +-2.0, +-2.5 rad; velocities 3 rad/s; torques 40, 60, 30 N m.
  Joint friction (<dynamics>, read by the true residual only): viscous damping 0.3 N m s/rad and Coulomb
  friction 0.5 N m on every joint.
-->
<robot name="flatres_arm3">
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.15" rpy="0 0 0"/>
      <mass value="5.0"/>
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.05" iyz="0" izz="0.02"/>
    </inertial>
  </link>

  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="40" velocity="3.0"/>
    <dynamics damping="0.3" friction="0.5"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <mass value="4.0"/>
      <inertia ixx="0.05173333" ixy="0" ixz="0" iyy="0.05173333" iyz="0" izz="0.0968"/>
    </inertial>
  </link>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.1" rpy="0 0.9 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="60" velocity="3.0"/>
    <dynamics damping="0.3" friction="0.5"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0.25 0 0" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.0016" ixy="0" ixz="0" iyy="0.04246667" iyz="0" izz="0.04246667"/>
    </inertial>
  </link>

  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.5 0 0" rpy="0 0.3 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.5" upper="2.5" effort="30" velocity="3.0"/>
    <dynamics damping="0.3" friction="0.5"/>
  </joint>

  <link name="link3">
    <inertial>
      <origin xyz="0.2 0 0" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="0.001875" ixy="0" ixz="0" iyy="0.0209375" iyz="0" izz="0.0209375"/>
    </inertial>
  </link>

  <joint name="tool_joint" type="fixed">
    <parent link="link3"/>
    <child link="tool"/>
    <origin xyz="0.4 0 0" rpy="0 0 0"/>
  </joint>

  <link name="tool">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.3"/>
      <inertia ixx="0.00018" ixy="0" ixz="0" iyy="0.00018" iyz="0" izz="0.00018"/>
    </inertial>
  </link>
</robot>
