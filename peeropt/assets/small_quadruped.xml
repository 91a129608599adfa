<!--
  A small (Go1-class, about 12 kg) quadruped with all knees pointing backwards, written from round published
  dimensions: hips (HAA) at (+-0.188, +-0.047, 0) m from the base centre, hip-to-thigh offset (0, +-0.08, 0) m,
  thigh 0.213 m, calf 0.213 m to the foot contact point.
  Frames and joint signs as in anymal_like.xml: world z up; base x forward, y left, z up; HAA positive = abduction;
  HFE and KFE about +y, positive swings the distal link backwards.
  Joint limits (rad), chosen here for quasi-static peering inside the wider ranges of the manufacturer's
  description: HAA [-0.8, 0.8], HFE [-0.5, 1.6], KFE [-2.6, -0.9] (the knee never straightens).
-->
<mujoco model="small_quadruped">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <joint type="hinge" damping="0.5"/>
    <geom contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>
    <default class="haa"><joint range="-0.8 0.8"/></default>
    <default class="hfe"><joint axis="0 1 0" range="-0.5 1.6"/></default>
    <default class="kfe"><joint axis="0 1 0" range="-2.6 -0.9"/></default>
  </default>
  <worldbody>
    <body name="base" pos="0 0 0.27">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="6.0" diaginertia="0.02 0.06 0.07"/>
      <geom type="box" size="0.19 0.05 0.05"/>
      <site name="camera" pos="0.28 0 0.02" xyaxes="0 -1 0 0 0 -1"/>
      <body name="FL_HIP" pos="0.188 0.047 0">
        <inertial pos="0 0.02 0" mass="0.7" diaginertia="0.0005 0.0005 0.0005"/>
        <joint name="FL_HAA" class="haa" axis="1 0 0"/>
        <body name="FL_THIGH" pos="0 0.08 0">
          <inertial pos="0 0 -0.03" mass="0.6" diaginertia="0.003 0.003 0.0005"/>
          <joint name="FL_HFE" class="hfe"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.213" size="0.02"/>
          <body name="FL_CALF" pos="0 0 -0.213">
            <inertial pos="0 0 -0.1" mass="0.2" diaginertia="0.001 0.001 0.0001"/>
            <joint name="FL_KFE" class="kfe"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.213" size="0.012"/>
            <site name="FL_FOOT" pos="0 0 -0.213"/>
          </body>
        </body>
      </body>
      <body name="FR_HIP" pos="0.188 -0.047 0">
        <inertial pos="0 -0.02 0" mass="0.7" diaginertia="0.0005 0.0005 0.0005"/>
        <joint name="FR_HAA" class="haa" axis="-1 0 0"/>
        <body name="FR_THIGH" pos="0 -0.08 0">
          <inertial pos="0 0 -0.03" mass="0.6" diaginertia="0.003 0.003 0.0005"/>
          <joint name="FR_HFE" class="hfe"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.213" size="0.02"/>
          <body name="FR_CALF" pos="0 0 -0.213">
            <inertial pos="0 0 -0.1" mass="0.2" diaginertia="0.001 0.001 0.0001"/>
            <joint name="FR_KFE" class="kfe"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.213" size="0.012"/>
            <site name="FR_FOOT" pos="0 0 -0.213"/>
          </body>
        </body>
      </body>
      <body name="RL_HIP" pos="-0.188 0.047 0">
        <inertial pos="0 0.02 0" mass="0.7" diaginertia="0.0005 0.0005 0.0005"/>
        <joint name="RL_HAA" class="haa" axis="1 0 0"/>
        <body name="RL_THIGH" pos="0 0.08 0">
          <inertial pos="0 0 -0.03" mass="0.6" diaginertia="0.003 0.003 0.0005"/>
          <joint name="RL_HFE" class="hfe"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.213" size="0.02"/>
          <body name="RL_CALF" pos="0 0 -0.213">
            <inertial pos="0 0 -0.1" mass="0.2" diaginertia="0.001 0.001 0.0001"/>
            <joint name="RL_KFE" class="kfe"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.213" size="0.012"/>
            <site name="RL_FOOT" pos="0 0 -0.213"/>
          </body>
        </body>
      </body>
      <body name="RR_HIP" pos="-0.188 -0.047 0">
        <inertial pos="0 -0.02 0" mass="0.7" diaginertia="0.0005 0.0005 0.0005"/>
        <joint name="RR_HAA" class="haa" axis="-1 0 0"/>
        <body name="RR_THIGH" pos="0 -0.08 0">
          <inertial pos="0 0 -0.03" mass="0.6" diaginertia="0.003 0.003 0.0005"/>
          <joint name="RR_HFE" class="hfe"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.213" size="0.02"/>
          <body name="RR_CALF" pos="0 0 -0.213">
            <inertial pos="0 0 -0.1" mass="0.2" diaginertia="0.001 0.001 0.0001"/>
            <joint name="RR_KFE" class="kfe"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.213" size="0.012"/>
            <site name="RR_FOOT" pos="0 0 -0.213"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
