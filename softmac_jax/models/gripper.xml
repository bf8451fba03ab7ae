<!-- softmac_jax: the grip task's 2-finger prismatic gripper on a fixed palm (SoftMAC demo_grip).
     y-up world, gravity -9.8 along y, dt = env_dt = 1e-3.  Palm: box 0.6 x 0.3 x 0.15 at (0.5, 0.45, 0.5),
     welded to the world.  Fingers: cylinders r = 0.05, h = 0.2 at palm + (-+0.15, -0.25, 0), sliding along x,
     mass 1 kg, unit inertia, limits +-3 m.  Actions are the two joint forces (motors, N).
     The palm box and the finger cylinders (axis along y) are the collision geoms (MPM colliders;
     contype/conaffinity 0 keeps MuJoCo itself from colliding them). -->
<mujoco model="gripper">
  <option timestep="0.001" gravity="0 -9.8 0" integrator="Euler"/>
  <worldbody>
    <body name="palm" pos="0.5 0.45 0.5">
      <inertial pos="0 0 0" mass="0.01125" diaginertia="1.0546875e-4 3.5859375e-4 4.21875e-4"/>
      <geom name="palm" type="box" size="0.3 0.15 0.075" contype="0" conaffinity="0"/>
      <body name="finger1" pos="-0.15 -0.25 0">
        <joint name="finger1_slide" type="slide" axis="1 0 0" range="-3 3"/>
        <inertial pos="0 0 0" mass="1.0" diaginertia="1 1 1"/>
        <geom name="finger1" type="cylinder" size="0.05 0.1" euler="1.5707963 0 0" contype="0" conaffinity="0"/>
      </body>
      <body name="finger2" pos="0.15 -0.25 0">
        <joint name="finger2_slide" type="slide" axis="1 0 0" range="-3 3"/>
        <inertial pos="0 0 0" mass="1.0" diaginertia="1 1 1"/>
        <geom name="finger2" type="cylinder" size="0.05 0.1" euler="1.5707963 0 0" contype="0" conaffinity="0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="finger1_force" joint="finger1_slide" gear="1"/>
    <motor name="finger2_force" joint="finger2_slide" gear="1"/>
  </actuator>
</mujoco>
