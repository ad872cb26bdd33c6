<!-- The A1 + harness on a flat floor: the scene the environment and the C deployment loop load. -->
<mujoco model="a1_harness_scene">
  <include file="a1_harness.xml"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="120" elevation="-20" offwidth="1280" offheight="720"/>
  </visual>

  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="512" height="3072"/>
    <texture type="2d" name="groundplane" builtin="checker" mark="edge" rgb1="0.2 0.3 0.4"
             rgb2="0.1 0.2 0.3" markrgb="0.8 0.8 0.8" width="300" height="300"/>
    <material name="groundplane" texture="groundplane" texuniform="true" texrepeat="5 5" reflectance="0.2"/>
  </asset>

  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true"/>
    <!-- contype 1 / conaffinity 0: the floor collides only with geoms of conaffinity 1 (the feet).
         MuJoCo combines friction by the max of the two geoms, so the floor's 0.4 is below every
         foot friction the environment draws ([0.5, 1.25]): the foot's value is the contact's. -->
    <geom name="floor" size="0 0 0.05" type="plane" material="groundplane" contype="1" conaffinity="0"
          condim="3" friction="0.4 0.005 0.0001"/>
  </worldbody>
</mujoco>
