<!--
  An ANYmal-C-class quadruped for reach studies, written from published dimensions (not from meshes):
    hips (HAA joints) at (+-0.30, +-0.10, 0) m from the base centre; hip-to-thigh (HFE) offset (+-0.06, +-0.07, -0.04) m
    (towards the nearer end of the body and outwards); thigh (HFE -> KFE) 0.285 m; shank (KFE -> foot contact) 0.32 m;
    total mass 45.0 kg. These match the public ANYmal C description (anymal_c_simple_description URDF) to about a cm.

  Frames: world z up. Base frame x forward, y left, z up. Every leg hangs straight down at zero joint angles.
  Joint sign convention (same for all four legs):
    HAA (hip abduction/adduction): positive moves the foot outwards (abduction); axis +x on left legs, -x on right.
    HFE (hip flexion/extension) and KFE (knee): axis +y, positive swings the distal link backwards (-x).
    Front knees point backwards and hind knees forwards (the ANYmal "X" stance).

  Joint limits (radians):
    HAA [-0.72, 0.49]: the public ANYmal C URDF range (0.49 rad abduction, 0.72 rad adduction), as also carried by
      the MuJoCo Menagerie anymal_c model.
    HFE and KFE: the URDF allows +-9.42 rad (3 pi; the drives have no hard stop), so the limits below are chosen here
      as an operating envelope for quasi-static peering: HFE within 1.0 rad of vertical on the knee side and 0.6 rad
      on the other; the knee kept between 0.5 rad (away from the straight-leg singularity) and 1.7 rad flexion
      (shank clear of the thigh, base kept well above the ground).
