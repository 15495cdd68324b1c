<!-- Scene for pressing tasks: the iiwa 14 at the world origin and a fixed block in front of it.
     The block's face toward the robot is the plane x = 0.60 m (y in [-0.20, 0.20], z in [0.25, 0.55]):
     at the working pose the tool tip sphere (radius 0.01 m about the TCP's x) is 0.04 m from it. -->
<mujoco model="iiwa14 block scene">
  <include file="iiwa14.xml"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global offwidth="1280" offheight="960"/>
  </visual>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.05" rgba="0.8 0.8 0.8 1" contype="0" conaffinity="0"/>
    <body name="block" pos="0.7 0 0.4">
      <geom name="block_box" type="box" size="0.1 0.2 0.15" rgba="0.2 0.35 0.6 1"
            contype="1" conaffinity="1" friction="0.3 0.005 0.0001" solref="0.004 1"/>
    </body>
  </worldbody>
</mujoco>
