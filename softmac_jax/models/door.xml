<!-- softmac_jax: the door task's hinged door (SoftMAC demo_door).
     y-up world, dt = env_dt = 1e-3.  Revolute joint about y at (0.25, 0, 0.3), limits +-3.14 rad,
     mass 0.01125 kg, inertia diag (2.83e-6, 7.83e-6, 1.06e-5) with the COM at the hinge (so gravity
     exerts no torque).  Collision geoms (MPM colliders; contype/conaffinity 0 keeps MuJoCo itself
     from colliding them): slab [0,0.5]x[0,0.3]x[0,0.025], two standoffs and the handle bar, in the
     door's local frame. -->
<mujoco model="door">
  <option timestep="0.001" gravity="0 -9.8 0" integrator="Euler"/>
  <worldbody>
    <body name="door" pos="0.25 0 0.3">
      <joint name="hinge" type="hinge" axis="0 1 0" pos="0 0 0" range="-3.14 3.14"/>
      <inertial pos="0 0 0" mass="0.01125" diaginertia="2.83e-6 7.83e-6 1.06e-5"/>
      <geom name="slab" type="box" size="0.25 0.15 0.0125" pos="0.25 0.15 0.0125" contype="0" conaffinity="0"/>
      <geom name="standoff_top" type="box" size="0.015 0.0125 0.02" pos="0.435 0.2375 0.045" contype="0" conaffinity="0"/>
      <geom name="standoff_bottom" type="box" size="0.015 0.0125 0.02" pos="0.435 0.0625 0.045" contype="0" conaffinity="0"/>
      <geom name="bar" type="box" size="0.015 0.1 0.0125" pos="0.435 0.15 0.0775" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
