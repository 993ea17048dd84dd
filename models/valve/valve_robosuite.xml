<mujoco model="valve3_robosuite">
  <!-- valve.xml as a robosuite MujocoXMLObject (README.md): the same geometry, hinge and friction,
       with every attribute written out (robosuite merges no <default> classes of objects).
       Group 0 geoms collide; robosuite copies each into a group 1 visual geom (duplicate_collision_geoms)
       that keeps its rgba. The base and the target marker are visual only. Units: m, rad. -->
  <worldbody>
    <body>
      <body name="object">
        <geom name="base" type="cylinder" size="0.04 0.01" pos="0 0 0.01" group="1" contype="0" conaffinity="0"
              mass="1e-8" rgba="0.3 0.3 0.35 1"/>
        <!-- points at the target angle (pi by default: -x); ValveTurn moves it when the target changes -->
        <geom name="target" type="box" size="0.012 0.006 0.0015" pos="-0.052 0 0.0215" group="1" contype="0"
              conaffinity="0" mass="1e-8" rgba="0.1 0.8 0.2 1"/>
        <body name="valve" pos="0 0 0.048">
          <joint name="hinge" type="hinge" axis="0 0 1" damping="0.1" armature="0.0001"/>
          <geom name="hub" type="cylinder" size="0.02 0.0275" group="0" density="300"
                friction="0.2 0.005 0.0001" rgba="0.85 0.85 0.85 1"/>
          <geom name="hub_top" type="cylinder" size="0.02 0.021" pos="0 0 0.054" group="0" density="300"
                friction="0.2 0.005 0.0001" rgba="0.85 0.85 0.85 1"/>
          <!-- the coloured spoke: its direction is the valve angle the task is about -->
          <geom name="spoke_marked" type="capsule" size="0.021 0.035" pos="0.0380 0.0000 0.054"
                zaxis="1.0000000 0.0000000 0" group="0" density="300" friction="0.2 0.005 0.0001"
                rgba="0.9 0.1 0.1 1"/>
          <geom name="spoke1" type="capsule" size="0.021 0.035" pos="-0.0190 0.0329 0.054"
                zaxis="-0.5000000 0.8660254 0" group="0" density="300" friction="0.2 0.005 0.0001"
                rgba="0.85 0.85 0.85 1"/>
          <geom name="spoke2" type="capsule" size="0.021 0.035" pos="-0.0190 -0.0329 0.054"
                zaxis="-0.5000000 -0.8660254 0" group="0" density="300" friction="0.2 0.005 0.0001"
                rgba="0.85 0.85 0.85 1"/>
        </body>
      </body>
      <!-- robosuite's placement sites: bottom and top of the object, and its radius (spoke tips) -->
      <site name="bottom_site" pos="0 0 0" size="0.005" rgba="0 0 0 0"/>
      <site name="top_site" pos="0 0 0.123" size="0.005" rgba="0 0 0 0"/>
      <site name="horizontal_radius_site" pos="0.115 0 0" size="0.005" rgba="0 0 0 0"/>
    </body>
  </worldbody>
</mujoco>
