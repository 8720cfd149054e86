# Computed-torque PD (Eq. 13). kp/kd null: derived from omega_n (rad/s) and zeta with Ts.
# The paper gives no gains; omega_n = 20 rad/s, zeta = 1 gives KP = 0.00906, KD = 0.181.
kp: null
kd: null
omega_n: ${robot.omega_n}  # rad/s, the robot's default (configs/robot/*.yaml)
zeta: 1.0
# The controller's nominal model: an MJCF or URDF file with the robot's joints ("": the robot's own).
model_path: ""
