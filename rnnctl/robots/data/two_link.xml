<!-- rnnctl's planar two-link arm (the textbook case), written for rnnctl; MIT, as rnnctl.
     Links along +x of their frames, hinges about -y, so positive angles lift the arm in the
     x-z plane against gravity (-z). Uniform rods: com at mid-length, I = m l^2 / 12. -->
<mujoco model="two_link">
  <compiler angle="radian" autolimits="true"/>
  <option gravity="0 0 -9.81"/>
  <worldbody>
    <body name="upper_arm" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 -1 0" range="-3.1416 3.1416"/>
      <inertial pos="0.25 0 0" mass="2.0" diaginertia="0.0005 0.041667 0.041667"/>
      <body name="forearm" pos="0.5 0 0">
        <joint name="elbow" type="hinge" axis="0 -1 0" range="-2.6 2.6"/>
        <inertial pos="0.2 0 0" mass="1.5" diaginertia="0.0003 0.02 0.02"/>
      </body>
    </body>
  </worldbody>
  <keyframe>
    <key name="home" qpos="-0.3 0.6"/>
  </keyframe>
</mujoco>
