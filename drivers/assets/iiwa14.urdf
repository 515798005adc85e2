<?xml version="1.0"?>
<!-- KUKA LBR iiwa 14 R820, written for this project from KUKA's published figures (not copied from any
     existing description): 0.36 m base to A2, 0.42 m A2 to A4, 0.40 m A4 to A6, 0.126 m A6 to the flange;
     ranges, speeds and torques from the data sheet. Link frames are all parallel to the base frame at q = 0,
     so each joint origin is a pure z offset and the axis alternates z, y, z, -y, z, y, z as on the robot.
     Masses (30 kg in all) and inertias are estimates: solid cylinders of each link's collision size.
     Geometry is primitive only (cylinders, spheres), shared by collision checks and the simple visuals. -->
<robot name="iiwa14">
  <material name="kuka_grey"><color rgba="0.75 0.75 0.75 1"/></material>
  <material name="kuka_orange"><color rgba="0.96 0.45 0.05 1"/></material>
  <link name="iiwa_link_0">
    <inertial>
      <origin xyz="-0.012 0 0.07" rpy="0 0 0"/>
      <mass value="6.2"/>
      <inertia ixx="0.028714" ixy="0" ixz="0" iyy="0.028714" iyz="0" izz="0.034177"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.075" rpy="0 0 0"/>
      <geometry><cylinder radius="0.105" length="0.15"/></geometry>
      <material name="kuka_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.075" rpy="0 0 0"/>
      <geometry><cylinder radius="0.105" length="0.15"/></geometry>
    </collision>
  </link>
  <joint name="A1" type="revolute">
    <parent link="iiwa_link_0"/>
    <child link="iiwa_link_1"/>
    <origin xyz="0 0 0.15" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967059728" upper="2.967059728" velocity="1.483529864" effort="320"/>
  </joint>
  <link name="iiwa_link_1">
    <inertial>
      <origin xyz="0 -0.012 0.12" rpy="0 0 0"/>
      <mass value="5"/>
      <inertia ixx="0.0195" ixy="0" ixz="0" iyy="0.0195" iyz="0" izz="0.02025"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.075" rpy="0 0 0"/>
      <geometry><cylinder radius="0.09" length="0.15"/></geometry>
      <material name="kuka_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.075" rpy="0 0 0"/>
      <geometry><cylinder radius="0.09" length="0.15"/></geometry>
    </collision>
    <visual>
      <origin xyz="0 0 0.21" rpy="0 0 0"/>
      <geometry><sphere radius="0.09"/></geometry>
      <material name="kuka_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.21" rpy="0 0 0"/>
      <geometry><sphere radius="0.09"/></geometry>
    </collision>
  </link>
  <joint name="A2" type="revolute">
    <parent link="iiwa_link_1"/>
    <child link="iiwa_link_2"/>
    <origin xyz="0 0 0.21" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.094395102" upper="2.094395102" velocity="1.483529864" effort="320"/>
  </joint>
  <link name="iiwa_link_2">
    <inertial>
      <origin xyz="0 0.012 0.08" rpy="0 0 0"/>
      <mass value="4.8"/>
      <inertia ixx="0.01668" ixy="0" ixz="0" iyy="0.01668" iyz="0" izz="0.01536"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.125" rpy="0 0 0"/>
      <geometry><cylinder radius="0.08" length="0.15"/></geometry>
      <material name="kuka_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.125" rpy="0 0 0"/>
      <geometry><cylinder radius="0.08" length="0.15"/></geometry>
    </collision>
  </link>
  <joint name="A3" type="revolute">
    <parent link="iiwa_link_2"/>
    <child link="iiwa_link_3"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967059728" upper="2.967059728" velocity="1.745329252" effort="176"/>
  </joint>
  <link name="iiwa_link_3">
    <inertial>
      <origin xyz="0 0.01 0.13" rpy="0 0 0"/>
      <mass value="3.8"/>
      <inertia ixx="0.01801" ixy="0" ixz="0" iyy="0.01801" iyz="0" izz="0.010687"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.2"/></geometry>
      <material name="kuka_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.2"/></geometry>
    </collision>
    <visual>
      <origin xyz="0 0 0.22" rpy="0 0 0"/>
      <geometry><sphere radius="0.08"/></geometry>
      <material name="kuka_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.22" rpy="0 0 0"/>
      <geometry><sphere radius="0.08"/></geometry>
    </collision>
  </link>
  <joint name="A4" type="revolute">
    <parent link="iiwa_link_3"/>
    <child link="iiwa_link_4"/>
    <origin xyz="0 0 0.22" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.094395102" upper="2.094395102" velocity="1.308996939" effort="176"/>
  </joint>
  <link name="iiwa_link_4">
    <inertial>
      <origin xyz="0 -0.01 0.07" rpy="0 0 0"/>
      <mass value="3.6"/>
      <inertia ixx="0.010942" ixy="0" ixz="0" iyy="0.010942" iyz="0" izz="0.010125"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.11" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.14"/></geometry>
      <material name="kuka_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.11" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.14"/></geometry>
    </collision>
  </link>
  <joint name="A5" type="revolute">
    <parent link="iiwa_link_4"/>
    <child link="iiwa_link_5"/>
    <origin xyz="0 0 0.18" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967059728" upper="2.967059728" velocity="2.268928028" effort="110"/>
  </joint>
  <link name="iiwa_link_5">
    <inertial>
      <origin xyz="0 0.01 0.12" rpy="0 0 0"/>
      <mass value="3"/>
      <inertia ixx="0.013675" ixy="0" ixz="0" iyy="0.013675" iyz="0" izz="0.00735"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.07" length="0.2"/></geometry>
      <material name="kuka_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.07" length="0.2"/></geometry>
    </collision>
    <visual>
      <origin xyz="0 0 0.22" rpy="0 0 0"/>
      <geometry><sphere radius="0.07"/></geometry>
      <material name="kuka_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.22" rpy="0 0 0"/>
      <geometry><sphere radius="0.07"/></geometry>
    </collision>
  </link>
  <joint name="A6" type="revolute">
    <parent link="iiwa_link_5"/>
    <child link="iiwa_link_6"/>
    <origin xyz="0 0 0.22" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.094395102" upper="2.094395102" velocity="2.35619449" effort="40"/>
  </joint>
  <link name="iiwa_link_6">
    <inertial>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <mass value="2.7"/>
      <inertia ixx="0.002992" ixy="0" ixz="0" iyy="0.002992" iyz="0" izz="0.00486"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.045" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.05"/></geometry>
      <material name="kuka_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.045" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.05"/></geometry>
    </collision>
  </link>
  <joint name="A7" type="revolute">
    <parent link="iiwa_link_6"/>
    <child link="iiwa_link_7"/>
    <origin xyz="0 0 0.07" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.054326191" upper="3.054326191" velocity="2.35619449" effort="40"/>
  </joint>
  <link name="iiwa_link_7">
    <inertial>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <mass value="0.9"/>
      <inertia ixx="0.000691" ixy="0" ixz="0" iyy="0.000691" iyz="0" izz="0.000911"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.028" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.056"/></geometry>
      <material name="kuka_orange"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.028" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.056"/></geometry>
    </collision>
  </link>
  <joint name="flange_joint" type="fixed">
    <parent link="iiwa_link_7"/>
    <child link="flange"/>
    <origin xyz="0 0 0.056" rpy="0 0 0"/>
  </joint>
  <!-- The mounting face; massless, stated explicitly so PyBullet does not assume 1 kg. -->
  <link name="flange">
    <inertial>
      <mass value="0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
</robot>
