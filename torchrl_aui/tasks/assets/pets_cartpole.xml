<!-- PETS cartpole swing-up: a cart on a +-2.5 slider with a 0.6 m pole that hangs down at rest. -->
<mujoco model="pets_cartpole">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="0.02" integrator="RK4" gravity="0 0 -9.81"/>
  <default>
    <joint damping="1"/>
    <geom contype="0" conaffinity="0" friction="1 0.1 0.1"/>
  </default>
  <worldbody>
    <light pos="0 -3 3" dir="0 1 -1"/>
    <camera name="front" pos="0 -4 0.3" xyaxes="1 0 0 0 0 1"/>
    <geom name="rail" type="capsule" fromto="-2.6 0 0 2.6 0 0" size="0.02" rgba="0.3 0.3 0.7 1"/>
    <body name="cart" pos="0 0 0">
      <joint name="slider" type="slide" axis="1 0 0" limited="true" range="-2.5 2.5" margin="0.01"/>
      <geom name="cart" type="capsule" fromto="-0.1 0 0 0.1 0 0" size="0.1" rgba="0.7 0.7 0 1"/>
      <body name="pole" pos="0 0 0">
        <joint name="hinge" type="hinge" axis="0 1 0"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0.001 0 -0.6" size="0.049" rgba="0 0.7 0.7 1"/>
        <site name="tip" pos="0 0 -0.6" size="0.01"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="slide" joint="slider" gear="100" ctrllimited="true" ctrlrange="-3 3"/>
  </actuator>
</mujoco>
