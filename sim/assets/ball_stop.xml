<!-- Ball stopping: a velocity-servoed paddle must catch a rolling ball and stop it in a zone.

The paddle (a sphere of radius 5 cm, overhead tool tip) and the ball (radius
3 cm) each move on two slide joints at a fixed height, so the problem is
planar. The ball's rolling resistance (a constant 0.2 m/s^2 deceleration) is
applied by the task code (sim/ball_stop.py), so an untouched ball launched at
0.55-0.8 m/s rolls 0.75-1.6 m: across the whole arena. The only contact pair is paddle-ball (frictionless,
condim 1); the ball is held by a rim at |x|, |y| <= 0.38 (centre limit 0.35)
that the paddle reaches over (paddle centre limit 0.45).
-->
<mujoco model="ball_stop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" gravity="0 0 0" iterations="2" ls_iterations="6" integrator="Euler"/>
  <visual>
    <global offwidth="640" offheight="640"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" directional="true" diffuse="0.4 0.4 0.4" specular="0.1 0.1 0.1"/>
    <camera name="top" pos="0 0 1.3" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom name="table" type="box" size="0.5 0.5 0.01" pos="0 0 -0.01" rgba="0.75 0.85 0.75 1"/>
    <geom name="rim_px" type="box" size="0.005 0.385 0.01" pos="0.385 0 0.01" rgba="0.4 0.3 0.2 1"/>
    <geom name="rim_nx" type="box" size="0.005 0.385 0.01" pos="-0.385 0 0.01" rgba="0.4 0.3 0.2 1"/>
    <geom name="rim_py" type="box" size="0.385 0.005 0.01" pos="0 0.385 0.01" rgba="0.4 0.3 0.2 1"/>
    <geom name="rim_ny" type="box" size="0.385 0.005 0.01" pos="0 -0.385 0.01" rgba="0.4 0.3 0.2 1"/>
    <body name="zone" mocap="true" pos="0 0 0">
      <geom name="zone" type="cylinder" size="0.1 0.001" rgba="0.9 0.8 0.2 0.5"/>
    </body>
    <body name="paddle" pos="0 0 0.04">
      <joint name="paddle_x" type="slide" axis="1 0 0" range="-0.45 0.45"/>
      <joint name="paddle_y" type="slide" axis="0 1 0" range="-0.45 0.45"/>
      <geom name="paddle" type="sphere" size="0.05" mass="0.5" rgba="0.2 0.3 0.9 1"/>
    </body>
    <body name="ball" pos="0 0 0.04">
      <joint name="ball_x" type="slide" axis="1 0 0" range="-0.35 0.35"/>
      <joint name="ball_y" type="slide" axis="0 1 0" range="-0.35 0.35"/>
      <geom name="ball" type="sphere" size="0.03" mass="0.1" rgba="0.9 0.2 0.2 1"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="paddle" geom2="ball" condim="1"/>
  </contact>
  <actuator>
    <velocity name="paddle_x" joint="paddle_x" kv="25" forcerange="-30 30"/>
    <velocity name="paddle_y" joint="paddle_y" kv="25" forcerange="-30 30"/>
  </actuator>
</mujoco>
