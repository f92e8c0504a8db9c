<!-- The Yin et al. (2021) pendulum (m = 0.15 kg point mass, l = 0.5 m), for rendering only.
     roa_gym steps the explicit-Euler model in numpy and writes qpos; MuJoCo never integrates it.
     qpos[0] = theta, theta = 0 upright (pole along +z). -->
<mujoco model="yin_pendulum">
  <option timestep="0.02" gravity="0 0 -10"/>
  <visual>
    <global offwidth="512" offheight="512"/>
    <quality shadowsize="2048"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="flat" rgb1="0.9 0.9 0.95" rgb2="0.9 0.9 0.95" width="32" height="32"/>
    <material name="pole" rgba="0.2 0.4 0.8 1"/>
    <material name="mass" rgba="0.85 0.3 0.2 1"/>
    <material name="base" rgba="0.3 0.3 0.3 1"/>
  </asset>
  <worldbody>
    <light name="top" pos="0 -1 2" dir="0 0.5 -1" castshadow="true"/>
    <camera name="fixed" pos="0 -1.7 0" xyaxes="1 0 0 0 0 1" fovy="45"/>
    <geom name="back" type="plane" pos="0 0.3 0" zaxis="0 -1 0" size="2 2 0.1" rgba="0.95 0.95 0.95 1"/>
    <geom name="pivot" type="cylinder" fromto="0 -0.03 0 0 0.03 0" size="0.03" material="base"/>
    <body name="pole" pos="0 0 0">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="0"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0 0 0.5" size="0.03" material="pole" mass="0"/>
      <geom name="mass" type="sphere" pos="0 0 0.5" size="0.07" material="mass" mass="0.15"/>
    </body>
  </worldbody>
</mujoco>
