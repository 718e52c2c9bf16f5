<!-- Planar pushing: an actuated spherical pusher tip pushes a puck on a table.

The pusher and the puck each move on two slide joints (x, y) at a fixed
height, so the problem is exactly planar. The puck's sliding friction is
modelled as viscous joint damping (time constant mass/damping = 0.5 s), so a
kicked puck drifts about 0.5 s x kick speed before it stops. The only contact
pair is pusher-puck (frictionless, condim 1); the table edge is a joint limit
(a low rim at |x|,|y| <= 0.42 that holds the puck but that the pusher, an
overhead tool tip, reaches over up to |x|,|y| <= 0.47).
-->
<mujoco model="push">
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
    <geom name="table" type="box" size="0.5 0.5 0.01" pos="0 0 -0.01" rgba="0.85 0.85 0.8 1"/>
    <geom name="rim_px" type="box" size="0.005 0.425 0.01" pos="0.425 0 0.01" rgba="0.4 0.3 0.2 1"/>
    <geom name="rim_nx" type="box" size="0.005 0.425 0.01" pos="-0.425 0 0.01" rgba="0.4 0.3 0.2 1"/>
    <geom name="rim_py" type="box" size="0.425 0.005 0.01" pos="0 0.425 0.01" rgba="0.4 0.3 0.2 1"/>
    <geom name="rim_ny" type="box" size="0.425 0.005 0.01" pos="0 -0.425 0.01" rgba="0.4 0.3 0.2 1"/>
    <body name="goal" mocap="true" pos="0 0 0">
      <geom name="goal" type="cylinder" size="0.06 0.001" rgba="0.2 0.8 0.2 0.5"/>
    </body>
    <body name="pusher" pos="0 0 0.04">
      <joint name="pusher_x" type="slide" axis="1 0 0" range="-0.47 0.47"/>
      <joint name="pusher_y" type="slide" axis="0 1 0" range="-0.47 0.47"/>
      <geom name="pusher" type="sphere" size="0.03" mass="0.3" rgba="0.2 0.3 0.9 1"/>
    </body>
    <body name="puck" pos="0 0 0.04">
      <joint name="puck_x" type="slide" axis="1 0 0" range="-0.38 0.38" damping="0.4"/>
      <joint name="puck_y" type="slide" axis="0 1 0" range="-0.38 0.38" damping="0.4"/>
      <geom name="puck" type="sphere" size="0.04" mass="0.2" rgba="0.9 0.4 0.1 1"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="pusher" geom2="puck" condim="1"/>
  </contact>
  <actuator>
    <velocity name="pusher_x" joint="pusher_x" kv="15" forcerange="-20 20"/>
    <velocity name="pusher_y" joint="pusher_y" kv="15" forcerange="-20 20"/>
  </actuator>
</mujoco>
