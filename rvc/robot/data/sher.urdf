<?xml version="1.0"?>
<!--
  SHER (Steady-Hand Eye Robot), 5 DoF: X, Y, Z stages, then roll (about X) and
  tilt (about Y) whose axes meet at a pivot on the tool shaft (paper, Robot
  Control: g(q) = exp(xi1 q1) ... exp(xi5 q5) g(0)).  Metres and radians.

  Tool: glass micropipette.  The straight shaft runs 60 mm from the tool holder
  at the pivot down to the elbow, pitched 70 deg below horizontal, descending
  toward +X (frame `tool`, z along the shaft, pointing down).  A 45 deg elbow
  (frame `needle_elbow`, z along the tip segment) makes the 4.0 mm tip segment
  pitched 25 deg below horizontal.  Frame `needle_tip`: z = insertion direction
  (cos25, 0, -sin25) at q = 0, y = base Y, x = y cross z.

  The base is placed so that the tip is at the base origin at q = 0:
  pivot = -0.060 * (cos70, 0, -sin70) - 0.004 * (cos25, 0, -sin25)
        = stage origin (-0.095, 0, 0.088) + roll joint offset.
-->
<robot name="sher">

  <link name="base_link">
    <visual>
      <origin xyz="-0.115 0 0.032" rpy="0 0 0"/>
      <geometry><box size="0.08 0.08 0.01"/></geometry>
    </visual>
    <inertial>
      <mass value="2.0"/>
      <inertia ixx="1e-3" ixy="0" ixz="0" iyy="1e-3" iyz="0" izz="1e-3"/>
    </inertial>
  </link>

  <link name="x_stage">
    <visual>
      <origin xyz="-0.02 0 -0.045" rpy="0 0 0"/>
      <geometry><box size="0.06 0.04 0.01"/></geometry>
    </visual>
    <inertial>
      <mass value="0.5"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/>
    </inertial>
  </link>

  <link name="y_stage">
    <visual>
      <origin xyz="-0.02 0 -0.035" rpy="0 0 0"/>
      <geometry><box size="0.04 0.06 0.01"/></geometry>
    </visual>
    <inertial>
      <mass value="0.5"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/>
    </inertial>
  </link>

  <!-- Vertical column and the arm that reaches out to the roll motor. -->
  <link name="z_stage">
    <visual>
      <origin xyz="-0.02 0 0" rpy="0 0 0"/>
      <geometry><box size="0.02 0.04 0.06"/></geometry>
    </visual>
    <visual>
      <origin xyz="0.0225 0 -0.0299" rpy="0 0 0"/>
      <geometry><box size="0.065 0.012 0.012"/></geometry>
    </visual>
    <inertial>
      <mass value="0.3"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/>
    </inertial>
  </link>

  <!-- Roll motor: a cylinder along X just behind the pivot. -->
  <link name="roll_link">
    <visual>
      <origin xyz="-0.012 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.008" length="0.02"/></geometry>
    </visual>
    <inertial>
      <mass value="0.05"/>
      <inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/>
    </inertial>
  </link>

  <!-- Tilt motor: a cylinder along Y at the pivot. -->
  <link name="tilt_link">
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.004" length="0.016"/></geometry>
    </visual>
    <inertial>
      <mass value="0.02"/>
      <inertia ixx="1e-6" ixy="0" ixz="0" iyy="1e-6" iyz="0" izz="1e-6"/>
    </inertial>
  </link>

  <!-- Tool holder above the pivot and the 1 mm glass shaft down to the elbow. -->
  <link name="tool">
    <visual>
      <origin xyz="0 0 -0.015" rpy="0 0 0"/>
      <geometry><cylinder radius="0.003" length="0.03"/></geometry>
    </visual>
    <visual>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0005" length="0.06"/></geometry>
    </visual>
    <inertial>
      <origin xyz="0 0 0.02" rpy="0 0 0"/>
      <mass value="0.005"/>
      <inertia ixx="1e-7" ixy="0" ixz="0" iyy="1e-7" iyz="0" izz="1e-8"/>
    </inertial>
  </link>

  <!-- Tapered tip segment (12 um at the tip, about 190 um at the elbow) drawn
       as one thin cylinder of the mean radius. -->
  <link name="needle_elbow">
    <visual>
      <origin xyz="0 0 0.002" rpy="0 0 0"/>
      <geometry><cylinder radius="5e-05" length="0.004"/></geometry>
    </visual>
  </link>

  <link name="needle_tip"/>

  <joint name="x" type="prismatic">
    <parent link="base_link"/>
    <child link="x_stage"/>
    <origin xyz="-0.095 0 0.088" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.025" upper="0.025" velocity="0.005" effort="50"/>
  </joint>

  <joint name="y" type="prismatic">
    <parent link="x_stage"/>
    <child link="y_stage"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.025" upper="0.025" velocity="0.005" effort="50"/>
  </joint>

  <joint name="z" type="prismatic">
    <parent link="y_stage"/>
    <child link="z_stage"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.025" upper="0.025" velocity="0.005" effort="50"/>
  </joint>

  <joint name="roll" type="revolute">
    <parent link="z_stage"/>
    <child link="roll_link"/>
    <origin xyz="0.07085356025231328 0 -0.029927969705882698" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.5235987755982988" upper="0.5235987755982988" velocity="0.5" effort="2"/>
  </joint>

  <joint name="tilt" type="revolute">
    <parent link="roll_link"/>
    <child link="tilt_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.5235987755982988" upper="0.5235987755982988" velocity="0.5" effort="2"/>
  </joint>

  <!-- Shaft frame: rotated 160 deg about Y so z = (cos70, 0, -sin70). -->
  <joint name="tool_mount" type="fixed">
    <parent link="tilt_link"/>
    <child link="tool"/>
    <origin xyz="0 0 0" rpy="0 2.792526803190927 0"/>
  </joint>

  <!-- 45 deg elbow 60 mm down the shaft: z turns to (cos25, 0, -sin25). -->
  <joint name="needle_elbow_joint" type="fixed">
    <parent link="tool"/>
    <child link="needle_elbow"/>
    <origin xyz="0 0 0.06" rpy="0 -0.7853981633974483 0"/>
  </joint>

  <joint name="needle_tip_joint" type="fixed">
    <parent link="needle_elbow"/>
    <child link="needle_tip"/>
    <origin xyz="0 0 0.004" rpy="0 0 0"/>
  </joint>

</robot>
