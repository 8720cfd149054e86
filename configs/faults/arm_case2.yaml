# The paper's case 2 carried over to an arm (experiment=arm_case2): friction on every joint
# (Eq. 35), the last link twice as heavy from 1.7 s (a payload of its own mass), and the
# nonlinear fault of Eq. 36 on the elbow (joint 4) and a wrist joint (6) from 3.6 s.
name: arm_case2
items:
  - {type: friction, coulomb: "${robot.friction_coulomb}", viscous: "${robot.friction_viscous}"}
  - {type: mass, links: [-1], factor: 2.0, onset: 1.7}
  - {type: nonlinear, joints: [4, 6], magnitude: 1.0, onset: 3.6}
