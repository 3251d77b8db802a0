<?xml version="1.0"?>
<!-- A Cartesian gantry with a suction cup, for the saypick work cell (four boxes within
     x +-0.43 m, y +-0.44 m, camera 1.45 m above the origin).

     The frame (four posts and two rails along y) stands at x = +-0.66 m, outside the
     camera's view at every height. The bridge rides the rails (y_axis), the carriage runs
     along the bridge (x_axis), the ram slides through the carriage (z_axis) and the wrist
     turns the tool about the vertical (yaw). The beam of the bridge sits 0.11 m behind
     (+y of) the ram, so that at home (y = -0.65) the whole moving part is out of view too.

     Zero pose: the cup face at the world origin. With the base unrotated at the origin,
     the joint values x_axis, y_axis, z_axis are the cup face's world coordinates, and yaw
     is the angle of the cup's x axis about world z. Link `cup` is the cup face, its +z
     axis out of the cup (straight down). -->
<robot name="gantry">
  <material name="frame_gray"><color rgba="0.30 0.31 0.33 1"/></material>
  <material name="axis_orange"><color rgba="0.93 0.47 0.12 1"/></material>
  <material name="ram_silver"><color rgba="0.70 0.71 0.73 1"/></material>
  <material name="tool_gray"><color rgba="0.55 0.55 0.57 1"/></material>
  <material name="cup_black"><color rgba="0.1 0.1 0.1 1"/></material>

  <!-- Posts stop 2 mm above the table, so that the table is not a standing contact. -->
  <link name="frame">
    <inertial><origin xyz="0 -0.04 0.4"/><mass value="60"/>
      <inertia ixx="15" ixy="0" ixz="0" iyy="10" iyz="0" izz="20"/></inertial>
    <visual><origin xyz="-0.66 -0.80 0.351"/><geometry><box size="0.06 0.06 0.698"/></geometry>
      <material name="frame_gray"/></visual>
    <visual><origin xyz="0.66 -0.80 0.351"/><geometry><box size="0.06 0.06 0.698"/></geometry>
      <material name="frame_gray"/></visual>
    <visual><origin xyz="-0.66 0.72 0.351"/><geometry><box size="0.06 0.06 0.698"/></geometry>
      <material name="frame_gray"/></visual>
    <visual><origin xyz="0.66 0.72 0.351"/><geometry><box size="0.06 0.06 0.698"/></geometry>
      <material name="frame_gray"/></visual>
    <visual><origin xyz="-0.66 -0.04 0.73"/><geometry><box size="0.06 1.58 0.06"/></geometry>
      <material name="frame_gray"/></visual>
    <visual><origin xyz="0.66 -0.04 0.73"/><geometry><box size="0.06 1.58 0.06"/></geometry>
      <material name="frame_gray"/></visual>
    <collision><origin xyz="-0.66 -0.80 0.351"/><geometry><box size="0.06 0.06 0.698"/></geometry></collision>
    <collision><origin xyz="0.66 -0.80 0.351"/><geometry><box size="0.06 0.06 0.698"/></geometry></collision>
    <collision><origin xyz="-0.66 0.72 0.351"/><geometry><box size="0.06 0.06 0.698"/></geometry></collision>
    <collision><origin xyz="0.66 0.72 0.351"/><geometry><box size="0.06 0.06 0.698"/></geometry></collision>
    <collision><origin xyz="-0.66 -0.04 0.73"/><geometry><box size="0.06 1.58 0.06"/></geometry></collision>
    <collision><origin xyz="0.66 -0.04 0.73"/><geometry><box size="0.06 1.58 0.06"/></geometry></collision>
  </link>

  <joint name="y_axis" type="prismatic">
    <parent link="frame"/><child link="bridge"/>
    <origin xyz="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-0.68" upper="0.45" effort="3000" velocity="1.5"/>
  </joint>
  <!-- The beam (0.76-0.84 m up) and the two end trucks on the rails. -->
  <link name="bridge">
    <inertial><origin xyz="0 0.11 0.80"/><mass value="15"/>
      <inertia ixx="0.02" ixy="0" ixz="0" iyy="2.5" iyz="0" izz="2.5"/></inertial>
    <visual><origin xyz="0 0.11 0.80"/><geometry><box size="1.40 0.08 0.08"/></geometry>
      <material name="axis_orange"/></visual>
    <visual><origin xyz="-0.66 0.11 0.79"/><geometry><box size="0.10 0.16 0.06"/></geometry>
      <material name="axis_orange"/></visual>
    <visual><origin xyz="0.66 0.11 0.79"/><geometry><box size="0.10 0.16 0.06"/></geometry>
      <material name="axis_orange"/></visual>
    <collision><origin xyz="0 0.11 0.80"/><geometry><box size="1.40 0.08 0.08"/></geometry></collision>
    <collision><origin xyz="-0.66 0.11 0.79"/><geometry><box size="0.10 0.16 0.06"/></geometry></collision>
    <collision><origin xyz="0.66 0.11 0.79"/><geometry><box size="0.10 0.16 0.06"/></geometry></collision>
  </link>

  <joint name="x_axis" type="prismatic">
    <parent link="bridge"/><child link="carriage"/>
    <origin xyz="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.45" upper="0.45" effort="1500" velocity="1.5"/>
  </joint>
  <!-- The ram guide, on the near face of the beam (a 10 mm gap to it). -->
  <link name="carriage">
    <inertial><origin xyz="0 0 0.80"/><mass value="4"/>
      <inertia ixx="0.013" ixy="0" ixz="0" iyy="0.013" iyz="0" izz="0.013"/></inertial>
    <visual><origin xyz="0 0 0.80"/><geometry><box size="0.14 0.12 0.14"/></geometry>
      <material name="axis_orange"/></visual>
    <visual><origin xyz="0 0.065 0.80"/><geometry><box size="0.12 0.01 0.10"/></geometry>
      <material name="axis_orange"/></visual>
    <collision><origin xyz="0 0 0.80"/><geometry><box size="0.14 0.12 0.14"/></geometry></collision>
  </link>

  <joint name="z_axis" type="prismatic">
    <parent link="carriage"/><child link="ram"/>
    <origin xyz="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-0.02" upper="0.55" effort="1500" velocity="1.5"/>
  </joint>
  <!-- The ram frame is at the cup face's height; the ram runs from 0.15 to 0.91 m above it,
       so it stays engaged in the carriage over the whole stroke. -->
  <link name="ram">
    <inertial><origin xyz="0 0 0.53"/><mass value="3"/>
      <inertia ixx="0.15" ixy="0" ixz="0" iyy="0.15" iyz="0" izz="0.0013"/></inertial>
    <visual><origin xyz="0 0 0.53"/><geometry><box size="0.05 0.05 0.76"/></geometry>
      <material name="ram_silver"/></visual>
    <collision><origin xyz="0 0 0.53"/><geometry><box size="0.05 0.05 0.76"/></geometry></collision>
  </link>

  <joint name="yaw" type="revolute">
    <parent link="ram"/><child link="wrist"/>
    <origin xyz="0 0 0.15"/><axis xyz="0 0 1"/>
    <limit lower="-3.1416" upper="3.1416" effort="50" velocity="6.0"/>
  </joint>
  <!-- Motor housing (0.10-0.15 m above the cup face) and a slim tool tube down to the cup. -->
  <link name="wrist">
    <inertial><origin xyz="0 0 -0.04"/><mass value="0.5"/>
      <inertia ixx="0.0005" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.0002"/></inertial>
    <visual><origin xyz="0 0 -0.025"/><geometry><cylinder radius="0.03" length="0.05"/></geometry>
      <material name="tool_gray"/></visual>
    <visual><origin xyz="0 0 -0.085"/><geometry><cylinder radius="0.015" length="0.07"/></geometry>
      <material name="tool_gray"/></visual>
    <collision><origin xyz="0 0 -0.025"/><geometry><cylinder radius="0.03" length="0.05"/></geometry></collision>
    <collision><origin xyz="0 0 -0.085"/><geometry><cylinder radius="0.015" length="0.07"/></geometry></collision>
  </link>

  <joint name="cup_joint" type="fixed">
    <parent link="wrist"/><child link="cup"/>
    <origin xyz="0 0 -0.15" rpy="3.141592653589793 0 0"/>
  </joint>
  <!-- The same cup as the arm's: a 30 mm bellows, lip radius 15 mm. -->
  <link name="cup">
    <inertial><origin xyz="0 0 -0.015"/><mass value="0.05"/>
      <inertia ixx="0.00001" ixy="0" ixz="0" iyy="0.00001" iyz="0" izz="0.00001"/></inertial>
    <visual><origin xyz="0 0 -0.015"/><geometry><cylinder radius="0.018" length="0.03"/></geometry>
      <material name="cup_black"/></visual>
    <collision><origin xyz="0 0 -0.015"/><geometry><cylinder radius="0.018" length="0.03"/></geometry></collision>
  </link>
</robot>
