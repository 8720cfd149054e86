# The true robot is Eq. 11 on the robot's own torch model (with robot.mass_scale and the
# faults): the paper's setting. The keys below are the MuJoCo plant's and unused here.
kind: torch
integrator: implicitfast
exact: false
joint_limits: true
torque_limits: true
threads: 1
