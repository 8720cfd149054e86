# Primary config of train_sim.py. The schema (types, ranges, units) is rnnctl/config.py.
defaults:
  - base_config
  - robot: paper
  - controller: pd
  - rnn: conic
  - trajectory: gait
  - faults: paper_case2
  - sweep: none
  - sim: default
  - hydra: default
  - experiment: paper_case2
  - _self_

seed: 0
resume: null
overwrite: false
