<mujoco model="valve3">
  <!-- A three-spoke valve on a damped vertical hinge (ROBEL's valve3 numbers; README.md). -->
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="valve">
      <geom contype="2" conaffinity="1" friction="0.2 0.005 0.0001" condim="3" density="300"
            rgba="0.85 0.85 0.85 1"/>
      <default class="spoke">
        <geom type="capsule" size="0.021 0.035"/>
      </default>
      <default class="spoke_marked">
        <!-- the coloured spoke: its direction is the valve angle the task is about -->
        <geom type="capsule" size="0.021 0.035" rgba="0.9 0.1 0.1 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="valve_base" pos="0 0 0.01" childclass="valve">
      <geom name="valve_base" type="cylinder" size="0.04 0.01" contype="0" conaffinity="0" rgba="0.3 0.3 0.35 1"/>
      <body name="valve" pos="0 0 0.038">
        <joint name="valve" type="hinge" axis="0 0 1" damping="0.1" armature="0.0001"/>
        <geom name="hub" type="cylinder" size="0.02 0.0275"/>
        <geom name="hub_top" type="cylinder" size="0.02 0.021" pos="0 0 0.054"/>
        <geom name="spoke_marked" class="spoke_marked" pos="0.0380 0.0000 0.054" zaxis="1.0000000 0.0000000 0"/>
        <geom name="spoke1" class="spoke" pos="-0.0190 0.0329 0.054" zaxis="-0.5000000 0.8660254 0"/>
        <geom name="spoke2" class="spoke" pos="-0.0190 -0.0329 0.054" zaxis="-0.5000000 -0.8660254 0"/>
      </body>
    </body>
  </worldbody>

  <sensor>
    <jointpos name="valve" joint="valve"/>
  </sensor>
</mujoco>
