# rnnctl's gait-like default (the paper gives none): theta0 + A (1 - cos(2 pi t / period)) / 2,
# around the robot's home posture with its amplitudes (configs/robot/*.yaml).
kind: gait
theta0: ${robot.home}
amplitude: ${robot.gait_amplitude}
period: ${robot.gait_period}
