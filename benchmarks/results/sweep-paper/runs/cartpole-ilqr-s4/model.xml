<mujoco model="cart-pole">
  <compiler angle="radian"/>

  <option timestep="0.05" integrator="RK4">
    <flag contact="disable" energy="enable"/>
  </option>

  <visual>
    <quality shadowsize="2048"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.8 0.8 0.8" specular="0.1 0.1 0.1"/>
  </visual>

  <default>
    <default class="pole">
      <joint damping="2e-06" axis="0 1 0"/>
      <geom size="0.045 0 0" type="capsule" material="self"/>
    </default>
  </default>

  <asset>
    <texture type="skybox" colorspace="auto" name="skybox" builtin="gradient" mark="random" rgb1="0.4 0.6 0.8" rgb2="0 0 0" markrgb="1 1 1" width="800" height="4800"/>
    <texture type="2d" colorspace="auto" name="grid" builtin="checker" mark="edge" rgb1="0.1 0.2 0.3" rgb2="0.2 0.3 0.4" markrgb="0.2 0.3 0.4" width="300" height="300"/>
    <material name="grid" texture="grid" texuniform="true" reflectance="0.2"/>
    <material name="self" rgba="0.7 0.5 0.3 1"/>
    <material name="self_default" rgba="0.7 0.5 0.3 1"/>
    <material name="self_highlight" rgba="0 0.5 0.3 1"/>
    <material name="effector" rgba="0.7 0.4 0.2 1"/>
    <material name="effector_default" rgba="0.7 0.4 0.2 1"/>
    <material name="effector_highlight" rgba="0 0.5 0.3 1"/>
    <material name="decoration" rgba="0.3 0.5 0.7 1"/>
    <material name="eye" rgba="0 0.2 1 1"/>
    <material name="target" rgba="0.6 0.3 0.3 1"/>
    <material name="target_default" rgba="0.6 0.3 0.3 1"/>
    <material name="target_highlight" rgba="0.6 0.3 0.3 0.4"/>
    <material name="site" rgba="0.5 0.5 0.5 0.3"/>
  </asset>

  <worldbody>
    <geom name="floor" size="4 4 0.2" pos="0 0 -0.05" type="plane" material="grid"/>
    <geom name="rail1" size="0.02 2" pos="0 0.07 1" quat="0.707107 0 0.707107 0" type="capsule" material="decoration"/>
    <geom name="rail2" size="0.02 2" pos="0 -0.07 1" quat="0.707107 0 0.707107 0" type="capsule" material="decoration"/>
    <camera name="fixed" quat="0.707107 0.707107 0 0" pos="0 -4 1"/>
    <camera name="lookatcart" target="cart" pos="0 -2 2" mode="targetbody"/>
    <light name="light" pos="0 0 6"/>
    <body name="cart" pos="0 0 1">
      <joint name="slider" type="slide" solreflimit="0.08" range="-1.8 1.8" damping="0.0005" axis="1 0 0" limited="true"/>
      <geom name="cart" size="0.2 0.15 0.1" type="box" mass="1" material="self"/>
      <body name="pole_1" childclass="pole">
        <joint name="hinge_1"/>
        <geom name="pole_1" size="0.045 0.5" pos="0 0 0.5" quat="0 1 0 0" mass="0.1"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <general name="slide" joint="slider" ctrlrange="-12 12" ctrllimited="true"/>
  </actuator>
</mujoco>
