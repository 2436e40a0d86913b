<?xml version="1.0"?>
<!--
  The 3-DOF anthropomorphic arm of the APPTMC paper, Table 2 (its "mm" read as metres).
  Convention: see control-core/src/model/arm3.rs and docs/method.md ("The arm").
  DH rows: joint1 a=0 alpha=+pi/2 d=l1 theta=q1; joint2 a=l2; joint3 a=l3; l1=0.25, l2=0.7, l3=0.6 m.
  Each link frame sits at its proximal joint with z along that joint's axis; links 2 and 3 have x along the link.
  Centres of mass and inertias (about the centre of mass, diagonal in the link frame) are Table 2's values exactly.
  Link 1's centre of mass lies on the joint-1 axis (lc1z = -0.7461 m), so only I1zz enters the dynamics.
  The joint limits are placeholders (not from the paper) and are not used by the dynamics.
-->
<robot name="apptmc_arm3">
  <link name="base_link"/>

  <link name="link1">
    <inertial>
      <origin xyz="0 0 -0.7461" rpy="0 0 0"/>
      <mass value="33.429"/>
      <inertia ixx="0.7486" ixy="0" ixz="0" iyy="0.5518" iyz="0" izz="0.5570"/>
    </inertial>
  </link>

  <link name="link2">
    <inertial>
      <origin xyz="0.3477 0 0" rpy="0 0 0"/>
      <mass value="34.129"/>
      <inertia ixx="0.3080" ixy="0" ixz="0" iyy="2.4655" iyz="0" izz="2.3938"/>
    </inertial>
  </link>

  <link name="link3">
    <inertial>
      <origin xyz="0.3142 0 0" rpy="0 0 0"/>
      <mass value="15.612"/>
      <inertia ixx="0.0446" ixy="0" ixz="0" iyy="0.7092" iyz="0" izz="0.7207"/>
    </inertial>
  </link>

  <link name="tool"/>

  <!-- Base yaw q1 about the vertical z0. -->
  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="500" velocity="10"/>
  </joint>

  <!-- Shoulder pitch q2: d = l1 up the base axis, then alpha = +pi/2 about x, so q2 > 0 raises link 2. -->
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.25" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="500" velocity="10"/>
  </joint>

  <!-- Elbow pitch q3 relative to link 2: a = l2 along link 2's x. -->
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.7 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="500" velocity="10"/>
  </joint>

  <!-- End effector: a = l3 along link 3's x. -->
  <joint name="tool_joint" type="fixed">
    <parent link="link3"/>
    <child link="tool"/>
    <origin xyz="0.6 0 0" rpy="0 0 0"/>
  </joint>
</robot>
