# The true robot is the robot's MJCF file stepped by MuJoCo (rnnctl.MujocoPlant): its own
# integrator, the file's damping, armature, joint limits and torque limits; the controller keeps
# the torch model of the same file (without damping unless robot.damping=true). Needs an MJCF
# robot (robot=panda, iiwa14, two_link, biped_mjcf, mjcf, menagerie) and pip install -e ".[mujoco]".
kind: mujoco
integrator: implicitfast  # euler | implicitfast | implicit | rk4 (MuJoCo's)
exact: false  # true: Euler, eulerdamp/constraints/springs off, no clipping: MuJoCo's step is Eq. 11
joint_limits: true
torque_limits: true
threads: 1  # MuJoCo threads stepping the batch; results do not depend on it
