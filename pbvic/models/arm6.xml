<!--
  pbvic arm6: a generic 6-DOF anthropomorphic industrial arm with a spherical wrist, sized like a mid-size
  industrial robot (reach ~1.4 m, like the paper's Comau SMART-3 S class), with a six-axis F/T sensor at the
  flange and the paper's tool: a 15 cm stick ending in a small sphere.

  Kinematics (zero configuration: upper arm vertical, forearm and wrist along +x):
    j1 about z at the base; j2 about y at the shoulder (0.15 forward, 0.45 up);
    j3 about y at the elbow (0.60 above the shoulder); j4 about x (forearm roll), wrist centre
    0.64 ahead of and 0.13 above the elbow; j5 about y; j6 about x; flange 0.10 beyond the wrist centre.
  Frames (sites, read by MuJoCo and by Pinocchio's MJCF parser):
    flange   - on the j6 axis at the flange face, x along the j6 axis
    ft_site  - the F/T sensor frame: origin at the flange, z along the stick pointing away from the flange
    tip      - centre of the tool's sphere, same orientation as ft_site (frames e, r, d of MATH.md §6.3)
  The root (base) body sits at the world origin: Pinocchio 4.1's MJCF parser drops a joint-less root's position.
-->
<mujoco model="pbvic_arm6">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="arm">
      <joint damping="2.0" armature="0.5"/>
      <geom contype="0" conaffinity="0" rgba="0.95 0.55 0.1 1" group="1"/>
    </default>
  </default>
  <worldbody>
    <body name="base" pos="0 0 0">
      <geom class="arm" type="cylinder" size="0.18 0.1" pos="0 0 0.1" rgba="0.2 0.2 0.2 1"/>
      <body name="link1" pos="0 0 0.2">
        <joint name="j1" class="arm" axis="0 0 1" range="-2.967 2.967" armature="2.0" damping="20"/>
        <inertial pos="0.05 0 0.12" mass="25" diaginertia="0.6 0.6 0.5"/>
        <geom class="arm" type="cylinder" size="0.14 0.12" pos="0.05 0 0.13"/>
        <body name="link2" pos="0.15 0 0.25">
          <joint name="j2" class="arm" axis="0 1 0" range="-1.5708 2.618" armature="2.0" damping="20"/>
          <inertial pos="0 0 0.3" mass="15" diaginertia="0.6 0.6 0.05"/>
          <geom class="arm" type="capsule" size="0.07" fromto="0 0 0 0 0 0.6"/>
          <body name="link3" pos="0 0 0.6">
            <joint name="j3" class="arm" axis="0 1 0" range="-2.967 1.5708" armature="1.5" damping="15"/>
            <inertial pos="0.15 0 0.1" mass="9" diaginertia="0.05 0.25 0.25"/>
            <geom class="arm" type="capsule" size="0.06" fromto="0 0 0 0 0 0.13"/>
            <geom class="arm" type="capsule" size="0.055" fromto="0 0 0.13 0.3 0 0.13"/>
            <body name="link4" pos="0.3 0 0.13">
              <joint name="j4" class="arm" axis="1 0 0" range="-3.316 3.316" armature="0.3" damping="3"/>
              <inertial pos="0.17 0 0" mass="4" diaginertia="0.01 0.04 0.04"/>
              <geom class="arm" type="capsule" size="0.045" fromto="0 0 0 0.3 0 0"/>
              <body name="link5" pos="0.34 0 0">
                <joint name="j5" class="arm" axis="0 1 0" range="-2.182 2.182" armature="0.3" damping="3"/>
                <inertial pos="0.04 0 0" mass="1.5" diaginertia="0.003 0.003 0.003"/>
                <geom class="arm" type="sphere" size="0.05"/>
                <body name="link6" pos="0.06 0 0">
                  <joint name="j6" class="arm" axis="1 0 0" range="-4.712 4.712" armature="0.1" damping="1"/>
                  <inertial pos="0.02 0 0" mass="0.4" diaginertia="0.0005 0.0005 0.0005"/>
                  <geom class="arm" type="cylinder" size="0.04 0.02" pos="0.02 0 0" euler="0 1.5708 0" rgba="0.3 0.3 0.3 1"/>
                  <site name="flange" pos="0.04 0 0" size="0.005"/>
                  <!-- F/T sensor + tool: z along the stick, away from the flange -->
                  <body name="tool" pos="0.04 0 0" quat="0.70710678118654757 0 0.70710678118654757 0">
                    <inertial pos="0 0 0.07" mass="0.6" diaginertia="0.0015 0.0015 0.0003"/>
                    <site name="ft_site" pos="0 0 0" size="0.006"/>
                    <geom name="ft_body" type="cylinder" size="0.035 0.0125" pos="0 0 0.0125" contype="0" conaffinity="0" rgba="0.6 0.6 0.65 1" group="1"/>
                    <geom name="stick" type="capsule" size="0.006" fromto="0 0 0.025 0 0 0.14" contype="0" conaffinity="0" rgba="0.8 0.8 0.8 1" group="1"/>
                    <geom name="tip_sphere" type="sphere" size="0.01" pos="0 0 0.15" rgba="0.1 0.4 0.9 1" group="1"/>
                    <site name="tip" pos="0 0 0.15" size="0.004"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
