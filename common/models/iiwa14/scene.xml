<!-- Scene for table tasks: the iiwa 14 on the floor at the world origin, a table in front of it. -->
<mujoco model="iiwa14 table scene">
  <include file="iiwa14.xml"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global offwidth="1280" offheight="960"/>
  </visual>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.05" rgba="0.8 0.8 0.8 1" contype="0" conaffinity="0"/>
    <!-- Table top at z = 0.20 m, x from 0.30 to 0.90 m: 0.20 m below the TCP at the working pose. -->
    <body name="table" pos="0.6 0 0.1">
      <geom name="table_top" type="box" size="0.3 0.5 0.1" rgba="0.15 0.15 0.15 1"
            contype="1" conaffinity="1" friction="0.3 0.005 0.0001" solref="0.004 1"/>
    </body>
  </worldbody>
</mujoco>
