# The paper's biped (Table 1), dynamics in closed form (rnnctl.robots.biped). The true plant
# equals the nominal model at t = 0 (mass_scale: per-link factors on the true plant).
kind: biped
name: biped
path: ""
damping: false
home: [0.37, -1.0, 0.75, -0.15, 0.56, 3.85]  # rad, theta(0) of paper Sec. 5
gait_amplitude: [0.25, 0.3, -0.1, 0.5, 0.4, 0.3]  # rad, rnnctl's gait (the paper gives none)
gait_period: 2.5  # s
omega_n: 20.0  # rad/s: KP = 0.00906, KD = 0.181 at Ts = 5 ms
friction_coulomb: 0.5  # N m, the friction of faults/arm_case2 (the paper's)
friction_viscous: 2.0  # N m s/rad
mass_scale: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
