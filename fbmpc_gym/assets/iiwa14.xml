<!--
  KUKA LBR iiwa 14 R820 with a polishing tool, robot only (no scene).

  Kinematics, link masses, centres of mass, inertias, joint ranges, torque limits and joint
  damping are Drake's `iiwa14` URDF values (RobotLocomotion/drake,
  manipulation/models/iiwa_description/urdf/iiwa14_no_collision.urdf, BSD-3-Clause), written
  here by hand in MJCF: URDF rpy origins became quaternions, diagonal inertias `fullinertia`.
  Collision geometry is ours: one capsule per link, colliding only with the scene (contype 2,
  conaffinity 0), never with the arm itself.

  The tool is ours: a rigid mount (0.3 kg) on the media flange (0.045 m beyond the link-7
  origin along its z axis) carrying a 6-axis force/torque sensor site `ft_sensor` at the flange
  and a ball tip of radius 0.015 m whose centre, the site `contact`, lies 0.115 m beyond the
  flange along the flange z axis.

  This file must stay loadable by `pinocchio.buildModelFromMJCF`: one top-level body, no
  <include>. The scene (table, lights, contact model) is assembled around it in Python.
-->
<mujoco model="iiwa14">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <joint damping="0.5" armature="0"/>
    <geom contype="2" conaffinity="0" rgba="0.95 0.45 0.05 1" group="0"/>
    <default class="grey">
      <geom rgba="0.4 0.4 0.4 1"/>
    </default>
  </default>
  <worldbody>
    <body name="iiwa_link_0" pos="0 0 0">
      <inertial pos="-0.1 0 0.07" mass="5" fullinertia="0.05 0.06 0.03 0 0 0"/>
      <geom class="grey" type="capsule" size="0.09" fromto="0 0 0.03 0 0 0.12"/>
      <body name="iiwa_link_1" pos="0 0 0.1575">
        <inertial pos="0 -0.03 0.12" mass="5.76" fullinertia="0.033 0.0333 0.0123 0 0 0"/>
        <joint name="A1" type="hinge" axis="0 0 1" range="-2.96705972839 2.96705972839" actuatorfrcrange="-320 320"/>
        <geom type="capsule" size="0.075" fromto="0 0 0.02 0 0 0.17"/>
        <body name="iiwa_link_2" pos="0 0 0.2025" quat="0 0 0.70710678118654752 0.70710678118654752">
          <inertial pos="0.0003 0.059 0.042" mass="6.35" fullinertia="0.0305 0.0304 0.011 0 0 0"/>
          <joint name="A2" type="hinge" axis="0 0 1" range="-2.09439510239 2.09439510239" actuatorfrcrange="-320 320"/>
          <geom type="capsule" size="0.075" fromto="0 0.02 0 0 0.17 0"/>
          <body name="iiwa_link_3" pos="0 0.2045 0" quat="0 0 0.70710678118654752 0.70710678118654752">
            <inertial pos="0 0.03 0.13" mass="3.5" fullinertia="0.025 0.0238 0.0076 0 0 0"/>
            <joint name="A3" type="hinge" axis="0 0 1" range="-2.96705972839 2.96705972839" actuatorfrcrange="-176 176"/>
            <geom type="capsule" size="0.07" fromto="0 0 0.03 0 0 0.17"/>
            <body name="iiwa_link_4" pos="0 0 0.2155" quat="0.70710678118654752 0.70710678118654752 0 0">
              <inertial pos="0 0.067 0.034" mass="3.5" fullinertia="0.017 0.0164 0.006 0 0 0"/>
              <joint name="A4" type="hinge" axis="0 0 1" range="-2.09439510239 2.09439510239" actuatorfrcrange="-176 176"/>
              <geom type="capsule" size="0.07" fromto="0 0.02 0 0 0.15 0"/>
              <body name="iiwa_link_5" pos="0 0.1845 0" quat="0 0 0.70710678118654752 0.70710678118654752">
                <inertial pos="0.0001 0.021 0.076" mass="3.5" fullinertia="0.01 0.0087 0.00449 0 0 0"/>
                <joint name="A5" type="hinge" axis="0 0 1" range="-2.96705972839 2.96705972839" actuatorfrcrange="-110 110"/>
                <geom type="capsule" size="0.065" fromto="0 0 0.03 0 0 0.16"/>
                <body name="iiwa_link_6" pos="0 0 0.2155" quat="0.70710678118654752 0.70710678118654752 0 0">
                  <inertial pos="0 0.0006 0.0004" mass="1.8" fullinertia="0.0049 0.0047 0.0036 0 0 0"/>
                  <joint name="A6" type="hinge" axis="0 0 1" range="-2.09439510239 2.09439510239" actuatorfrcrange="-40 40"/>
                  <geom type="capsule" size="0.06" fromto="0 0 -0.02 0 0 0.04"/>
                  <body name="iiwa_link_7" pos="0 0.081 0" quat="0 0 0.70710678118654752 0.70710678118654752">
                    <inertial pos="0 0 0.02" mass="1.2" fullinertia="0.001 0.001 0.001 0 0 0"/>
                    <joint name="A7" type="hinge" axis="0 0 1" range="-3.05432619099 3.05432619099" actuatorfrcrange="-40 40"/>
                    <geom class="grey" type="cylinder" size="0.045 0.02" pos="0 0 0.025"/>
                    <body name="tool" pos="0 0 0.045">
                      <inertial pos="0 0 0.04" mass="0.3" fullinertia="0.0004 0.0004 0.0001 0 0 0"/>
                      <site name="ft_sensor" pos="0 0 0" size="0.01" rgba="0 0.6 0 1"/>
                      <geom name="tool_mount" class="grey" type="capsule" size="0.02" fromto="0 0 0.01 0 0 0.09" contype="0"/>
                      <geom name="tool_tip" type="sphere" size="0.015" pos="0 0 0.115" rgba="0.1 0.1 0.1 1" contype="1" conaffinity="1" condim="3" priority="1" friction="0.5 0.005 0.0001"/>
                      <site name="contact" pos="0 0 0.115" size="0.005" rgba="1 0 0 1"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="A1" joint="A1" ctrlrange="-320 320"/>
    <motor name="A2" joint="A2" ctrlrange="-320 320"/>
    <motor name="A3" joint="A3" ctrlrange="-176 176"/>
    <motor name="A4" joint="A4" ctrlrange="-176 176"/>
    <motor name="A5" joint="A5" ctrlrange="-110 110"/>
    <motor name="A6" joint="A6" ctrlrange="-40 40"/>
    <motor name="A7" joint="A7" ctrlrange="-40 40"/>
  </actuator>
  <sensor>
    <force name="ft_force" site="ft_sensor"/>
    <torque name="ft_torque" site="ft_sensor"/>
  </sensor>
</mujoco>
