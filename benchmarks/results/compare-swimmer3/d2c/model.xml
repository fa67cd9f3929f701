<mujoco model="swimmer">
  <compiler angle="radian"/>

  <option timestep="0.01" density="3000">
    <flag contact="disable"/>
  </option>

  <visual>
    <quality shadowsize="2048"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.8 0.8 0.8" specular="0.1 0.1 0.1"/>
  </visual>

  <default>
    <general ctrlrange="-1 1" ctrllimited="true" gear="0.0005"/>
    <default class="swimmer">
      <joint solreflimit="0.05" solimplimit="0 0.8 0.1" armature="1e-06" pos="0 -0.05 0" limited="true"/>
      <site size="0.01 0.005 0.005" rgba="0 0 0 0"/>
      <default class="inertial">
        <geom size="0.001 0.05 0.01" type="box" rgba="0 0 0 0"/>
      </default>
      <default class="visual">
        <geom size="0.01 0 0" type="capsule" material="self"/>
      </default>
    </default>
    <default class="free">
      <joint limited="false"/>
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
    <geom name="ground" size="2 2 0.1" type="plane" material="grid"/>
    <geom name="target" size="0.1" pos="0.3 -0.4 0.05" material="target"/>
    <light name="target_light" pos="0.3 -0.4 1.5" diffuse="1 1 1"/>
    <body name="head" childclass="swimmer" pos="0 0 0.05">
      <joint name="rootx" class="free" type="slide" pos="0 -0.05 0" axis="1 0 0"/>
      <joint name="rooty" class="free" type="slide" pos="0 -0.05 0" axis="0 1 0"/>
      <joint name="rootz" class="free" pos="0 -0.05 0"/>
      <geom name="head" size="0.02 0.04 0.017" pos="0 -0.022 0" type="ellipsoid" mass="0" material="self"/>
      <geom name="nose" size="0.004" pos="0 -0.06 0" mass="0" material="effector"/>
      <geom name="eyes" size="0.004 0.006" pos="0 -0.054 0.005" quat="0.707107 0 -0.707107 0" type="capsule" mass="0" material="eye"/>
      <geom name="inertial" class="inertial" mass="0.01"/>
      <geom name="visual" class="visual" size="0.01 0.05" quat="0.707107 0.707107 0 0" mass="0"/>
      <site name="head"/>
      <camera name="tracking1" quat="0.92388 0.382683 0 0" pos="0 -0.1 0.25" mode="trackcom" fovy="60"/>
      <camera name="tracking2" quat="0.567307 0.422094 -0.422094 -0.567307" pos="-0.45 0.25 0.075" mode="trackcom" fovy="60"/>
      <camera name="eyes" quat="0 0 0.707107 0.707107" pos="0 -0.058 0.005"/>
      <light name="light_1" pos="0 0 1.5" diffuse="0.8 0.8 0.8"/>
      <body name="segment_0" pos="0 0.1 0">
        <joint name="joint_0" range="-2.0944 2.0944"/>
        <geom name="visual_0" class="visual" size="0.01 0.05" quat="0.707107 0.707107 0 0" mass="0"/>
        <geom name="inertial_0" class="inertial" mass="0.01"/>
        <site name="site_0"/>
        <body name="segment_1" pos="0 0.1 0">
          <joint name="joint_1" range="-2.0944 2.0944"/>
          <geom name="visual_1" class="visual" size="0.01 0.05" quat="0.707107 0.707107 0 0" mass="0"/>
          <geom name="inertial_1" class="inertial" mass="0.01"/>
          <site name="site_1"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <general name="motor_0" joint="joint_0" ctrlrange="-10 10"/>
    <general name="motor_1" joint="joint_1" ctrlrange="-10 10"/>
  </actuator>

  <sensor>
    <framepos objtype="geom" objname="nose" name="nose_pos"/>
    <framepos objtype="geom" objname="target" name="target_pos"/>
    <framexaxis objtype="xbody" objname="head" name="head_xaxis"/>
    <frameyaxis objtype="xbody" objname="head" name="head_yaxis"/>
    <velocimeter site="head" name="head_vel"/>
    <gyro site="head" name="head_gyro"/>
    <velocimeter site="site_0" name="velocimeter_0"/>
    <gyro site="site_0" name="gyro_0"/>
    <velocimeter site="site_1" name="velocimeter_1"/>
    <gyro site="site_1" name="gyro_1"/>
    <framepos objtype="geom" objname="nose" name="d2c_cost_0_geom_nose"/>
  </sensor>
</mujoco>
