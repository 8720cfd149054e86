# theta_d from a file: trajectory=file trajectory.path=my_gait.csv (time in s, then one angle in rad
# per joint, comma-separated).
kind: file
theta0: ${robot.home}
path: ???
