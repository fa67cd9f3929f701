<mujoco model="eel">
  <option timestep="0.005" density="1000" viscosity="0.001" gravity="0 0 -9.81">
    <flag gravity="disable" contact="disable"/>
  </option>
  <default><joint damping="0.002" armature="0.0005"/><motor ctrlrange="-1 1" gear="0.05"/></default>
  <worldbody>
    <body name="head" pos="0 0 0">
      <freejoint name="root"/>
      <site name="nose" pos="0.08 0 0" size="0.01"/>
      <geom type="capsule" fromto="-0.06 0 0 0.06 0 0" size="0.025" density="1000"/>
      <body name="seg1" pos="-0.07 0 0">
        <joint name="yaw1" type="hinge" axis="0 0 1" range="-80 80" limited="true"/>
        <joint name="pitch1" type="hinge" axis="0 1 0" range="-80 80" limited="true"/>
        <geom type="capsule" fromto="0 0 0 -0.1 0 0" size="0.02" density="1000"/>
        <body name="seg2" pos="-0.11 0 0">
          <joint name="yaw2" type="hinge" axis="0 0 1" range="-80 80" limited="true"/>
          <geom type="box" size="0.05 0.005 0.03" pos="-0.05 0 0" density="1000"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator><motor joint="yaw1"/><motor joint="pitch1"/><motor joint="yaw2"/></actuator>
</mujoco>
