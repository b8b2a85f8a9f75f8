<!--
  Point mass in a 2-D maze, written for dstacks_jax after D4RL's maze2d physical facts:
  timestep 0.01, no gravity, Euler integrator, 20 solver iterations, joint damping 1,
  sphere of radius 0.1 and density 1000 driven by two motors (gear 100, ctrl in [-1, 1]),
  frictionless contacts (condim 1) with 1 x 1 x 0.4 wall boxes.
  Differences from D4RL, on purpose:
    * geom margin 0 (D4RL: 0.002), because MJX's sphere-box collision ignores margins
      and MuJoCo C and MJX then disagree (positions drift apart by up to ~0.2 in 300 steps);
    * the particle body sits at the origin, so qpos is the world position; the walls
      are shifted by D4RL's body offset instead (wall of grid cell (i, j) centred at
      (i - 0.2, j - 0.2)), which keeps qpos in D4RL's coordinates;
    * no ground plane: the ball has no z freedom, so its contact cannot act.
  The WALLS comment below is replaced by one <geom> per wall cell.
-->
<mujoco model="maze2d_point_mass">
  <compiler inertiafromgeom="true" angle="radian"/>
  <option timestep="0.01" gravity="0 0 0" iterations="20" integrator="Euler"/>
  <default>
    <joint damping="1" limited="false"/>
    <geom friction=".5 .1 .1" density="1000" margin="0" condim="1" contype="2" conaffinity="1"/>
  </default>
  <worldbody>
    <body name="particle" pos="0 0 0">
      <geom name="particle_geom" type="sphere" size="0.1" contype="1" rgba="0.2 0.3 1.0 1"/>
      <joint name="ball_x" type="slide" pos="0 0 0" axis="1 0 0"/>
      <joint name="ball_y" type="slide" pos="0 0 0" axis="0 1 0"/>
    </body>
    <!-- WALLS -->
  </worldbody>
  <actuator>
    <motor joint="ball_x" ctrlrange="-1 1" ctrllimited="true" gear="100"/>
    <motor joint="ball_y" ctrlrange="-1 1" ctrllimited="true" gear="100"/>
  </actuator>
</mujoco>
