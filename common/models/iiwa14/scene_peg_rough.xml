<!-- Peg-in-hole scene: the table of scene.xml and a box with a square through-hole on it.
     Table top at z = 0.20 m. Box: 0.16 x 0.16 x 0.05 m, centred at (0.55, 0.0), top face at z = 0.25 m, made of four
     slabs around a square hole of side 25 mm at (0.55, 0.0) (5 mm wider than the 20 mm peg of peg_tool.xml), 50 mm
     deep down to the table. Peg and box contact friction: 0.8 (sliding), the scene's one friction parameter. -->
<mujoco model="iiwa14 peg-in-hole scene, rough">
  <include file="iiwa14.xml"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global offwidth="1280" offheight="960"/>
  </visual>

  <default>
    <default class="hole_box">
      <geom type="box" rgba="0.25 0.4 0.7 1" contype="1" conaffinity="2" condim="3" friction="0.8 0.005 0.0001"
            solref="0.004 1"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.05" rgba="0.8 0.8 0.8 1" contype="0" conaffinity="0"/>
    <body name="table" pos="0.6 0 0.1">
      <geom name="table_top" type="box" size="0.3 0.5 0.1" rgba="0.15 0.15 0.15 1"
            contype="1" conaffinity="3" friction="0.3 0.005 0.0001" solref="0.004 1"/>
    </body>
    <!-- Half sizes: the slabs leave x and y in [-0.0125, 0.0125] about the box centre free. -->
    <body name="hole_box" pos="0.55 0 0.225">
      <geom name="hole_box_px" class="hole_box" pos="0.04625 0 0" size="0.03375 0.08 0.025"/>
      <geom name="hole_box_nx" class="hole_box" pos="-0.04625 0 0" size="0.03375 0.08 0.025"/>
      <geom name="hole_box_py" class="hole_box" pos="0 0.04625 0" size="0.0125 0.03375 0.025"/>
      <geom name="hole_box_ny" class="hole_box" pos="0 -0.04625 0" size="0.0125 0.03375 0.025"/>
    </body>
  </worldbody>
</mujoco>
