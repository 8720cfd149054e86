# Any fixed-base robot of hinge and slide joints: robot=mjcf robot.path=my_arm.xml (MJCF or URDF,
# compiled by MuJoCo). home null: the file's 'home' keyframe (else qpos0); gait_amplitude null:
# 0.2 rad on every joint. Faults must name joints and links that exist (numbers, -1 for the
# last, or names): e.g. faults=arm_case2.
kind: mjcf
name: mjcf  # a label for messages and figures
path: ""  # required: robot.path=<an MJCF or URDF file>
damping: false
home: null
gait_amplitude: null
gait_period: 2.5
omega_n: 20.0
friction_coulomb: 0.5  # N m, the friction of faults/arm_case2 (the paper's)
friction_viscous: 2.0  # N m s/rad
mass_scale: []
