# Hold the start posture.
kind: hold
theta0: [0.37, -1.0, 0.75, -0.15, 0.56, 3.85]
