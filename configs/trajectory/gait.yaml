# rnnctl's gait-like default (the paper gives none): theta0 + A (1 - cos(2 pi t / period)) / 2.
kind: gait
theta0: [0.37, -1.0, 0.75, -0.15, 0.56, 3.85]
amplitude: [0.25, 0.3, -0.1, 0.5, 0.4, 0.3]
period: 2.5
