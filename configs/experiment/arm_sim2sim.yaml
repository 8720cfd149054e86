# @package _global_
# Sim-to-sim: does the compensator learn a mismatch nobody wrote by hand? The Franka Panda in
# MuJoCo (plant=mujoco: implicitfast, the file's joint damping of 1 N m s/rad, armature, joint
# and torque limits) under the case-2 faults carried over (faults/arm_case2.yaml), while the
# controller's computed torque uses the rigid-body model of the same file without the damping.
# PD against PD+RNN (conic law at beta 0.8 and 0.5; the reference script adds rnn=nlms), 32
# weight seeds each.
defaults:
  - override /robot: panda
  - override /plant: mujoco
  - override /faults: arm_case2

experiment:
  name: arm_sim2sim
  controllers: [pd, pd_rnn]
  plots: true
plant:
  integrator: implicitfast
robot:
  damping: false  # the controller does not know the damping the plant has
sweep:
  beta: [0.8, 0.5]
  seeds: 32  # weight seeds per beta (PD without noise runs once)
