# Hold the robot's home posture.
kind: hold
theta0: ${robot.home}
