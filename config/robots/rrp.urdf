<?xml version="1.0"?>
<!-- The paper's RRP arm (docs/derivations.md) as a URDF: the same kinematics as
     ibnlf_ros/core/kinematics.py (RRPKinematics, l1 = 0.3 m) and the same dynamics as
     sim_plant/dynamics.py (RRPDynamics at its defaults: m = 1, 0.85, 1 kg, l2 = 0.4 m,
     f_v = 2, f_c = 1.5), so that Pinocchio on this file reproduces the hand-written model
     (test_urdf_model.py).

     Task coordinates are the position of link3 in base_link, whose x axis (x1) is vertical:
     the fixed joint from world turns base_link's x onto world z, so gravity is world -z.
     joint1 turns about x1; joint2 sits l1 along link1's y and turns about -y; joint3 slides
     along link2's x: p = [q3 c2, l1 c1 - q3 s2 s1, l1 s1 + q3 s2 c1].

     Inertia. The model's M = m3 J^T J + diag(I1 + m2 l1^2, I2, 0), I1 = m1 l1^2 / 4,
     I2 = m2 l2^2 / 4: link3 is a point mass m3 at the tip; link2 is m2 on the joint-2 axis
     with I2 about it and a = m2 l2^2 / 8 = 0.017 about its other two axes (so that its share
     of M11 does not depend on q2, and the tensor is physically valid: Iyy = Ixx + Izz);
     link1 is m1 on the joint-1 axis with I1 - a = 0.0055 about it. -->
<robot name="rrp">
  <link name="world"/>
  <joint name="world_to_base" type="fixed">
    <parent link="world"/>
    <child link="base_link"/>
    <origin xyz="0 0 0" rpy="0 -1.5707963267948966 0"/>
  </joint>
  <link name="base_link"/>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit effort="1000" velocity="100" lower="-1000" upper="1000"/>
    <dynamics damping="2.0" friction="1.5"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0055" ixy="0" ixz="0" iyy="0.00275" iyz="0" izz="0.00275"/>
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0.3 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit effort="1000" velocity="100" lower="-1000" upper="1000"/>
    <dynamics damping="2.0" friction="1.5"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.85"/>
      <inertia ixx="0.017" ixy="0" ixz="0" iyy="0.034" iyz="0" izz="0.017"/>
    </inertial>
  </link>
  <joint name="joint3" type="prismatic">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit effort="1000" velocity="100" lower="-1000" upper="1000"/>
    <dynamics damping="2.0" friction="1.5"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
</robot>
