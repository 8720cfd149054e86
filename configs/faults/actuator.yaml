# Friction, then the swing-thigh motor (joint 4) loses half its effectiveness at 1.7 s.
name: actuator
items:
  - {type: friction, coulomb: 0.5, viscous: 2.0}
  - {type: actuator, joints: [4], effectiveness: 0.5, onset: 1.7}
