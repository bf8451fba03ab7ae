<!-- softmac_jax: mesh-free Franka Emika Panda (7 arm hinges + 2 finger slides, 9 position servos).
     Kinematics, inertias, joint damping/armature/ranges and actuator gains are those published in
     MuJoCo Menagerie, franka_emika_panda (mjx_panda.xml), Apache-2.0, Copyright DeepMind Technologies
     Limited / Franka Emika; see http://www.apache.org/licenses/LICENSE-2.0.  Changes here: meshes
     removed; of the collision geoms, the hand's capsule and the four box pads of each finger kept
     (the arm links' collision meshes dropped); fingers actuated independently.
     y-up world: gravity 0 -9.81 0 and the base link0 rotated by -90 deg about x (quat 1 -1 0 0),
     so the robot's own z (joint1's axis, "up" in Menagerie) is the world's +y and its x stays the
     world's x; every other number is Menagerie's, in the robot's own frames.  dt = 2e-3.
     contype/conaffinity 0: MuJoCo itself does not collide the geoms (this engine has no rigid-rigid
     contact); they are the MPM colliders. -->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" gravity="0 -9.81 0" integrator="Euler"/>
  <default>
    <default class="panda">
      <joint armature="0.1" damping="1" axis="0 0 1" range="-2.8973 2.8973"/>
      <geom contype="0" conaffinity="0" type="box"/>
      <position forcerange="-100 100"/>
      <default class="finger">
        <joint axis="0 1 0" type="slide" range="0 0.04"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="link0" childclass="panda" quat="1 -1 0 0">
      <inertial mass="0.629769" pos="-0.041018 -0.00014 0.049974" fullinertia="0.00315 0.00388 0.004285 8.2904e-7 0.00015 8.2299e-6"/>
      <body name="link1" pos="0 0 0.333">
        <inertial mass="4.970684" pos="0.003875 0.002081 -0.04762" fullinertia="0.70337 0.70661 0.0091170 -0.00013900 0.0067720 0.019169"/>
        <joint name="joint1" damping="40"/>
        <body name="link2" quat="1 -1 0 0">
          <inertial mass="0.646926" pos="-0.003141 -0.02872 0.003495" fullinertia="0.0079620 2.8110e-2 2.5995e-2 -3.925e-3 1.0254e-2 7.04e-4"/>
          <joint name="joint2" range="-1.7628 1.7628" damping="40"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0">
            <joint name="joint3" damping="40"/>
            <inertial mass="3.228604" pos="2.7518e-2 3.9252e-2 -6.6502e-2" fullinertia="3.7242e-2 3.6155e-2 1.083e-2 -4.761e-3 -1.1396e-2 -1.2805e-2"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0">
              <inertial mass="3.587895" pos="-5.317e-2 1.04419e-1 2.7454e-2" fullinertia="2.5853e-2 1.9552e-2 2.8323e-2 7.796e-3 -1.332e-3 8.641e-3"/>
              <joint name="joint4" range="-3.0718 -0.0698" damping="40"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                <inertial mass="1.225946" pos="-1.1953e-2 4.1065e-2 -3.8437e-2" fullinertia="3.5549e-2 2.9474e-2 8.627e-3 -2.117e-3 -4.037e-3 2.29e-4"/>
                <joint name="joint5" damping="2"/>
                <body name="link6" quat="1 1 0 0">
                  <inertial mass="1.666555" pos="6.0149e-2 -1.4117e-2 -1.0517e-2" fullinertia="1.964e-3 4.354e-3 5.433e-3 1.09e-4 -1.158e-3 3.41e-4"/>
                  <joint name="joint6" range="-0.0175 3.7525" damping="2"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0">
                    <inertial mass="7.35522e-01" pos="1.0517e-2 -4.252e-3 6.1597e-2" fullinertia="1.2516e-2 1.0027e-2 4.815e-3 -4.28e-4 -1.196e-3 -7.41e-4"/>
                    <joint name="joint7" damping="2"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">
                      <inertial mass="0.73" pos="-0.01 0 0.03" diaginertia="0.001 0.0025 0.0017"/>
                      <geom name="hand_capsule" type="capsule" size="0.04 0.06" pos="0 0 0.03" quat="1 1 0 0"/>
                      <site name="gripper" pos="0 0 0.1"/>
                      <body name="left_finger" pos="0 0 0.0584">
                        <inertial mass="0.015" pos="0 0 0" diaginertia="2.375e-6 2.375e-6 7.5e-7"/>
                        <joint name="finger_joint1" class="finger" damping="10"/>
                        <geom name="left_pad1" size="0.011 0.0075 0.01" pos="0 0.0185 0.011"/>
                        <geom name="left_pad2" size="0.011 0.0044 0.0019" pos="0 0.0068 0.0022"/>
                        <geom name="left_pad3" size="0.00875 0.0035 0.01175" pos="0 0.0159 0.02835" quat="1 0.25 0 0"/>
                        <geom name="left_pad4" size="0.00875 0.0076 0.00825" pos="0 0.00758 0.04525"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1">
                        <inertial mass="0.015" pos="0 0 0" diaginertia="2.375e-6 2.375e-6 7.5e-7"/>
                        <joint name="finger_joint2" class="finger" damping="10"/>
                        <geom name="right_pad1" size="0.011 0.0075 0.01" pos="0 0.0185 0.011"/>
                        <geom name="right_pad2" size="0.011 0.0044 0.0019" pos="0 0.0068 0.0022"/>
                        <geom name="right_pad3" size="0.00875 0.0035 0.01175" pos="0 0.0159 0.02835" quat="1 0.25 0 0"/>
                        <geom name="right_pad4" size="0.00875 0.0076 0.00825" pos="0 0.00758 0.04525"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position class="panda" name="actuator1" joint="joint1" kp="1000" kv="20" ctrlrange="-2.8973 2.8973"/>
    <position class="panda" name="actuator2" joint="joint2" kp="1000" kv="20" ctrlrange="-1.7628 1.7628"/>
    <position class="panda" name="actuator3" joint="joint3" kp="750" kv="4" ctrlrange="-2.8973 2.8973"/>
    <position class="panda" name="actuator4" joint="joint4" kp="750" kv="4" ctrlrange="-3.0718 -0.0698"/>
    <position class="panda" name="actuator5" joint="joint5" kp="300" kv="2" forcerange="-12 12" ctrlrange="-2.8973 2.8973"/>
    <position class="panda" name="actuator6" joint="joint6" kp="300" kv="2" forcerange="-12 12" ctrlrange="-0.0175 3.7525"/>
    <position class="panda" name="actuator7" joint="joint7" kp="300" kv="2" forcerange="-12 12"/>
    <position class="panda" name="finger1" joint="finger_joint1" kp="350" kv="10" ctrlrange="0 0.04" forcerange="-100 100"/>
    <position class="panda" name="finger2" joint="finger_joint2" kp="350" kv="10" ctrlrange="0 0.04" forcerange="-100 100"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="0 0 0 -1.57079 0 1.57079 -0.7853 0.04 0.04" ctrl="0 0 0 -1.57079 0 1.57079 -0.7853 0.04 0.04"/>
  </keyframe>
</mujoco>
