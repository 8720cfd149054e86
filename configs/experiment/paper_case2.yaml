# @package _global_
# The paper's case 2 (the default): PD against PD+RNN under friction, the mass fault and F.
defaults:
  - override /faults: paper_case2

experiment:
  name: paper_case2
  controllers: [pd, pd_rnn]
  plots: true
