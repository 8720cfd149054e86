# A MuJoCo Menagerie robot through the mujoco-menagerie package, which downloads it on first use
# (so it needs the network): robot=menagerie robot.name=universal_robots_ur5e. Offline, download
# the model yourself and use robot=mjcf robot.path=... instead. Robots with a free or ball joint
# (humanoids, quadrupeds) are refused: rnnctl's rigid-body model is fixed-base.
kind: menagerie
name: ""  # required: robot.name=<a Menagerie model>
path: ""
damping: false
home: null
gait_amplitude: null
gait_period: 2.5
omega_n: 20.0
friction_coulomb: 0.5  # N m, the friction of faults/arm_case2 (the paper's)
friction_viscous: 2.0  # N m s/rad
mass_scale: []
