# A planar two-link arm (rnnctl/robots/data/two_link.xml): the textbook case of computed torque.
kind: mjcf
name: two_link
path: ""
damping: false
home: [-0.3, 0.6]  # rad, the file's home keyframe
gait_amplitude: [0.5, 0.6]  # rad: shoulder and elbow swing up and back
gait_period: 2.5  # s
omega_n: 20.0  # rad/s
friction_coulomb: 0.5  # N m, the friction of faults/arm_case2 (the paper's)
friction_viscous: 2.0  # N m s/rad
mass_scale: []
