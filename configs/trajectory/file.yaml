# theta_d from a file: trajectory=file trajectory.path=my_gait.csv (time in s + 6 angles in rad).
kind: file
theta0: [0.37, -1.0, 0.75, -0.15, 0.56, 3.85]
path: ???
