# @package _global_
# The paper's case 1: friction only, PD alone (PD+RNN alongside for comparison).
defaults:
  - override /faults: paper_case1

experiment:
  name: paper_case1
  controllers: [pd, pd_rnn]
  plots: true
sweep:
  seeds: 32  # weight seeds per PD+RNN setting (PD without noise runs once)
