# Franka Emika Panda, 7 joints (rnnctl/robots/data/panda.xml: Menagerie's inertial data, Apache-2.0).
# The nominal model leaves out the file's joint damping (1 N m s/rad) unless robot.damping=true.
kind: mjcf
name: panda
path: ""
damping: false
home: [0.0, 0.0, 0.0, -1.57079, 0.0, 1.57079, -0.7853]  # rad, the file's home keyframe
gait_amplitude: [0.4, 0.3, 0.3, 0.4, 0.4, 0.4, 0.4]  # rad, inside every joint's range
gait_period: 2.5  # s
omega_n: 20.0  # rad/s
friction_coulomb: 0.5  # N m, the friction of faults/arm_case2 (the paper's)
friction_viscous: 2.0  # N m s/rad
mass_scale: []
