<?xml version="1.0"?>
<!-- The planar 2-link arm of scenario B: base at the origin, l1 = l2 = 1, both joints about the world z
     axis, theta1 from the world x axis, theta2 relative to link 1. Links extend along their local x axis. -->
<robot name="planar_arm_2dof">
  <link name="base"/>
  <link name="link1"/>
  <link name="link2"/>
  <link name="end_effector"/>
  <joint name="joint1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="3.141592653589793" effort="1" velocity="1"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="1 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="3.141592653589793" effort="1" velocity="1"/>
  </joint>
  <joint name="tip" type="fixed">
    <parent link="link2"/>
    <child link="end_effector"/>
    <origin xyz="1 0 0" rpy="0 0 0"/>
  </joint>
</robot>
