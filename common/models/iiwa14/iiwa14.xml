<!--
  KUKA LBR iiwa 14 R820, torque-controlled, for this project's simulator and controller.
  Written from the project's parameter table (shared/models/iiwa14-parameters.md): body poses,
  masses, centres of mass and principal inertias are the table's; geometry is primitive.
  Actuators are direct torque motors whose ctrlrange is the joint torque limit [Nm].
  Only the tool collides (with the scene); arm link geoms are visual, so self-contact is not simulated.
  Units: m, kg, kg m^2, rad. Quaternions (w x y z).
-->
<mujoco model="iiwa14">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>
  <option timestep="0.001" integrator="implicitfast" gravity="0 0 -9.81"/>

  <default>
    <default class="iiwa">
      <!-- Reflected rotor inertia [kg m^2]: keeps the light wrist joints stable under 1 kHz explicit torques. -->
      <joint type="hinge" axis="0 0 1" armature="0.1" damping="0" frictionloss="0"/>
      <motor ctrllimited="true"/>
      <default class="visual">
        <geom group="2" contype="0" conaffinity="0" density="0" rgba="0.93 0.48 0.12 1"/>
      </default>
      <default class="wrist">
        <joint armature="0.05"/>
      </default>
      <default class="tool_collision">
        <geom group="3" contype="1" conaffinity="1" density="0" condim="3" friction="0.3 0.005 0.0001"
              solref="0.004 1" rgba="0.2 0.2 0.2 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base" childclass="iiwa">
      <inertial pos="-0.1 0 0.07" mass="5.0" diaginertia="0.05 0.06 0.03"/>
      <geom class="visual" type="cylinder" pos="0 0 0.08" size="0.11 0.08" rgba="0.3 0.3 0.3 1"/>
      <body name="link1" pos="0 0 0.1575">
        <inertial pos="0 -0.03 0.12" mass="5.76" diaginertia="0.0333 0.033 0.0123"/>
        <joint name="joint1" range="-2.96706 2.96706"/>
        <geom class="visual" type="capsule" fromto="0 0 0.02 0 0 0.2025" size="0.07"/>
        <body name="link2" pos="0 0 0.2025" quat="0 0 1 1">
          <inertial pos="0.0003 0.059 0.042" quat="0 0 1 1" mass="6.35" diaginertia="0.0305 0.0304 0.011"/>
          <joint name="joint2" range="-2.0944 2.0944"/>
          <geom class="visual" type="capsule" fromto="0 0 0 0 0.2045 0" size="0.07"/>
          <body name="link3" pos="0 0.2045 0" quat="0 0 1 1">
            <inertial pos="0 0.03 0.13" mass="3.5" diaginertia="0.025 0.0238 0.0076"/>
            <joint name="joint3" range="-2.96706 2.96706"/>
            <geom class="visual" type="capsule" fromto="0 0 0 0 0 0.2155" size="0.065"/>
            <body name="link4" pos="0 0 0.2155" quat="1 1 0 0">
              <inertial pos="0 0.067 0.034" quat="1 1 0 0" mass="3.5" diaginertia="0.017 0.0164 0.006"/>
              <joint name="joint4" range="-2.0944 2.0944"/>
              <geom class="visual" type="capsule" fromto="0 0 0 0 0.1845 0" size="0.065"/>
              <body name="link5" pos="0 0.1845 0" quat="0 0 1 1">
                <inertial pos="0.0001 0.021 0.076" mass="3.5" diaginertia="0.01 0.0087 0.00449"/>
                <joint name="joint5" class="wrist" range="-2.96706 2.96706"/>
                <geom class="visual" type="capsule" fromto="0 0 0 0 0 0.2155" size="0.06"/>
                <body name="link6" pos="0 0 0.2155" quat="1 1 0 0">
                  <inertial pos="0 0.0006 0.0004" quat="1 1 0 0" mass="1.8" diaginertia="0.0049 0.0047 0.0036"/>
                  <joint name="joint6" class="wrist" range="-2.0944 2.0944"/>
                  <geom class="visual" type="capsule" fromto="0 0 0 0 0.081 0" size="0.055"/>
                  <body name="link7" pos="0 0.081 0" quat="0 0 1 1">
                    <inertial pos="0 0 0.02" mass="1.2" diaginertia="0.001 0.001 0.001"/>
                    <joint name="joint7" class="wrist" range="-3.05433 3.05433"/>
                    <geom class="visual" type="cylinder" pos="0 0 0.0225" size="0.045 0.0225" rgba="0.3 0.3 0.3 1"/>
                    <!-- Flange: the tool mounting face, 0.045 m along link7's z axis. -->
                    <site name="flange" pos="0 0 0.045" size="0.01" group="1"/>
                    <!-- Tool: rigidly mounted at the flange; TCP offset and mass are set by the tool config. -->
                    <body name="tool" pos="0 0 0.045">
                      <inertial pos="0 0 0.05" mass="0.2" diaginertia="0.0002 0.0002 0.00005"/>
                      <geom name="tool_rod" class="visual" type="cylinder" fromto="0 0 0 0 0 0.09" size="0.012" rgba="0.6 0.6 0.6 1"/>
                      <geom name="tool_tip" class="tool_collision" type="sphere" pos="0 0 0.09" size="0.01"/>
                      <site name="tcp" pos="0 0 0.1" size="0.006" group="1"/>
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
    <motor name="joint1" joint="joint1" class="iiwa" ctrlrange="-320 320"/>
    <motor name="joint2" joint="joint2" class="iiwa" ctrlrange="-320 320"/>
    <motor name="joint3" joint="joint3" class="iiwa" ctrlrange="-176 176"/>
    <motor name="joint4" joint="joint4" class="iiwa" ctrlrange="-176 176"/>
    <motor name="joint5" joint="joint5" class="iiwa" ctrlrange="-110 110"/>
    <motor name="joint6" joint="joint6" class="iiwa" ctrlrange="-40 40"/>
    <motor name="joint7" joint="joint7" class="iiwa" ctrlrange="-40 40"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 0.7854 0 -1.5708 0 0 0"/>
  </keyframe>
</mujoco>