-->
<mujoco model="anymal_like">
  <compiler angle="radian" autolimits="true"/>
  <option gravity="0 0 -9.81" timestep="0.002"/>

  <default>
    <joint type="hinge" damping="1" armature="0.01"/>
    <geom contype="0" conaffinity="0" rgba="0.35 0.35 0.38 1"/>
    <site size="0.015" rgba="1 0.3 0.1 1"/>
    <default class="haa">
      <joint range="-0.72 0.49"/>
    </default>
    <default class="hfe_front">
      <joint axis="0 1 0" range="-0.6 1.0"/>
    </default>
    <default class="kfe_front">
      <joint axis="0 1 0" range="-1.7 -0.5"/>
    </default>
    <default class="hfe_hind">
      <joint axis="0 1 0" range="-1.0 0.6"/>
    </default>
    <default class="kfe_hind">
      <joint axis="0 1 0" range="0.5 1.7"/>
    </default>
    <default class="hip">
      <geom type="cylinder" size="0.05 0.04" euler="0 1.5708 0"/>
    </default>
    <default class="thigh">
      <geom type="capsule" fromto="0 0 0 0 0 -0.285" size="0.035"/>
    </default>
    <default class="shank">
      <geom type="capsule" fromto="0 0 0 0 0 -0.29" size="0.025"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.8 0.8 0.75 1"/>
    <!-- Standing height: the config sets the base pose; this is only the default. -->
    <body name="base" pos="0 0 0.55">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="28.2" diaginertia="0.40 1.10 1.25"/>
      <geom type="box" size="0.27 0.12 0.09"/>
      <!-- Camera on the front of the base. The site frame is the OpenCV camera frame (x right = base -y,
           y down = base -z, z forward = base +x); the MuJoCo camera (looking along its -z) is for rendering. -->
      <site name="camera" pos="0.42 0 0.05" xyaxes="0 -1 0 0 0 -1"/>
      <camera name="front" pos="0.42 0 0.05" xyaxes="0 -1 0 0 0 1" fovy="60"/>

      <body name="LF_HIP" pos="0.30 0.10 0">
        <inertial pos="0.03 0.03 0" mass="2.2" diaginertia="0.004 0.004 0.004"/>
        <joint name="LF_HAA" class="haa" axis="1 0 0"/>
        <geom class="hip"/>
        <body name="LF_THIGH" pos="0.06 0.07 -0.04">
          <inertial pos="0 0 -0.10" mass="1.5" diaginertia="0.012 0.012 0.002"/>
          <joint name="LF_HFE" class="hfe_front"/>
          <geom class="thigh"/>
          <body name="LF_SHANK" pos="0 0 -0.285">
            <inertial pos="0 0 -0.12" mass="0.5" diaginertia="0.005 0.005 0.0005"/>
            <joint name="LF_KFE" class="kfe_front"/>
            <geom class="shank"/>
            <geom type="sphere" pos="0 0 -0.29" size="0.03"/>
            <site name="LF_FOOT" pos="0 0 -0.32"/>
          </body>
        </body>
      </body>

      <body name="RF_HIP" pos="0.30 -0.10 0">
        <inertial pos="0.03 -0.03 0" mass="2.2" diaginertia="0.004 0.004 0.004"/>
        <joint name="RF_HAA" class="haa" axis="-1 0 0"/>
        <geom class="hip"/>
        <body name="RF_THIGH" pos="0.06 -0.07 -0.04">
          <inertial pos="0 0 -0.10" mass="1.5" diaginertia="0.012 0.012 0.002"/>
          <joint name="RF_HFE" class="hfe_front"/>
          <geom class="thigh"/>
          <body name="RF_SHANK" pos="0 0 -0.285">
            <inertial pos="0 0 -0.12" mass="0.5" diaginertia="0.005 0.005 0.0005"/>
            <joint name="RF_KFE" class="kfe_front"/>
            <geom class="shank"/>
            <geom type="sphere" pos="0 0 -0.29" size="0.03"/>
            <site name="RF_FOOT" pos="0 0 -0.32"/>
          </body>
        </body>
      </body>

      <body name="LH_HIP" pos="-0.30 0.10 0">
        <inertial pos="-0.03 0.03 0" mass="2.2" diaginertia="0.004 0.004 0.004"/>
        <joint name="LH_HAA" class="haa" axis="1 0 0"/>
        <geom class="hip"/>
        <body name="LH_THIGH" pos="-0.06 0.07 -0.04">
          <inertial pos="0 0 -0.10" mass="1.5" diaginertia="0.012 0.012 0.002"/>
          <joint name="LH_HFE" class="hfe_hind"/>
          <geom class="thigh"/>
          <body name="LH_SHANK" pos="0 0 -0.285">
            <inertial pos="0 0 -0.12" mass="0.5" diaginertia="0.005 0.005 0.0005"/>
            <joint name="LH_KFE" class="kfe_hind"/>
            <geom class="shank"/>
            <geom type="sphere" pos="0 0 -0.29" size="0.03"/>
            <site name="LH_FOOT" pos="0 0 -0.32"/>
          </body>
        </body>
      </body>

      <body name="RH_HIP" pos="-0.30 -0.10 0">
        <inertial pos="-0.03 -0.03 0" mass="2.2" diaginertia="0.004 0.004 0.004"/>
        <joint name="RH_HAA" class="haa" axis="-1 0 0"/>
        <geom class="hip"/>
        <body name="RH_THIGH" pos="-0.06 -0.07 -0.04">
          <inertial pos="0 0 -0.10" mass="1.5" diaginertia="0.012 0.012 0.002"/>
          <joint name="RH_HFE" class="hfe_hind"/>
          <geom class="thigh"/>
          <body name="RH_SHANK" pos="0 0 -0.285">
            <inertial pos="0 0 -0.12" mass="0.5" diaginertia="0.005 0.005 0.0005"/>
            <joint name="RH_KFE" class="kfe_hind"/>
            <geom class="shank"/>
            <geom type="sphere" pos="0 0 -0.29" size="0.03"/>
            <site name="RH_FOOT" pos="0 0 -0.32"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
