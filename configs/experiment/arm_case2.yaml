# @package _global_
# Does the paper's compensator carry over to a 7-joint arm? The Franka Panda under the case-2
# faults carried over (faults/arm_case2.yaml): PD against PD+RNN (conic law at beta 0.8 and
# 0.5; the reference script adds rnn=nlms), 32 weight seeds each.
defaults:
  - override /robot: panda
  - override /faults: arm_case2

experiment:
  name: arm_case2
  controllers: [pd, pd_rnn]
  plots: true
sweep:
  beta: [0.8, 0.5]
  seeds: 32  # weight seeds per beta (PD without noise runs once)
