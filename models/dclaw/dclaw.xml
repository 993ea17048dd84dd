<mujoco model="dclaw">
  <!-- A three-finger, nine-joint claw in the D'Claw's layout, built from primitive geoms.
       Numbers and their sources: README.md beside this file. Angles are radians. -->
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="dclaw">
      <joint damping="0.1" armature="0.001" limited="true"/>
      <position kp="2"/>
      <!-- Hand geoms collide with the valve (contype 2) but not with each other... -->
      <geom contype="1" conaffinity="2" friction="1 0.005 0.0001" condim="3" group="0"
            density="0" rgba="0.75 0.75 0.78 1"/>
      <default class="base">
        <!-- abduction: the axis is the finger's radial direction, so it swings the finger sideways -->
        <joint axis="1 0 0" range="-0.45 1.35"/>
        <position ctrlrange="-0.45 1.35"/>
      </default>
      <default class="flex">
        <!-- flexion: positive angles curl the fingertip towards the palm's centre -->
        <joint axis="0 1 0" range="-2 2"/>
        <position ctrlrange="-2 2"/>
      </default>
      <default class="link">
        <geom type="capsule" size="0.009" rgba="0.3 0.3 0.32 1"/>
      </default>
      <default class="servo">
        <!-- the Dynamixel block: all of the link's mass, no contacts (it would fight its own joint) -->
        <geom type="box" size="0.0175 0.015 0.024" mass="0.093" contype="0" conaffinity="0" group="1"
              rgba="0.15 0.15 0.17 1"/>
      </default>
      <default class="fingertip">
        <!-- fingertips also collide with each other (bit 4), so fingers cannot pass through -->
        <geom type="capsule" size="0.011" contype="5" conaffinity="6" mass="0.01" rgba="0.95 0.55 0.1 1"/>
      </default>
      <default class="plate">
        <geom type="cylinder" contype="0" conaffinity="0" group="1" rgba="0.25 0.25 0.28 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <!-- Fingers hang straight down at zero angles. The first joints sit at z = 0.27,
         6.5 cm lower than ROBEL's mount, so a bent finger reaches the spoke line
         across +-75 degrees of its sector (README.md). -->
    <body name="claw" pos="0 0 0.27" childclass="dclaw">
      <geom name="plate" class="plate" size="0.075 0.004" pos="0 0 0.04"/>
      <body name="F1" pos="0.0300 -0.0520 0" euler="0 0 -1.0471976">
        <geom class="servo" pos="0 0 0.012"/>
        <body name="F1_link1">
          <joint name="F1_base" class="base"/>
          <geom class="link" fromto="0 0 0 0 0 -0.0675"/>
          <geom class="servo" pos="0 0 -0.045"/>
          <body name="F1_link2" pos="0 0 -0.0675">
            <joint name="F1_middle" class="flex"/>
            <geom class="link" fromto="0 0 0 0 0 -0.068"/>
            <geom class="servo" pos="0 0 -0.045"/>
            <body name="F1_link3" pos="0 0 -0.068">
              <joint name="F1_tip" class="flex"/>
              <geom class="link" fromto="0 0 0 0 0 -0.025"/>
              <geom name="F1_fingertip" class="fingertip" fromto="0 0 -0.025 0 0 -0.065"/>
              <site name="F1_tip" pos="0 0 -0.065"/>
            </body>
          </body>
        </body>
      </body>
      <body name="F2" pos="0.0300 0.0520 0" euler="0 0 1.0471976">
        <geom class="servo" pos="0 0 0.012"/>
        <body name="F2_link1">
          <joint name="F2_base" class="base"/>
          <geom class="link" fromto="0 0 0 0 0 -0.0675"/>
          <geom class="servo" pos="0 0 -0.045"/>
          <body name="F2_link2" pos="0 0 -0.0675">
            <joint name="F2_middle" class="flex"/>
            <geom class="link" fromto="0 0 0 0 0 -0.068"/>
            <geom class="servo" pos="0 0 -0.045"/>
            <body name="F2_link3" pos="0 0 -0.068">
              <joint name="F2_tip" class="flex"/>
              <geom class="link" fromto="0 0 0 0 0 -0.025"/>
              <geom name="F2_fingertip" class="fingertip" fromto="0 0 -0.025 0 0 -0.065"/>
              <site name="F2_tip" pos="0 0 -0.065"/>
            </body>
          </body>
        </body>
      </body>
      <body name="F3" pos="-0.0600 0.0000 0" euler="0 0 3.1415927">
        <geom class="servo" pos="0 0 0.012"/>
        <body name="F3_link1">
          <joint name="F3_base" class="base"/>
          <geom class="link" fromto="0 0 0 0 0 -0.0675"/>
          <geom class="servo" pos="0 0 -0.045"/>
          <body name="F3_link2" pos="0 0 -0.0675">
            <joint name="F3_middle" class="flex"/>
            <geom class="link" fromto="0 0 0 0 0 -0.068"/>
            <geom class="servo" pos="0 0 -0.045"/>
            <body name="F3_link3" pos="0 0 -0.068">
              <joint name="F3_tip" class="flex"/>
              <geom class="link" fromto="0 0 0 0 0 -0.025"/>
              <geom name="F3_fingertip" class="fingertip" fromto="0 0 -0.025 0 0 -0.065"/>
              <site name="F3_tip" pos="0 0 -0.065"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="F1_base" joint="F1_base" class="base"/>
    <position name="F1_middle" joint="F1_middle" class="flex"/>
    <position name="F1_tip" joint="F1_tip" class="flex"/>
    <position name="F2_base" joint="F2_base" class="base"/>
    <position name="F2_middle" joint="F2_middle" class="flex"/>
    <position name="F2_tip" joint="F2_tip" class="flex"/>
    <position name="F3_base" joint="F3_base" class="base"/>
    <position name="F3_middle" joint="F3_middle" class="flex"/>
    <position name="F3_tip" joint="F3_tip" class="flex"/>
  </actuator>

  <sensor>
    <jointpos name="F1_base" joint="F1_base"/>
    <jointpos name="F1_middle" joint="F1_middle"/>
    <jointpos name="F1_tip" joint="F1_tip"/>
    <jointpos name="F2_base" joint="F2_base"/>
    <jointpos name="F2_middle" joint="F2_middle"/>
    <jointpos name="F2_tip" joint="F2_tip"/>
    <jointpos name="F3_base" joint="F3_base"/>
    <jointpos name="F3_middle" joint="F3_middle"/>
    <jointpos name="F3_tip" joint="F3_tip"/>
  </sensor>
</mujoco>
