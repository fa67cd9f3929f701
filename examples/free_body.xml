<!-- A free-floating box in zero gravity with six thrusters on its free joint:
     three forces along the world axes and three torques about the body axes
     (a free joint's dofs are [linear velocity in the world frame, angular
     velocity in the body frame], and a 6-vector gear maps one control to them).
     The task (free_body.toml) moves the "dock" site on the box's face to a goal. -->
<mujoco model="free_body">
  <option timestep="0.02" gravity="0 0 0"/>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="goal_marker" type="sphere" size="0.03" pos="0.5 0.3 0.2" rgba="0 1 0 0.5" contype="0" conaffinity="0"/>
    <body name="box" pos="0 0 0">
      <freejoint name="float"/>
      <geom name="box" type="box" size="0.1 0.06 0.04" mass="1" rgba="0.6 0.6 0.9 1"/>
      <site name="dock" pos="0.1 0 0" size="0.015" rgba="1 0 0 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="fx" joint="float" gear="1 0 0 0 0 0" ctrlrange="-1 1"/>
    <motor name="fy" joint="float" gear="0 1 0 0 0 0" ctrlrange="-1 1"/>
    <motor name="fz" joint="float" gear="0 0 1 0 0 0" ctrlrange="-1 1"/>
    <motor name="tx" joint="float" gear="0 0 0 0.05 0 0" ctrlrange="-1 1"/>
    <motor name="ty" joint="float" gear="0 0 0 0 0.05 0" ctrlrange="-1 1"/>
    <motor name="tz" joint="float" gear="0 0 0 0 0 0.05" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
