<!--
  PETS Reacher3D: a PR2-like 7-DOF arm in zero gravity reaching a target that
  sits on three slide joints. Joint order (qpos[0:7]): shoulder pan (z),
  shoulder lift (y), upper-arm roll (x), elbow flex (y), forearm roll (x),
  wrist flex (y), wrist roll (x); qpos[7:10] moves the target from its home
  (0.55, 0, -0.15). Link offsets: 0.1 (pan to lift), 0.4 (upper arm),
  0.321 (forearm), 0.17 (wrist to fingertip site "ee"). No contacts.
-->
<mujoco model="pets_reacher">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="0.01" integrator="RK4" gravity="0 0 0"/>
  <default>
    <joint type="hinge" limited="true" damping="3" armature="0.1"/>
    <geom type="capsule" contype="0" conaffinity="0" density="300" rgba="0.6 0.6 0.65 1"/>
    <motor ctrllimited="true" ctrlrange="-20 20" gear="1"/>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" diffuse="0.6 0.6 0.6"/>
    <camera name="side" pos="0.4 -2.2 0.4" xyaxes="1 0 0 0 0.2 1"/>
    <geom name="pedestal" type="cylinder" pos="0 0 -0.35" size="0.08 0.3" rgba="0.3 0.3 0.35 1"/>
    <body name="shoulder_pan_link" pos="0 0 0">
      <joint name="shoulder_pan" axis="0 0 1" range="-1.7 1.7"/>
      <geom name="shoulder" type="capsule" fromto="0 0 -0.08 0 0 0.08" size="0.09"/>
      <body name="shoulder_lift_link" pos="0.1 0 0">
        <joint name="shoulder_lift" axis="0 1 0" range="-0.52 1.4"/>
        <geom name="lift" type="capsule" fromto="0 -0.07 0 0 0.07 0" size="0.07"/>
        <body name="upper_arm_link" pos="0 0 0">
          <joint name="upper_arm_roll" axis="1 0 0" range="-1.5 1.7"/>
          <geom name="upper_arm" fromto="0 0 0 0.4 0 0" size="0.06"/>
          <body name="elbow_link" pos="0.4 0 0">
            <joint name="elbow_flex" axis="0 1 0" range="-2.3 0.3"/>
            <geom name="elbow" fromto="0 -0.04 0 0 0.04 0" size="0.055"/>
            <body name="forearm_link" pos="0 0 0">
              <joint name="forearm_roll" axis="1 0 0" range="-1.5 1.5"/>
              <geom name="forearm" fromto="0 0 0 0.321 0 0" size="0.05"/>
              <body name="wrist_link" pos="0.321 0 0">
                <joint name="wrist_flex" axis="0 1 0" range="-1.8 0.3"/>
                <geom name="wrist" fromto="0 -0.03 0 0 0.03 0" size="0.035"/>
                <body name="hand_link" pos="0 0 0">
                  <joint name="wrist_roll" axis="1 0 0" range="-1.5 1.5"/>
                  <geom name="hand" fromto="0 0 0 0.15 0 0" size="0.03"/>
                  <site name="ee" pos="0.17 0 0" size="0.02" rgba="0 0.8 0 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="target" pos="0.55 0 -0.15">
      <joint name="target_x" type="slide" axis="1 0 0" limited="false" damping="0" armature="0"/>
      <joint name="target_y" type="slide" axis="0 1 0" limited="false" damping="0" armature="0"/>
      <joint name="target_z" type="slide" axis="0 0 1" limited="false" damping="0" armature="0"/>
      <geom name="target" type="sphere" size="0.025" rgba="0.9 0.1 0.1 1"/>
      <site name="target" pos="0 0 0" size="0.01"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder_pan" joint="shoulder_pan"/>
    <motor name="shoulder_lift" joint="shoulder_lift"/>
    <motor name="upper_arm_roll" joint="upper_arm_roll"/>
    <motor name="elbow_flex" joint="elbow_flex"/>
    <motor name="forearm_roll" joint="forearm_roll"/>
    <motor name="wrist_flex" joint="wrist_flex"/>
    <motor name="wrist_roll" joint="wrist_roll"/>
  </actuator>
</mujoco>
