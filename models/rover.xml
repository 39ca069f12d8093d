<!--
  Four-wheel skid-steer planetary rover with a two-DOF camera mast.

  Frames (body "chassis"): x forward, y left, z up (REP-103), origin at the chassis
  centre, which is also the IMU site. Geometry that the filters need (wheel radius r_w,
  track width B, mast platform offset d = [a, b, c], stick length L_a) is read from the
  compiled model by rover_testbed.sim.model.RoverGeometry, never repeated as constants.
-->
<mujoco model="rover">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="rover">
      <geom solimp="0.5 0.95 0.01" solref="0.02 1" condim="3" friction="0.9 0.005 0.0001"/>
      <default class="wheel">
        <!-- wheel radius 0.2 m (Table 1). The collision shape is a sphere of that radius
             (a rounded tyre): one contact a wheel, 2.5x faster on a heightfield than a
             cylinder, which makes three. The tyre drawn is the cylinder of class tyre. -->
        <geom type="sphere" size="0.2" mass="6" group="3" rgba="0.15 0.15 0.15 0.3"/>
        <joint type="hinge" axis="0 1 0" damping="0.5" armature="0.05"/>
      </default>
      <default class="tyre">
        <geom type="cylinder" size="0.2 0.075" euler="1.5707963267948966 0 0" contype="0"
              conaffinity="0" group="2" mass="0" rgba="0.15 0.15 0.15 1"/>
      </default>
      <default class="mast">
        <joint type="hinge" damping="2" armature="0.02"/>
        <geom contype="0" conaffinity="0" rgba="0.7 0.7 0.7 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="chassis" pos="0 0 0.35" childclass="rover">
      <freejoint name="root"/>
      <!-- chassis: 1.0 x 0.7 x 0.25 m, 80 kg; inertia from the box -->
      <geom name="chassis" type="box" size="0.5 0.35 0.125" mass="80" rgba="0.85 0.75 0.55 1"/>
      <site name="imu" pos="0 0 0" size="0.02"/>

      <!-- wheels: wheelbase 0.8 m, track width B = 0.9 m (wheel centres at y = +-0.45) -->
      <body name="wheel_front_left" pos="0.4 0.45 -0.15">
        <joint name="wheel_front_left" class="wheel"/>
        <geom name="wheel_front_left" class="wheel"/>
        <geom class="tyre"/>
      </body>
      <body name="wheel_rear_left" pos="-0.4 0.45 -0.15">
        <joint name="wheel_rear_left" class="wheel"/>
        <geom name="wheel_rear_left" class="wheel"/>
        <geom class="tyre"/>
      </body>
      <body name="wheel_front_right" pos="0.4 -0.45 -0.15">
        <joint name="wheel_front_right" class="wheel"/>
        <geom name="wheel_front_right" class="wheel"/>
        <geom class="tyre"/>
      </body>
      <body name="wheel_rear_right" pos="-0.4 -0.45 -0.15">
        <joint name="wheel_rear_right" class="wheel"/>
        <geom name="wheel_rear_right" class="wheel"/>
        <geom class="tyre"/>
      </body>

      <!-- mast platform H at d = [a, b, c] in the body frame -->
      <body name="mast_platform" pos="0.35 0 0.125">
        <geom class="mast" type="cylinder" size="0.06 0.02" mass="1"/>
        <body name="mast_pan">
          <!-- pan delta_L about the platform z axis -->
          <joint name="mast_pan" class="mast" axis="0 0 1" range="-3.05 3.05"/>
          <geom class="mast" type="box" size="0.04 0.04 0.03" pos="0 0 0.03" mass="0.5"/>
          <body name="mast_tilt">
            <!-- tilt phi_L about the pan frame's y axis: positive tilts the camera down -->
            <joint name="mast_tilt" class="mast" axis="0 1 0" range="-0.8 0.8"/>
            <!-- control stick of length L_a = 1.0 m along the camera frame z axis -->
            <geom class="mast" type="capsule" fromto="0 0 0 0 0 1.0" size="0.02" mass="1"/>
            <geom class="mast" type="box" pos="0 0 1.0" size="0.05 0.12 0.04" mass="1"
                  rgba="0.2 0.3 0.6 1"/>
            <!-- camera optical centre at the stick tip; axes: x view direction, z along stick -->
            <site name="camera" pos="0 0 1.0" size="0.02"/>
            <!-- MuJoCo cameras look along -z with y up: rotate so it views along site x -->
            <camera name="mast_camera" pos="0 0 1.0" xyaxes="0 -1 0 0 0 1" fovy="60"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- velocity-controlled wheels, driven as a left pair and a right pair -->
    <velocity name="wheel_front_left" joint="wheel_front_left" kv="60" ctrlrange="-10 10" forcerange="-80 80"/>
    <velocity name="wheel_rear_left" joint="wheel_rear_left" kv="60" ctrlrange="-10 10" forcerange="-80 80"/>
    <velocity name="wheel_front_right" joint="wheel_front_right" kv="60" ctrlrange="-10 10" forcerange="-80 80"/>
    <velocity name="wheel_rear_right" joint="wheel_rear_right" kv="60" ctrlrange="-10 10" forcerange="-80 80"/>
    <!-- position-controlled mast joints: stiff enough that gravity on the 1 m stick and camera
         (about 3 N m at 12 deg tilt) bends the tilt by under 0.1 deg; kp 60 let it droop 4 deg -->
    <position name="mast_pan" joint="mast_pan" kp="2000" kv="50" ctrlrange="-3.05 3.05"/>
    <position name="mast_tilt" joint="mast_tilt" kp="2000" kv="50" ctrlrange="-0.8 0.8"/>
  </actuator>

  <sensor>
    <accelerometer name="accel" site="imu"/>
    <!-- the simulation's gyro reads the chassis rate after each step (sim/simulate.py): this
         sensor, MuJoCo's, holds the rate before it; it is here for viewers of the model -->
    <gyro name="gyro" site="imu"/>
    <jointpos name="enc_front_left" joint="wheel_front_left"/>
    <jointpos name="enc_rear_left" joint="wheel_rear_left"/>
    <jointpos name="enc_front_right" joint="wheel_front_right"/>
    <jointpos name="enc_rear_right" joint="wheel_rear_right"/>
    <jointpos name="mast_pan" joint="mast_pan"/>
    <jointpos name="mast_tilt" joint="mast_tilt"/>
  </sensor>
</mujoco>
