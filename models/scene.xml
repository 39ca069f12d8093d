<!--
  Scene: the rover on a heightfield. The heightfield here is a placeholder; the
  simulator replaces its size and data from the terrain (rover_testbed.sim.model).
-->
<mujoco model="rover scene">
  <include file="rover.xml"/>

  <option timestep="0.005" integrator="implicitfast"/>

  <visual>
    <global offwidth="640" offheight="480"/>
    <map znear="0.0005"/>
  </visual>

  <asset>
    <hfield name="terrain" nrow="3" ncol="3" size="10 10 1 0.5"/>
    <texture name="ground" type="2d" builtin="checker" rgb1="0.62 0.45 0.33" rgb2="0.58 0.42 0.30" width="256" height="256"/>
    <material name="ground" texture="ground" texrepeat="40 40"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0 0 50" dir="0.3 0.2 -1" directional="true"/>
    <geom name="terrain" type="hfield" hfield="terrain" material="ground"
          solimp="0.5 0.95 0.01" solref="0.02 1" condim="3" friction="0.9 0.005 0.0001"/>
  </worldbody>
</mujoco>
