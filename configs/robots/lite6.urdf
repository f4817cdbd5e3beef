<?xml version="1.0"?>
<!--
  UFACTORY Lite 6 for wosplan's simulator, written by hand (not a manufacturer file).
  "FACTS.md B3", "FACTS B6" etc.: that section of docs/robots/FACTS.md (numbers with sources).
  Kinematics: joint origins of xarm_ros2 lite6 default kinematics (FACTS.md B3); all axes z.
  Limits: FACTS.md B4, xarm_ros2 "limited" ranges (J1, J4, J6 +-0.99*pi; J2 +-150 deg;
  J3 -3.5 deg .. 0.99*pi; J5 +-124 deg); velocity 3.14 rad/s (B5); effort 50/50/32/32/32/20 N m (B5).
  Geometry: simple cylinders and boxes. Masses and inertias: plausible values (total about 7 kg,
  FACTS B6 "7.2 kg" is third-party), inertias of uniform solids of the shapes; not identified data.
  Gripper: a simple two-finger parallel gripper on link_eef, TCP frame link_tcp at z 0.0836 m
  (the Lite gripper's TCP, FACTS B7); finger travel 0 .. 0.02 m each (chosen, plausible). The
  fingers' inner faces meet at q = 0, so the opening between the pads is the sum of the two finger
  positions (0 .. 0.04 m), as wosplan's gripper width; the pads span z 0.05 .. 0.09 m of link_eef,
  around the TCP.
-->
<robot name="lite6">
  <material name="white"><color rgba="0.92 0.92 0.92 1"/></material>
  <material name="grey"><color rgba="0.35 0.35 0.38 1"/></material>
  <material name="dark"><color rgba="0.15 0.15 0.15 1"/></material>
  <link name="link_base">
    <inertial>
      <origin xyz="0 0 0.08" rpy="0 0 0"/>
      <mass value="1.8"/>
      <inertia ixx="0.006761" ixy="0" ixz="0" iyy="0.006761" iyz="0" izz="0.003803"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.09" rpy="0 0 0"/>
      <geometry><cylinder radius="0.065" length="0.18"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.09" rpy="0 0 0"/>
      <geometry><cylinder radius="0.065" length="0.18"/></geometry>
    </collision>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="link_base"/>
    <child link="link1"/>
    <origin xyz="0 0 0.2435" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.110177" upper="3.110177" effort="50" velocity="3.14"/>
    <dynamics damping="0.1" friction="0.0"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0 0 -0.02" rpy="0 0 0"/>
      <mass value="1.4"/>
      <inertia ixx="0.00247" ixy="0" ixz="0" iyy="0.00247" iyz="0" izz="0.002118"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.02" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.11"/></geometry>
      <material name="white"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.02" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.11"/></geometry>
    </collision>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0" rpy="1.5708 -1.5708 3.1416"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.617990" upper="2.617990" effort="50" velocity="3.14"/>
    <dynamics damping="0.1" friction="0.0"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0.1 0 0" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="0.001412" ixy="0" ixz="0" iyy="0.00925" iyz="0" izz="0.009063"/>
    </inertial>
    <visual>
      <origin xyz="0.1 0 0" rpy="0 0 0"/>
      <geometry><box size="0.26 0.07 0.08"/></geometry>
      <material name="white"/>
    </visual>
    <collision>
      <origin xyz="0.1 0 0" rpy="0 0 0"/>
      <geometry><box size="0.26 0.07 0.08"/></geometry>
    </collision>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.2002 0 0" rpy="-3.1416 0 1.5708"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.061087" upper="3.110177" effort="32" velocity="3.14"/>
    <dynamics damping="0.1" friction="0.0"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0.07 -0.09 0" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.00661" ixy="0" ixz="0" iyy="0.00136" iyz="0" izz="0.00725"/>
    </inertial>
    <visual>
      <origin xyz="0.04 0 0" rpy="0 0 0"/>
      <geometry><box size="0.12 0.07 0.07"/></geometry>
      <material name="white"/>
    </visual>
    <collision>
      <origin xyz="0.04 0 0" rpy="0 0 0"/>
      <geometry><box size="0.12 0.07 0.07"/></geometry>
    </collision>
    <visual>
      <origin xyz="0.087 -0.12 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.04" length="0.19"/></geometry>
      <material name="white"/>
    </visual>
    <collision>
      <origin xyz="0.087 -0.12 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.04" length="0.19"/></geometry>
    </collision>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0.087 -0.22761 0" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.110177" upper="3.110177" effort="32" velocity="3.14"/>
    <dynamics damping="0.1" friction="0.0"/>
  </joint>
  <link name="link4">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.6"/>
      <inertia ixx="0.00056" ixy="0" ixz="0" iyy="0.00056" iyz="0" izz="0.00048"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.08"/></geometry>
      <material name="white"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.08"/></geometry>
    </collision>
  </link>
  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0 0" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.164200" upper="2.164200" effort="32" velocity="3.14"/>
    <dynamics damping="0.1" friction="0.0"/>
  </joint>
  <link name="link5">
    <inertial>
      <origin xyz="0 0.03 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.0003573" ixy="0" ixz="0" iyy="0.0003573" iyz="0" izz="0.0003063"/>
    </inertial>
    <visual>
      <origin xyz="0 0.031 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.035" length="0.07"/></geometry>
      <material name="white"/>
    </visual>
    <collision>
      <origin xyz="0 0.031 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.035" length="0.07"/></geometry>
    </collision>
  </link>
  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0.0625 0" rpy="-1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.110177" upper="3.110177" effort="20" velocity="3.14"/>
    <dynamics damping="0.1" friction="0.0"/>
  </joint>
  <link name="link6">
    <inertial>
      <origin xyz="0 0 -0.01" rpy="0 0 0"/>
      <mass value="0.2"/>
      <inertia ixx="5.787e-05" ixy="0" ixz="0" iyy="5.787e-05" iyz="0" izz="0.0001024"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.032" length="0.02"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.032" length="0.02"/></geometry>
    </collision>
  </link>
  <joint name="joint_eef" type="fixed">
    <parent link="link6"/>
    <child link="link_eef"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="link_eef">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-07" ixy="0" ixz="0" iyy="1e-07" iyz="0" izz="1e-07"/>
    </inertial>
  </link>
  <joint name="gripper_base_joint" type="fixed">
    <parent link="link_eef"/>
    <child link="gripper_base"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="gripper_base">
    <inertial>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <mass value="0.22"/>
      <inertia ixx="0.0001632" ixy="0" ixz="0" iyy="9.167e-05" iyz="0" izz="0.0001632"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <geometry><box size="0.05 0.08 0.05"/></geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <geometry><box size="0.05 0.08 0.05"/></geometry>
    </collision>
  </link>
  <joint name="gripper_left_finger_joint" type="prismatic">
    <parent link="gripper_base"/>
    <child link="gripper_left_finger"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0.000000" upper="0.020000" effort="20" velocity="0.05"/>
    <dynamics damping="0.1" friction="0.0"/>
  </joint>
  <link name="gripper_left_finger">
    <inertial>
      <origin xyz="0 0.005 0.02" rpy="0 0 0"/>
      <mass value="0.02"/>
      <inertia ixx="2.833e-06" ixy="0" ixz="0" iyy="3.042e-06" iyz="0" izz="5.417e-07"/>
    </inertial>
    <visual>
      <origin xyz="0 0.005 0.02" rpy="0 0 0"/>
      <geometry><box size="0.015 0.01 0.04"/></geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0 0.005 0.02" rpy="0 0 0"/>
      <geometry><box size="0.015 0.01 0.04"/></geometry>
    </collision>
  </link>
  <joint name="gripper_right_finger_joint" type="prismatic">
    <parent link="gripper_base"/>
    <child link="gripper_right_finger"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.000000" upper="0.020000" effort="20" velocity="0.05"/>
    <dynamics damping="0.1" friction="0.0"/>
  </joint>
  <link name="gripper_right_finger">
    <inertial>
      <origin xyz="0 -0.005 0.02" rpy="0 0 0"/>
      <mass value="0.02"/>
      <inertia ixx="2.833e-06" ixy="0" ixz="0" iyy="3.042e-06" iyz="0" izz="5.417e-07"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.005 0.02" rpy="0 0 0"/>
      <geometry><box size="0.015 0.01 0.04"/></geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0 -0.005 0.02" rpy="0 0 0"/>
      <geometry><box size="0.015 0.01 0.04"/></geometry>
    </collision>
  </link>
  <joint name="joint_tcp" type="fixed">
    <parent link="link_eef"/>
    <child link="link_tcp"/>
    <origin xyz="0 0 0.0836" rpy="0 0 0"/>
  </joint>
  <link name="link_tcp">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-07" ixy="0" ixz="0" iyy="1e-07" iyz="0" izz="1e-07"/>
    </inertial>
  </link>
</robot>
