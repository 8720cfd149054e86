# The paper's biped written as an MJCF tree of six relative hinges (rnnctl/robots/data/biped.xml),
# through the generic rigid-body algorithm: joint angles q with theta = T q (docs/model.md §5).
# For checking the closed form; the default gait is the biped's, mapped to relative angles.
kind: mjcf
name: biped_mjcf
path: ""
damping: false
home: [0.37, -1.37, 1.75, 0.85, 0.71, 3.29]  # rad, T^-1 theta(0) of paper Sec. 5
gait_amplitude: [0.25, 0.05, -0.4, 0.2, -0.1, -0.1]  # rad, T^-1 of the biped's amplitudes
gait_period: 2.5
omega_n: 20.0
friction_coulomb: 0.5  # N m, the friction of faults/arm_case2 (the paper's)
friction_viscous: 2.0  # N m s/rad
mass_scale: []
