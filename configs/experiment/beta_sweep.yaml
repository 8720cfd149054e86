# @package _global_
# The Fig. 11 study: first-20-step MSE against beta, all betas in one batch (case 2 faults).
defaults:
  - override /faults: paper_case2

experiment:
  name: beta_sweep
  controllers: [pd, pd_rnn]
  plots: true
sweep:
  beta: [0.2, 0.35, 0.5, 0.65, 0.8, 0.9, 1.0]
  seeds: 32  # weight seeds per beta (PD without noise runs once)
