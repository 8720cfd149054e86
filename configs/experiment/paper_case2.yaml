# @package _global_
# The paper's case 2 (the default): PD against PD+RNN under friction, the mass fault and F.
defaults:
  - override /faults: paper_case2

experiment:
  name: paper_case2
  controllers: [pd, pd_rnn]
  plots: true
sweep:
  seeds: 32  # weight seeds per PD+RNN setting (PD without noise runs once)
