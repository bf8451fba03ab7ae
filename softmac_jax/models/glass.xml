<!-- softmac_jax: the pour task's free 6-DoF glass (SoftMAC demo_pour).
     World is y-up like the MPM domain (unit cube); gravity -9.8 along y; dt = env_dt = 1e-3.
     Mass and inertia about the COM as in SoftMAC's glass; the geom, a solid cylinder standing in for
     the glass (r 0.087, half-height 0.193, axis along y), is its collision geom (an MPM collider; for
     the hollow glass replace it by an sdf lathe/open-cup geom). -->
<mujoco model="glass">
  <option timestep="0.001" gravity="0 -9.8 0" integrator="Euler"/>
  <worldbody>
    <body name="glass" pos="0.70 0.3149 0.50">
      <freejoint name="glass_free"/>
      <inertial pos="0 0 0" mass="2.2687" diaginertia="0.0343 0.0100 0.0343"/>
      <geom name="glass" type="cylinder" size="0.087 0.193" pos="0 -0.042 0" euler="1.5707963 0 0" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
