<?xml version="1.0"?>
<!-- A six-axis arm with the link lengths of a FANUC M-10iA (J1-J2 offset 0.15 m, J2 height
     0.45 m, upper arm 0.60 m, elbow offset 0.20 m, forearm 0.64 m, wrist to flange 0.10 m),
     built from primitives, with a 0.20 m suction tool. Link `cup` is the cup face: its +z
     axis points out of the cup. Zero pose: upper arm vertical, forearm and tool pointing
     forward, which joint_1's origin turns to the base frame's +y (the far side of the
     boxes when the base stands, unrotated, beyond their near edge). -->
<robot name="arm6">
  <material name="base_gray"><color rgba="0.25 0.25 0.27 1"/></material>
  <material name="arm_yellow"><color rgba="0.95 0.78 0.08 1"/></material>
  <material name="tool_gray"><color rgba="0.6 0.6 0.62 1"/></material>
  <material name="cup_black"><color rgba="0.1 0.1 0.1 1"/></material>

  <link name="base_link">
    <inertial><origin xyz="0 0 0.1"/><mass value="40"/>
      <inertia ixx="0.5" ixy="0" ixz="0" iyy="0.5" iyz="0" izz="0.8"/></inertial>
    <visual><origin xyz="0 0 0.1"/><geometry><cylinder radius="0.2" length="0.2"/></geometry>
      <material name="base_gray"/></visual>
    <!-- 2 mm clear of the table, so that the table is not a standing contact -->
    <collision><origin xyz="0 0 0.101"/><geometry><cylinder radius="0.2" length="0.198"/></geometry></collision>
  </link>

  <joint name="joint_1" type="revolute">
    <parent link="base_link"/><child link="link_1"/>
    <origin xyz="0 0 0.2" rpy="0 0 1.5707963267948966"/><axis xyz="0 0 1"/>
    <limit lower="-2.967" upper="2.967" effort="2000" velocity="3.4"/>
  </joint>
  <link name="link_1">
    <inertial><origin xyz="0.05 0 0.12"/><mass value="20"/>
      <inertia ixx="0.3" ixy="0" ixz="0" iyy="0.3" iyz="0" izz="0.3"/></inertial>
    <visual><origin xyz="0 0 0.08"/><geometry><cylinder radius="0.17" length="0.16"/></geometry>
      <material name="arm_yellow"/></visual>
    <visual><origin xyz="0.15 0 0.25" rpy="1.5707963 0 0"/><geometry><cylinder radius="0.1" length="0.24"/></geometry>
      <material name="arm_yellow"/></visual>
    <collision><origin xyz="0 0 0.08"/><geometry><cylinder radius="0.17" length="0.16"/></geometry></collision>
    <collision><origin xyz="0.15 0 0.25" rpy="1.5707963 0 0"/><geometry><cylinder radius="0.1" length="0.24"/></geometry></collision>
  </link>

  <joint name="joint_2" type="revolute">
    <parent link="link_1"/><child link="link_2"/>
    <origin xyz="0.15 0 0.25" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.745" upper="2.618" effort="2000" velocity="3.1"/>
  </joint>
  <link name="link_2">
    <inertial><origin xyz="0 0 0.3"/><mass value="12"/>
      <inertia ixx="0.4" ixy="0" ixz="0" iyy="0.4" iyz="0" izz="0.05"/></inertial>
    <visual><origin xyz="0 0 0.3"/><geometry><box size="0.11 0.14 0.48"/></geometry>
      <material name="arm_yellow"/></visual>
    <collision><origin xyz="0 0 0.3"/><geometry><box size="0.11 0.14 0.48"/></geometry></collision>
  </link>

  <joint name="joint_3" type="revolute">
    <parent link="link_2"/><child link="link_3"/>
    <origin xyz="0 0 0.6" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3.14" upper="3.14" effort="1500" velocity="3.4"/>
  </joint>
  <link name="link_3">
    <inertial><origin xyz="0 0 0.1"/><mass value="6"/>
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.05" iyz="0" izz="0.03"/></inertial>
    <visual><origin xyz="0 0 0" rpy="1.5707963 0 0"/><geometry><cylinder radius="0.08" length="0.16"/></geometry>
      <material name="arm_yellow"/></visual>
    <visual><origin xyz="0 0 0.12"/><geometry><box size="0.12 0.13 0.16"/></geometry>
      <material name="arm_yellow"/></visual>
    <collision><origin xyz="0 0 0" rpy="1.5707963 0 0"/><geometry><cylinder radius="0.08" length="0.16"/></geometry></collision>
    <collision><origin xyz="0 0 0.12"/><geometry><box size="0.12 0.13 0.16"/></geometry></collision>
  </link>

  <joint name="joint_4" type="revolute">
    <parent link="link_3"/><child link="link_4"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-3.316" upper="3.316" effort="300" velocity="4.5"/>
  </joint>
  <link name="link_4">
    <inertial><origin xyz="0.3 0 0"/><mass value="4"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial>
    <visual><origin xyz="0.3 0 0" rpy="0 1.5707963 0"/><geometry><cylinder radius="0.055" length="0.5"/></geometry>
      <material name="arm_yellow"/></visual>
    <collision><origin xyz="0.3 0 0" rpy="0 1.5707963 0"/><geometry><cylinder radius="0.055" length="0.5"/></geometry></collision>
  </link>

  <joint name="joint_5" type="revolute">
    <parent link="link_4"/><child link="link_5"/>
    <origin xyz="0.64 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.443" upper="2.443" effort="300" velocity="4.5"/>
  </joint>
  <link name="link_5">
    <inertial><origin xyz="0.02 0 0"/><mass value="1.5"/>
      <inertia ixx="0.003" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.003"/></inertial>
    <visual><origin xyz="0 0 0" rpy="1.5707963 0 0"/><geometry><cylinder radius="0.05" length="0.12"/></geometry>
      <material name="arm_yellow"/></visual>
    <visual><origin xyz="0.06 0 0" rpy="0 1.5707963 0"/><geometry><cylinder radius="0.04" length="0.06"/></geometry>
      <material name="arm_yellow"/></visual>
    <collision><origin xyz="0 0 0" rpy="1.5707963 0 0"/><geometry><cylinder radius="0.05" length="0.12"/></geometry></collision>
    <collision><origin xyz="0.06 0 0" rpy="0 1.5707963 0"/><geometry><cylinder radius="0.04" length="0.06"/></geometry></collision>
  </link>

  <joint name="joint_6" type="revolute">
    <parent link="link_5"/><child link="link_6"/>
    <origin xyz="0.1 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-6.283" upper="6.283" effort="100" velocity="7.0"/>
  </joint>
  <link name="link_6">
    <inertial><origin xyz="0.08 0 0"/><mass value="0.6"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.002"/></inertial>
    <visual><origin xyz="0.01 0 0" rpy="0 1.5707963 0"/><geometry><cylinder radius="0.04" length="0.02"/></geometry>
      <material name="tool_gray"/></visual>
    <visual><origin xyz="0.095 0 0" rpy="0 1.5707963 0"/><geometry><cylinder radius="0.02" length="0.15"/></geometry>
      <material name="tool_gray"/></visual>
    <collision><origin xyz="0.01 0 0" rpy="0 1.5707963 0"/><geometry><cylinder radius="0.04" length="0.02"/></geometry></collision>
    <collision><origin xyz="0.095 0 0" rpy="0 1.5707963 0"/><geometry><cylinder radius="0.02" length="0.15"/></geometry></collision>
  </link>

  <joint name="cup_joint" type="fixed">
    <parent link="link_6"/><child link="cup"/>
    <origin xyz="0.2 0 0" rpy="0 1.5707963 0"/>
  </joint>
  <link name="cup">
    <inertial><origin xyz="0 0 -0.015"/><mass value="0.05"/>
      <inertia ixx="0.00001" ixy="0" ixz="0" iyy="0.00001" iyz="0" izz="0.00001"/></inertial>
    <visual><origin xyz="0 0 -0.015"/><geometry><cylinder radius="0.018" length="0.03"/></geometry>
      <material name="cup_black"/></visual>
    <collision><origin xyz="0 0 -0.015"/><geometry><cylinder radius="0.018" length="0.03"/></geometry></collision>
  </link>
</robot>
