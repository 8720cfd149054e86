# The paper's case 2 carried over to the planar two-link arm (robot=two_link): friction on both
# joints, the forearm twice as heavy from 1.7 s, the nonlinear fault of Eq. 36 on (shoulder, elbow)
# from 3.6 s.
name: two_link_case2
items:
  - {type: friction, coulomb: "${robot.friction_coulomb}", viscous: "${robot.friction_viscous}"}
  - {type: mass, links: [forearm], factor: 2.0, onset: 1.7}
  - {type: nonlinear, joints: [1, 2], magnitude: 1.0, onset: 3.6}
