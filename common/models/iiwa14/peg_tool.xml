<!-- A cylindrical peg for peg-in-hole, attached to the robot's tool body for the peg scenes (scene_peg*.xml).
     Frame: the tool frame (the flange face, z along the tool). Attached with the prefix "peg_" (body peg_body, geom peg_shaft). The peg is a cylinder of diameter 20 mm from
     z = 0.09 m to z = 0.15 m (60 mm long, below the tool's tip sphere), 5 g. Its tip is at z = 0.15 m: set the
     TCP there ([tool] tcp_offset_m = [0, 0, 0.15]). -->
<mujoco model="peg tool">
  <worldbody>
    <body name="body">
      <geom name="shaft" type="cylinder" fromto="0 0 0.09 0 0 0.15" size="0.010" mass="0.005"
            rgba="0.85 0.55 0.1 1" contype="2" conaffinity="1" condim="3" friction="0.3 0.005 0.0001" solref="0.004 1"/>
    </body>
  </worldbody>
</mujoco>
