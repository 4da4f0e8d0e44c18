<?xml version="1.0"?>
<robot name="ur5e">
  <link name="world"/>
  <link name="base_link">
    <inertial>
      <mass value="4"/>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <inertia ixx="0.0058333333333333336" ixy="0" ixz="0" iyy="0.0058333333333333336" iyz="0" izz="0.005000000000000001"/>
    </inertial>
  </link>
  <joint name="world_joint" type="fixed">
    <parent link="world"/>
    <child link="base_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="link_1">
    <inertial>
      <mass value="3.7000000000000002"/>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <inertia ixx="0.0053958333333333349" ixy="0" ixz="0" iyy="0.0053958333333333349" iyz="0" izz="0.0046250000000000015"/>
    </inertial>
  </link>
  <joint name="joint_1" type="revolute">
    <parent link="base_link"/>
    <child link="link_1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.2831853071795862" upper="6.2831853071795862" effort="150" velocity="3.14"/>
  </joint>
  <link name="link_2">
    <inertial>
      <mass value="8.3930000000000007"/>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <inertia ixx="0.13157776041666666" ixy="0" ixz="0" iyy="0.13157776041666666" iyz="0" izz="0.010491250000000002"/>
    </inertial>
  </link>
  <joint name="joint_2" type="revolute">
    <parent link="link_1"/>
    <child link="link_2"/>
    <origin xyz="0 0 0.16250000000000001" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.2831853071795862" upper="6.2831853071795862" effort="150" velocity="3.14"/>
  </joint>
  <link name="link_3">
    <inertial>
      <mass value="2.2749999999999999"/>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <inertia ixx="0.030583742583333334" ixy="0" ixz="0" iyy="0.030583742583333334" iyz="0" izz="0.0028437500000000004"/>
    </inertial>
  </link>
  <joint name="joint_3" type="revolute">
    <parent link="link_2"/>
    <child link="link_3"/>
    <origin xyz="-0.42499999999999999 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0.29999999999999999" upper="2.7999999999999998" effort="150" velocity="3.14"/>
  </joint>
  <link name="link_4">
    <inertial>
      <mass value="1.2190000000000001"/>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <inertia ixx="0.0017777083333333336" ixy="0" ixz="0" iyy="0.0017777083333333336" iyz="0" izz="0.0015237500000000004"/>
    </inertial>
  </link>
  <joint name="joint_4" type="revolute">
    <parent link="link_3"/>
    <child link="link_4"/>
    <origin xyz="-0.39219999999999999 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.2831853071795862" upper="6.2831853071795862" effort="150" velocity="3.14"/>
  </joint>
  <link name="link_5">
    <inertial>
      <mass value="1.2190000000000001"/>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <inertia ixx="0.0017777083333333336" ixy="0" ixz="0" iyy="0.0017777083333333336" iyz="0" izz="0.0015237500000000004"/>
    </inertial>
  </link>
  <joint name="joint_5" type="revolute">
    <parent link="link_4"/>
    <child link="link_5"/>
    <origin xyz="0 0 0.1333" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.2831853071795862" upper="6.2831853071795862" effort="150" velocity="3.14"/>
  </joint>
  <link name="link_6">
    <inertial>
      <mass value="0.18790000000000001"/>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <inertia ixx="0.00027402083333333336" ixy="0" ixz="0" iyy="0.00027402083333333336" iyz="0" izz="0.00023487500000000006"/>
    </inertial>
  </link>
  <joint name="joint_6" type="revolute">
    <parent link="link_5"/>
    <child link="link_6"/>
    <origin xyz="0 0 0.099699999999999997" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.2831853071795862" upper="6.2831853071795862" effort="150" velocity="3.14"/>
  </joint>
  <link name="tool0"/>
  <joint name="tool0_joint" type="fixed">
    <parent link="link_6"/>
    <child link="tool0"/>
    <origin xyz="0 0 0.099599999999999994" rpy="0 0 0"/>
  </joint>
</robot>
