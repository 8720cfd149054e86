<!-- The paper's 7-link planar biped in single support (Table 1) as an MJCF tree of six hinges,
     written for rnnctl (MIT). Used to check the closed form (rnnctl.robots.biped) against the
     generic algorithm: hinge q_i is the angle of link i relative to its parent, about +y, which
     turns z towards x, so the absolute angles are theta = T q (docs/model.md §5). The stance
     foot is the fixed base; every link's "up" is +z of its frame, and the swing links hang down. -->
<mujoco model="biped">
  <compiler angle="radian"/>
  <option gravity="0 0 -9.81"/>
  <default><joint type="hinge" axis="0 1 0"/></default>
  <worldbody>
    <body name="stance_calf">
      <joint name="q1"/>
      <inertial pos="0 0 0.223" mass="7.7" diaginertia="0.01 0.01 0.01"/>
      <body name="stance_thigh" pos="0 0 0.385">
        <joint name="q2"/>
        <inertial pos="0 0 0.21" mass="13.2" diaginertia="0.067 0.067 0.067"/>
        <body name="trunk" pos="0 0 0.412">
          <joint name="q3"/>
          <inertial pos="0 0 0.07" mass="5.9" diaginertia="0.01 0.01 0.01"/>
        </body>
        <body name="swing_thigh" pos="0 0 0.412">
          <joint name="q4"/>
          <inertial pos="0 0 -0.202" mass="13.2" diaginertia="0.067 0.067 0.067"/>
          <body name="swing_calf" pos="0 0 -0.412">
            <joint name="q5"/>
            <inertial pos="0 0 -0.162" mass="7.7" diaginertia="0.01 0.01 0.01"/>
            <body name="swing_foot" pos="0 0 -0.385">
              <joint name="q6"/>
              <inertial pos="0 0 -0.14" mass="8.2" diaginertia="0.028 0.028 0.028"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
