<!--
  Unitree A1 with a rigid guide-dog harness, written for mjx_guidedog from the numbers in the
  project's REFERENCE (FT URDF: masses, COMs, inertias, joint placements and ranges). Primitive geoms
  only. See README.md beside this file for every modelling choice and the MJX tuning.

  Frames: x forward, y left, z up. Joint order FR, FL, RR, RL x (abduction, hip/thigh, knee/calf),
  the same as the motion files and the actuators below.
-->
<mujoco model="a1_harness">
  <compiler angle="radian" autolimits="true"/>

  <!-- MJX tuning (README.md): Euler, Newton with 1 iteration / 5 line-search steps, pyramidal cone.
       timestep is the environment's sim_dt; the control loop runs 15 substeps per policy step. -->
  <option timestep="0.0022" integrator="Euler" cone="pyramidal" solver="Newton"
          iterations="1" ls_iterations="5">
    <flag eulerdamp="disable"/>
  </option>

  <default>
    <default class="a1">
      <!-- armature 0.01 kg m^2: the reflected rotor inertia of the A1 motors (Menagerie). No
           frictionloss/damping: the environment's PD (Kd) is the only damping, as in FT. -->
      <joint armature="0.01" damping="0" frictionloss="0"/>
      <motor ctrlrange="-35.5 35.5"/>
      <!-- visual/inertia-free geoms: never collide (feet-only floor contacts) -->
      <geom contype="0" conaffinity="0" group="1" density="0" rgba="0.25 0.25 0.28 1"/>
      <default class="abduction">
        <joint axis="1 0 0" range="-0.802851 0.802851"/>
      </default>
      <default class="hip">
        <joint axis="0 1 0" range="-1.047198 4.188790"/>
      </default>
      <default class="knee">
        <joint axis="0 1 0" range="-2.696534 -0.916298"/>
      </default>
      <default class="foot">
        <!-- the only colliding robot geoms: 0.02 m spheres; friction 0.8 (Menagerie), randomised
             per episode in [0.5, 1.25] by the environment -->
        <geom type="sphere" size="0.02" contype="0" conaffinity="1" condim="3" group="0"
              friction="0.8 0.02 0.01" rgba="0.1 0.1 0.1 1"/>
      </default>
      <default class="harness">
        <geom type="capsule" contype="0" conaffinity="0" group="1" rgba="0.85 0.55 0.1 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="trunk" pos="0 0 0.2686" childclass="a1">
      <freejoint name="root"/>
      <inertial pos="0.012731 0.002186 0.000515" mass="4.713"
                diaginertia="0.01683993 0.056579028 0.064713601"/>
      <geom name="trunk_box" type="box" size="0.1335 0.097 0.057" rgba="0.6 0.6 0.62 1"/>
      <site name="imu" pos="0 0 0" size="0.01"/>

      <!-- Rigid harness (modelling choice, README.md): a saddle on the trunk, a post at the rear of
           the trunk and a handle bar rising backwards to where the person's hand holds it.
           0.60 kg in all, no joint: it moves with the trunk. -->
      <body name="harness" pos="0 0 0">
        <geom name="harness_saddle" type="box" size="0.06 0.1 0.008" pos="0.0 0 0.065" mass="0.20"
              contype="0" conaffinity="0" group="1" rgba="0.85 0.55 0.1 1"/>
        <geom name="harness_post" class="harness" size="0.012" fromto="-0.02 0 0.07 -0.12 0 0.30"
              mass="0.22"/>
        <geom name="harness_bar" class="harness" size="0.012" fromto="-0.12 0 0.30 -0.30 0 0.42"
              mass="0.13"/>
        <geom name="harness_grip" class="harness" size="0.015" fromto="-0.30 -0.06 0.42 -0.30 0.06 0.42"
              mass="0.05"/>
        <site name="handle" pos="-0.30 0 0.42" size="0.02" rgba="1 0 0 1"/>
      </body>

      <body name="FR_hip" pos="0.183 -0.047 0">
        <inertial pos="-0.003311 -0.000635 3.1e-05" mass="0.696"
                  diaginertia="0.000469246 0.00080749 0.000552929"/>
        <joint name="FR_hip_joint" class="abduction"/>
        <geom type="cylinder" size="0.046 0.02" quat="0.707107 0.707107 0 0"/>
        <body name="FR_thigh" pos="0 -0.08505 0">
          <inertial pos="-0.003237 0.022327 -0.027326" mass="1.013"
                    diaginertia="0.005529065 0.005139339 0.001367788"/>
          <joint name="FR_thigh_joint" class="hip"/>
          <geom type="capsule" size="0.02" fromto="0 0 0 0 0 -0.2"/>
          <body name="FR_calf" pos="0 0 -0.2">
            <inertial pos="0.006435 0 -0.107388" mass="0.166"
                      diaginertia="0.002997972 0.003014022 3.2426e-05"/>
            <joint name="FR_calf_joint" class="knee"/>
            <geom type="capsule" size="0.013" fromto="0 0 0 0 0 -0.2"/>
            <body name="FR_foot" pos="0 0 -0.2">
              <inertial pos="0 0 0" mass="0.06" diaginertia="9.6e-06 9.6e-06 9.6e-06"/>
              <geom name="FR_foot" class="foot"/>
              <site name="FR_foot" pos="0 0 0" size="0.021"/>
            </body>
          </body>
        </body>
      </body>

      <body name="FL_hip" pos="0.183 0.047 0">
        <inertial pos="-0.003311 0.000635 3.1e-05" mass="0.696"
                  diaginertia="0.000469246 0.00080749 0.000552929"/>
        <joint name="FL_hip_joint" class="abduction"/>
        <geom type="cylinder" size="0.046 0.02" quat="0.707107 0.707107 0 0"/>
        <body name="FL_thigh" pos="0 0.08505 0">
          <inertial pos="-0.003237 -0.022327 -0.027326" mass="1.013"
                    diaginertia="0.005529065 0.005139339 0.001367788"/>
          <joint name="FL_thigh_joint" class="hip"/>
          <geom type="capsule" size="0.02" fromto="0 0 0 0 0 -0.2"/>
          <body name="FL_calf" pos="0 0 -0.2">
            <inertial pos="0.006435 0 -0.107388" mass="0.166"
                      diaginertia="0.002997972 0.003014022 3.2426e-05"/>
            <joint name="FL_calf_joint" class="knee"/>
            <geom type="capsule" size="0.013" fromto="0 0 0 0 0 -0.2"/>
            <body name="FL_foot" pos="0 0 -0.2">
              <inertial pos="0 0 0" mass="0.06" diaginertia="9.6e-06 9.6e-06 9.6e-06"/>
              <geom name="FL_foot" class="foot"/>
              <site name="FL_foot" pos="0 0 0" size="0.021"/>
            </body>
          </body>
        </body>
      </body>

      <body name="RR_hip" pos="-0.183 -0.047 0">
        <inertial pos="0.003311 -0.000635 3.1e-05" mass="0.696"
                  diaginertia="0.000469246 0.00080749 0.000552929"/>
        <joint name="RR_hip_joint" class="abduction"/>
        <geom type="cylinder" size="0.046 0.02" quat="0.707107 0.707107 0 0"/>
        <body name="RR_thigh" pos="0 -0.08505 0">
          <inertial pos="-0.003237 0.022327 -0.027326" mass="1.013"
                    diaginertia="0.005529065 0.005139339 0.001367788"/>
          <joint name="RR_thigh_joint" class="hip"/>
          <geom type="capsule" size="0.02" fromto="0 0 0 0 0 -0.2"/>
          <body name="RR_calf" pos="0 0 -0.2">
            <inertial pos="0.006435 0 -0.107388" mass="0.166"
                      diaginertia="0.002997972 0.003014022 3.2426e-05"/>
            <joint name="RR_calf_joint" class="knee"/>
            <geom type="capsule" size="0.013" fromto="0 0 0 0 0 -0.2"/>
            <body name="RR_foot" pos="0 0 -0.2">
              <inertial pos="0 0 0" mass="0.06" diaginertia="9.6e-06 9.6e-06 9.6e-06"/>
              <geom name="RR_foot" class="foot"/>
              <site name="RR_foot" pos="0 0 0" size="0.021"/>
            </body>
          </body>
        </body>
      </body>

      <body name="RL_hip" pos="-0.183 0.047 0">
        <inertial pos="0.003311 0.000635 3.1e-05" mass="0.696"
                  diaginertia="0.000469246 0.00080749 0.000552929"/>
        <joint name="RL_hip_joint" class="abduction"/>
        <geom type="cylinder" size="0.046 0.02" quat="0.707107 0.707107 0 0"/>
        <body name="RL_thigh" pos="0 0.08505 0">
          <inertial pos="-0.003237 -0.022327 -0.027326" mass="1.013"
                    diaginertia="0.005529065 0.005139339 0.001367788"/>
          <joint name="RL_thigh_joint" class="hip"/>
          <geom type="capsule" size="0.02" fromto="0 0 0 0 0 -0.2"/>
          <body name="RL_calf" pos="0 0 -0.2">
            <inertial pos="0.006435 0 -0.107388" mass="0.166"
                      diaginertia="0.002997972 0.003014022 3.2426e-05"/>
            <joint name="RL_calf_joint" class="knee"/>
            <geom type="capsule" size="0.013" fromto="0 0 0 0 0 -0.2"/>
            <body name="RL_foot" pos="0 0 -0.2">
              <inertial pos="0 0 0" mass="0.06" diaginertia="9.6e-06 9.6e-06 9.6e-06"/>
              <geom name="RL_foot" class="foot"/>
              <site name="RL_foot" pos="0 0 0" size="0.021"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- torque actuators (N m); the environment computes PD, motor strength and the +-35.5 clip -->
    <motor name="FR_hip" joint="FR_hip_joint" class="a1"/>
    <motor name="FR_thigh" joint="FR_thigh_joint" class="a1"/>
    <motor name="FR_calf" joint="FR_calf_joint" class="a1"/>
    <motor name="FL_hip" joint="FL_hip_joint" class="a1"/>
    <motor name="FL_thigh" joint="FL_thigh_joint" class="a1"/>
    <motor name="FL_calf" joint="FL_calf_joint" class="a1"/>
    <motor name="RR_hip" joint="RR_hip_joint" class="a1"/>
    <motor name="RR_thigh" joint="RR_thigh_joint" class="a1"/>
    <motor name="RR_calf" joint="RR_calf_joint" class="a1"/>
    <motor name="RL_hip" joint="RL_hip_joint" class="a1"/>
    <motor name="RL_thigh" joint="RL_thigh_joint" class="a1"/>
    <motor name="RL_calf" joint="RL_calf_joint" class="a1"/>
  </actuator>

  <keyframe>
    <!-- default pose [0, 0.9, -1.8] per leg; trunk height = 0.4 cos(0.9) + 0.02 = 0.2686 m -->
    <key name="home" qpos="0 0 0.2686 1 0 0 0  0 0.9 -1.8  0 0.9 -1.8  0 0.9 -1.8  0 0.9 -1.8"
         ctrl="0 0 0 0 0 0 0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
