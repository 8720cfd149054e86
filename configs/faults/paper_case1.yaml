# Case 1: friction only, Eq. 35.
name: paper_case1
items:
  - {type: friction, coulomb: 0.5, viscous: 2.0}
