# Case 2: friction, links 2 and 4 50% heavier from 1.7 s, the nonlinear fault F of Eq. 36 from 3.6 s.
name: paper_case2
items:
  - {type: friction, coulomb: 0.5, viscous: 2.0}
  - {type: mass, links: [2, 4], factor: 1.5, onset: 1.7}
  - {type: nonlinear, magnitude: 1.0, onset: 3.6}
