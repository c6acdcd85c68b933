<?xml version="1.0"?>
<!--
  irmpc robot: Franka Emika Panda (7 DoF, no gripper; EE = flange) on an AgileX Scout 2.0 skid-steer base.
  The single source of truth for the robot: pytorch-kinematics reads it, MuJoCo compiles it (sim/model.py adds
  the planar base joints, actuators and scene with MjSpec), Rerun's URDF loader shows it.

  Sources of the numbers:
  * Panda kinematics (joint origins = Craig's modified DH a, d, alpha), joint position / velocity / torque
    limits and the flange offset (0.107 m along joint 7's axis): Franka Emika, "Robot and interface
    specifications" (frankaemika.github.io/docs/control_parameters.html) and franka_description's
    panda_arm.xacro.
  * Panda link masses, centres of mass and inertias: C. Gaz, M. Cognetti, A. Oliva, P. Robuffo Giordano,
    A. De Luca, "Dynamic Identification of the Franka Emika Panda Robot With Retrieval of Feasible Parameters
    Using Penalty-Based Optimization", IEEE RA-L 4(4), 2019 (the set also used by MuJoCo Menagerie's panda).
    Link 0 (the fixed base flange) from franka_description.
  * Scout 2.0: AgileX Scout 2.0 user manual / data sheet: 930 x 699 x 349 mm (L x W x H), 62 kg,
    1.5 m/s top speed. The body below is one box of the full footprint; the wheels are visual only.
  * The arm mount on the base (T_base_armbase: 0.20 m forward of the footprint centre, on the top plate)
    is this project's choice.
  * Collision shapes are simple cylinders around each Panda link, sized from the Panda's outline drawing.
-->
<robot name="panda_scout">
  <mujoco>
    <!-- keep the flange and the mount as bodies; do not discard anything we need -->
    <compiler fusestatic="false" discardvisual="true" balanceinertia="true" angle="radian"/>
  </mujoco>

  <!-- ================= AgileX Scout 2.0 ================= -->
  <link name="base_link">
    <!-- origin: centre of the footprint, on the ground; x forward, z up -->
    <inertial>
      <origin xyz="0 0 0.1745" rpy="0 0 0"/>
      <mass value="62.0"/>
      <!-- solid box 0.930 x 0.699 x 0.349 m -->
      <inertia ixx="3.1537" ixy="0" ixz="0" iyy="5.0980" iyz="0" izz="6.9932"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.22" rpy="0 0 0"/>
      <geometry><box size="0.930 0.580 0.258"/></geometry>
      <material name="scout_yellow"><color rgba="0.95 0.75 0.1 1"/></material>
    </visual>
    <visual>
      <origin xyz="0.249 0.2845 0.165" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.165" length="0.13"/></geometry>
      <material name="tyre"><color rgba="0.1 0.1 0.1 1"/></material>
    </visual>
    <visual>
      <origin xyz="0.249 -0.2845 0.165" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.165" length="0.13"/></geometry>
      <material name="tyre"><color rgba="0.1 0.1 0.1 1"/></material>
    </visual>
    <visual>
      <origin xyz="-0.249 0.2845 0.165" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.165" length="0.13"/></geometry>
      <material name="tyre"><color rgba="0.1 0.1 0.1 1"/></material>
    </visual>
    <visual>
      <origin xyz="-0.249 -0.2845 0.165" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.165" length="0.13"/></geometry>
      <material name="tyre"><color rgba="0.1 0.1 0.1 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0.1745" rpy="0 0 0"/>
      <geometry><box size="0.930 0.699 0.349"/></geometry>
    </collision>
  </link>

  <joint name="base_to_arm" type="fixed">
    <parent link="base_link"/>
    <child link="panda_link0"/>
    <!-- T_base_armbase: the arm's mount on the top plate -->
    <origin xyz="0.20 0 0.349" rpy="0 0 0"/>
  </joint>

  <!-- ================= Franka Emika Panda ================= -->
  <link name="panda_link0">
    <inertial>
      <origin xyz="-0.041018 -0.00014 0.049974" rpy="0 0 0"/>
      <mass value="0.629769"/>
      <inertia ixx="0.00315" ixy="8.2904e-07" ixz="0.00015" iyy="0.00388" iyz="8.2299e-06" izz="0.004285"/>
    </inertial>
    <visual>
      <origin xyz="-0.03 0 0.07" rpy="0 0 0"/>
      <geometry><cylinder radius="0.08" length="0.14"/></geometry>
      <material name="panda_white"><color rgba="0.92 0.92 0.92 1"/></material>
    </visual>
    <collision>
      <origin xyz="-0.03 0 0.07" rpy="0 0 0"/>
      <geometry><cylinder radius="0.08" length="0.14"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint1" type="revolute">
    <parent link="panda_link0"/>
    <child link="panda_link1"/>
    <origin xyz="0 0 0.333" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.1750" effort="87"/>
  </joint>
  <link name="panda_link1">
    <inertial>
      <origin xyz="0.003875 0.002081 -0.04762" rpy="0 0 0"/>
      <mass value="4.970684"/>
      <inertia ixx="0.70337" ixy="-0.000139" ixz="0.006772" iyy="0.70661" iyz="0.019169" izz="0.009117"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.095" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.19"/></geometry>
      <material name="panda_white"><color rgba="0.92 0.92 0.92 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 -0.095" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.19"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint2" type="revolute">
    <parent link="panda_link1"/>
    <child link="panda_link2"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.7628" upper="1.7628" velocity="2.1750" effort="87"/>
  </joint>
  <link name="panda_link2">
    <inertial>
      <origin xyz="-0.003141 -0.02872 0.003495" rpy="0 0 0"/>
      <mass value="0.646926"/>
      <inertia ixx="0.007962" ixy="-0.003925" ixz="0.010254" iyy="0.02811" iyz="0.000704" izz="0.025995"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.08 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.06" length="0.16"/></geometry>
      <material name="panda_white"><color rgba="0.92 0.92 0.92 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 -0.08 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.06" length="0.16"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint3" type="revolute">
    <parent link="panda_link2"/>
    <child link="panda_link3"/>
    <origin xyz="0 -0.316 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.1750" effort="87"/>
  </joint>
  <link name="panda_link3">
    <inertial>
      <origin xyz="0.027518 0.039252 -0.066502" rpy="0 0 0"/>
      <mass value="3.228604"/>
      <inertia ixx="0.037242" ixy="-0.004761" ixz="-0.011396" iyy="0.036155" iyz="-0.012805" izz="0.01083"/>
    </inertial>
    <visual>
      <origin xyz="0.04 0 -0.07" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.14"/></geometry>
      <material name="panda_white"><color rgba="0.92 0.92 0.92 1"/></material>
    </visual>
    <collision>
      <origin xyz="0.04 0 -0.07" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.14"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint4" type="revolute">
    <parent link="panda_link3"/>
    <child link="panda_link4"/>
    <origin xyz="0.0825 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0718" upper="-0.0698" velocity="2.1750" effort="87"/>
  </joint>
  <link name="panda_link4">
    <inertial>
      <origin xyz="-0.05317 0.104419 0.027454" rpy="0 0 0"/>
      <mass value="3.587895"/>
      <inertia ixx="0.025853" ixy="0.007796" ixz="-0.001332" iyy="0.019552" iyz="0.008641" izz="0.028323"/>
    </inertial>
    <visual>
      <origin xyz="-0.04 0.07 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.06" length="0.14"/></geometry>
      <material name="panda_white"><color rgba="0.92 0.92 0.92 1"/></material>
    </visual>
    <collision>
      <origin xyz="-0.04 0.07 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.06" length="0.14"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint5" type="revolute">
    <parent link="panda_link4"/>
    <child link="panda_link5"/>
    <origin xyz="-0.0825 0.384 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.6100" effort="12"/>
  </joint>
  <link name="panda_link5">
    <inertial>
      <origin xyz="-0.011953 0.041065 -0.038437" rpy="0 0 0"/>
      <mass value="1.225946"/>
      <inertia ixx="0.035549" ixy="-0.002117" ixz="-0.004037" iyy="0.029474" iyz="0.000229" izz="0.008627"/>
    </inertial>
    <visual>
      <origin xyz="0 0.03 -0.13" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.22"/></geometry>
      <material name="panda_white"><color rgba="0.92 0.92 0.92 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0.03 -0.13" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.22"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint6" type="revolute">
    <parent link="panda_link5"/>
    <child link="panda_link6"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.0175" upper="3.7525" velocity="2.6100" effort="12"/>
  </joint>
  <link name="panda_link6">
    <inertial>
      <origin xyz="0.060149 -0.014117 -0.010517" rpy="0 0 0"/>
      <mass value="1.666555"/>
      <inertia ixx="0.001964" ixy="0.000109" ixz="-0.001158" iyy="0.004354" iyz="0.000341" izz="0.005433"/>
    </inertial>
    <visual>
      <origin xyz="0.044 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.05" length="0.09"/></geometry>
      <material name="panda_white"><color rgba="0.92 0.92 0.92 1"/></material>
    </visual>
    <collision>
      <origin xyz="0.044 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.05" length="0.09"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint7" type="revolute">
    <parent link="panda_link6"/>
    <child link="panda_link7"/>
    <origin xyz="0.088 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.6100" effort="12"/>
  </joint>
  <link name="panda_link7">
    <inertial>
      <origin xyz="0.010517 -0.004252 0.061597" rpy="0 0 0"/>
      <mass value="0.735522"/>
      <inertia ixx="0.012516" ixy="-0.000428" ixz="-0.001196" iyy="0.010027" iyz="-0.000741" izz="0.004815"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.1"/></geometry>
      <material name="panda_dark"><color rgba="0.25 0.25 0.25 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.1"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint8" type="fixed">
    <parent link="panda_link7"/>
    <child link="panda_flange"/>
    <!-- the EE frame: the flange, 0.107 m along joint 7's axis -->
    <origin xyz="0 0 0.107" rpy="0 0 0"/>
  </joint>
  <link name="panda_flange">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="1e-6" ixy="0" ixz="0" iyy="1e-6" iyz="0" izz="1e-6"/>
    </inertial>
  </link>
</robot>
