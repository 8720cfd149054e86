# No vectorized sweep: one rollout per controller.
beta: []
seeds: 1
fault: -1
onset: []
magnitude: []
