<!--
  Digit-like biped from primitives (open kinematic chain), for MJX.

  Figures from ../shared/notes/platform.md (Agility Digit): 48 kg, hips +-0.091 m,
  foot 0.235 x 0.08 m, standing pelvis 1.0 m (keyframe "stand"), nominal crouch 0.92 m
  (keyframe "crouch"), Digit's torque limits. Arms are lumped into the torso.
  Each leg: hip roll (x), hip yaw (z), hip pitch (y), knee (y), ankle pitch (y), ankle roll (x).
  Zero pose = straight legs (pelvis 1.02 m above the sole); positive pitch swings a link backwards.

  Collision: only the 4 foot spheres per leg (contype 1) touch the ground (conaffinity 1).
  mjx_loco.robot.load_model() swaps the floor plane for the hfield geom "terrain" when asked.
  Keep the two keyframes in sync with mjx_loco/robot.py (test_robot checks them).
-->
<mujoco model="digit_like">
  <compiler angle="radian" autolimits="true"/>
  <!-- 1 kHz, Newton with few iterations; no implicit damping (TSID's model M qdd + h = B tau + ... is then exact). -->
  <option timestep="0.001" integrator="Euler" solver="Newton" iterations="4" ls_iterations="6"
          cone="pyramidal" jacobian="dense">
    <flag eulerdamp="disable"/>
  </option>
  <size memory="1M"/>

  <default>
    <geom contype="0" conaffinity="0" rgba="0.55 0.55 0.6 1"/>
    <joint type="hinge" damping="1.0"/>
    <motor ctrllimited="true"/>
    <default class="foot_sphere">
      <geom type="sphere" size="0.015" contype="1" conaffinity="0" condim="3" friction="1.0 0.005 0.0001"
            rgba="0.9 0.3 0.2 1"/>
    </default>
    <default class="viz">
      <geom contype="0" conaffinity="0" group="1"/>
    </default>
    <!-- armature = reflected rotor inertia (Digit-like gear ratios) -->
    <default class="hip_roll"><joint axis="1 0 0" armature="0.173"/></default>
    <default class="hip_yaw"><joint axis="0 0 1" armature="0.0676"/></default>
    <default class="hip_pitch"><joint axis="0 1 0" armature="0.1206"/></default>
    <default class="knee"><joint axis="0 1 0" armature="0.1206"/></default>
    <default class="ankle_pitch"><joint axis="0 1 0" armature="0.0363" damping="0.5"/></default>
    <default class="ankle_roll"><joint axis="1 0 0" armature="0.0363" damping="0.5"/></default>
  </default>

  <asset>
    <material name="floor_mat" rgba="0.75 0.8 0.85 1"/>
    <material name="body_mat" rgba="0.35 0.4 0.5 1"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="floor_mat" contype="0" conaffinity="1"/>

    <body name="pelvis" pos="0 0 1.02">
      <freejoint name="base"/>
      <!-- torso + arms lumped: 28 kg -->
      <inertial pos="0 0 0.15" mass="28" diaginertia="0.894 0.75 0.444"/>
      <site name="pelvis" pos="0 0 0" size="0.02"/>
      <geom class="viz" type="box" pos="0 0 0.22" size="0.1 0.15 0.2" material="body_mat"/>
      <geom class="viz" type="box" pos="0 0 0" size="0.08 0.13 0.05" material="body_mat"/>
      <camera name="track" pos="0 -3 0.2" xyaxes="1 0 0 0 0.1 1" mode="trackcom"/>

      <!-- ===================== left leg ===================== -->
      <body name="left_hip_roll" pos="0 0.091 -0.05">
        <joint name="left_hip_roll" class="hip_roll"/>
        <inertial pos="0 0 0" mass="1.2" diaginertia="0.002 0.002 0.002"/>
        <geom class="viz" type="sphere" size="0.045"/>
        <body name="left_hip_yaw" pos="0 0 -0.02">
          <joint name="left_hip_yaw" class="hip_yaw"/>
          <inertial pos="0 0 0" mass="1.0" diaginertia="0.0015 0.0015 0.0015"/>
          <body name="left_thigh" pos="0 0 0">
            <joint name="left_hip_pitch" class="hip_pitch"/>
            <inertial pos="0 0 -0.18" mass="5.5" diaginertia="0.093 0.093 0.01"/>
            <geom class="viz" type="capsule" fromto="0 0 0 0 0 -0.45" size="0.045"/>
            <body name="left_shin" pos="0 0 -0.45">
              <joint name="left_knee" class="knee"/>
              <inertial pos="0 0 -0.18" mass="1.6" diaginertia="0.025 0.025 0.002"/>
              <geom class="viz" type="capsule" fromto="0 0 0 0 0 -0.45" size="0.03"/>
              <body name="left_ankle" pos="0 0 -0.45">
                <joint name="left_ankle_pitch" class="ankle_pitch"/>
                <inertial pos="0 0 0" mass="0.1" diaginertia="0.0001 0.0001 0.0001"/>
                <body name="left_foot" pos="0 0 0">
                  <joint name="left_ankle_roll" class="ankle_roll"/>
                  <inertial pos="0.0275 0 -0.03" mass="0.6" diaginertia="0.00037 0.0028 0.0031"/>
                  <geom class="viz" type="box" pos="0.0275 0 -0.035" size="0.1175 0.04 0.015" material="body_mat"/>
                  <geom name="left_heel_inner" class="foot_sphere" pos="-0.075 -0.025 -0.035"/>
                  <geom name="left_heel_outer" class="foot_sphere" pos="-0.075 0.025 -0.035"/>
                  <geom name="left_toe_inner" class="foot_sphere" pos="0.13 -0.025 -0.035"/>
                  <geom name="left_toe_outer" class="foot_sphere" pos="0.13 0.025 -0.035"/>
                  <!-- contact points: bottoms of the spheres; sole centre -->
                  <site name="left_heel_inner" pos="-0.075 -0.025 -0.05" size="0.005"/>
                  <site name="left_heel_outer" pos="-0.075 0.025 -0.05" size="0.005"/>
                  <site name="left_toe_inner" pos="0.13 -0.025 -0.05" size="0.005"/>
                  <site name="left_toe_outer" pos="0.13 0.025 -0.05" size="0.005"/>
                  <site name="left_foot" pos="0.0275 0 -0.05" size="0.01"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>

      <!-- ===================== right leg ===================== -->
      <body name="right_hip_roll" pos="0 -0.091 -0.05">
        <joint name="right_hip_roll" class="hip_roll"/>
        <inertial pos="0 0 0" mass="1.2" diaginertia="0.002 0.002 0.002"/>
        <geom class="viz" type="sphere" size="0.045"/>
        <body name="right_hip_yaw" pos="0 0 -0.02">
          <joint name="right_hip_yaw" class="hip_yaw"/>
          <inertial pos="0 0 0" mass="1.0" diaginertia="0.0015 0.0015 0.0015"/>
          <body name="right_thigh" pos="0 0 0">
            <joint name="right_hip_pitch" class="hip_pitch"/>
            <inertial pos="0 0 -0.18" mass="5.5" diaginertia="0.093 0.093 0.01"/>
            <geom class="viz" type="capsule" fromto="0 0 0 0 0 -0.45" size="0.045"/>
            <body name="right_shin" pos="0 0 -0.45">
              <joint name="right_knee" class="knee"/>
              <inertial pos="0 0 -0.18" mass="1.6" diaginertia="0.025 0.025 0.002"/>
              <geom class="viz" type="capsule" fromto="0 0 0 0 0 -0.45" size="0.03"/>
              <body name="right_ankle" pos="0 0 -0.45">
                <joint name="right_ankle_pitch" class="ankle_pitch"/>
                <inertial pos="0 0 0" mass="0.1" diaginertia="0.0001 0.0001 0.0001"/>
                <body name="right_foot" pos="0 0 0">
                  <joint name="right_ankle_roll" class="ankle_roll"/>
                  <inertial pos="0.0275 0 -0.03" mass="0.6" diaginertia="0.00037 0.0028 0.0031"/>
                  <geom class="viz" type="box" pos="0.0275 0 -0.035" size="0.1175 0.04 0.015" material="body_mat"/>
                  <geom name="right_heel_inner" class="foot_sphere" pos="-0.075 0.025 -0.035"/>
                  <geom name="right_heel_outer" class="foot_sphere" pos="-0.075 -0.025 -0.035"/>
                  <geom name="right_toe_inner" class="foot_sphere" pos="0.13 0.025 -0.035"/>
                  <geom name="right_toe_outer" class="foot_sphere" pos="0.13 -0.025 -0.035"/>
                  <site name="right_heel_inner" pos="-0.075 0.025 -0.05" size="0.005"/>
                  <site name="right_heel_outer" pos="-0.075 -0.025 -0.05" size="0.005"/>
                  <site name="right_toe_inner" pos="0.13 0.025 -0.05" size="0.005"/>
                  <site name="right_toe_outer" pos="0.13 -0.025 -0.05" size="0.005"/>
                  <site name="right_foot" pos="0.0275 0 -0.05" size="0.01"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- torque control; ctrlrange = Digit's torque limits (Nm) -->
  <actuator>
    <motor name="left_hip_roll" joint="left_hip_roll" ctrlrange="-113 113"/>
    <motor name="left_hip_yaw" joint="left_hip_yaw" ctrlrange="-79 79"/>
    <motor name="left_hip_pitch" joint="left_hip_pitch" ctrlrange="-217 217"/>
    <motor name="left_knee" joint="left_knee" ctrlrange="-231 231"/>
    <motor name="left_ankle_pitch" joint="left_ankle_pitch" ctrlrange="-45 45"/>
    <motor name="left_ankle_roll" joint="left_ankle_roll" ctrlrange="-42 42"/>
    <motor name="right_hip_roll" joint="right_hip_roll" ctrlrange="-113 113"/>
    <motor name="right_hip_yaw" joint="right_hip_yaw" ctrlrange="-79 79"/>
    <motor name="right_hip_pitch" joint="right_hip_pitch" ctrlrange="-217 217"/>
    <motor name="right_knee" joint="right_knee" ctrlrange="-231 231"/>
    <motor name="right_ankle_pitch" joint="right_ankle_pitch" ctrlrange="-45 45"/>
    <motor name="right_ankle_roll" joint="right_ankle_roll" ctrlrange="-42 42"/>
  </actuator>

  <!-- pelvis height = sole-to-pelvis; hip pitch -a, knee 2a, ankle pitch -a keep the foot flat
       under the hip: a = acos((h - 0.12) / 0.9) -->
  <keyframe>
    <key name="stand" qpos="0 0 1.0 1 0 0 0
                           0 0 -0.211211 0.422422 -0.211211 0
                           0 0 -0.211211 0.422422 -0.211211 0"/>
    <key name="crouch" qpos="0 0 0.92 1 0 0 0
                            0 0 -0.475882 0.951765 -0.475882 0
                            0 0 -0.475882 0.951765 -0.475882 0"/>
  </keyframe>
</mujoco>
