# Primary config of train_sim.py. The schema (types, ranges, units) is rnnctl/experiments/config.py.
defaults:
  - base_config
  - robot: biped
  - plant: torch
  - controller: pd
  - rnn: conic
  - trajectory: gait
  - faults: paper_case2
  - sweep: none
  - sim: default
  - hydra: default
  - experiment: paper_case2
  - override hydra/help: rnnctl
  - override hydra/job_logging: stdout  # rnnctl prints; no empty train_sim.log per run
  - _self_

seed: 0
resume: null
overwrite: false
