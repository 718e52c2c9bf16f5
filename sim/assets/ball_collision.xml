<!-- Two balls roll on a rimmed table and collide; no agent (a world-model prediction scene).

Each ball (radius 4 cm, 0.1 kg) moves on two slide joints at a fixed height.
Rolling loss is viscous joint damping (time constant 0.1 kg / 0.025 = 4 s).
The ball-ball pair is frictionless (condim 1) and, like the rim (a joint
limit at |x|, |y| <= 0.41, drawn at 0.45), uses a direct spring-damper
solref="-2500 -6" (stiffness, damping): contacts last ~0.06 s, penetrate
~1 cm at 0.5 m/s and have restitution ~0.85, so the balls bounce off each
other and off the rim. (MuJoCo's default time-constant solref makes these
collisions nearly inelastic.)
-->
<mujoco model="ball_collision">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" gravity="0 0 0" iterations="2" ls_iterations="6" integrator="Euler"/>
  <visual>
    <global offwidth="640" offheight="640"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0"/>
    <joint type="slide" damping="0.025" range="-0.41 0.41" solreflimit="-2500 -6"/>
  </default>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" directional="true" diffuse="0.4 0.4 0.4" specular="0.1 0.1 0.1"/>
    <camera name="top" pos="0 0 1.3" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom name="table" type="box" size="0.5 0.5 0.01" pos="0 0 -0.01" rgba="0.2 0.5 0.3 1"/>
    <geom name="rim_px" type="box" size="0.005 0.455 0.01" pos="0.455 0 0.01" rgba="0.4 0.3 0.2 1"/>
    <geom name="rim_nx" type="box" size="0.005 0.455 0.01" pos="-0.455 0 0.01" rgba="0.4 0.3 0.2 1"/>
    <geom name="rim_py" type="box" size="0.455 0.005 0.01" pos="0 0.455 0.01" rgba="0.4 0.3 0.2 1"/>
    <geom name="rim_ny" type="box" size="0.455 0.005 0.01" pos="0 -0.455 0.01" rgba="0.4 0.3 0.2 1"/>
    <body name="ball1" pos="0 0 0.04">
      <joint name="ball1_x" axis="1 0 0"/>
      <joint name="ball1_y" axis="0 1 0"/>
      <geom name="ball1" type="sphere" size="0.04" mass="0.1" rgba="0.95 0.95 0.95 1"/>
    </body>
    <body name="ball2" pos="0 0 0.04">
      <joint name="ball2_x" axis="1 0 0"/>
      <joint name="ball2_y" axis="0 1 0"/>
      <geom name="ball2" type="sphere" size="0.04" mass="0.1" rgba="0.9 0.1 0.1 1"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="ball1" geom2="ball2" condim="1" solref="-2500 -6"/>
  </contact>
</mujoco>
