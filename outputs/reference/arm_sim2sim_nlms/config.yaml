robot:
  kind: mjcf
  name: panda
  path: ''
  damping: false
  home:
  - 0.0
  - 0.0
  - 0.0
  - -1.57079
  - 0.0
  - 1.57079
  - -0.7853
  gait_amplitude:
  - 0.4
  - 0.3
  - 0.3
  - 0.4
  - 0.4
  - 0.4
  - 0.4
  gait_period: 2.5
  omega_n: 20.0
  friction_coulomb: 0.5
  friction_viscous: 2.0
  mass_scale: []
plant:
  kind: mujoco
  integrator: implicitfast
  exact: false
  joint_limits: true
  torque_limits: true
  threads: 1
controller:
  kp: null
  kd: null
  model_path: ''
  omega_n: 20.0
  zeta: 1.0
rnn:
  hidden: 50
  lam: 1.0
  beta: 0.8
  law: nlms
  lr: 0.1
  init: zero_output
  input: theta
  truncate: false
  train_w: false
  lr_w: 0.0
  guard_tol: 0.001
  rate_scale: 2.0
  bracket_max: null
trajectory:
  kind: gait
  theta0:
  - 0.0
  - 0.0
  - 0.0
  - -1.57079
  - 0.0
  - 1.57079
  - -0.7853
  amplitude:
  - 0.4
  - 0.3
  - 0.3
  - 0.4
  - 0.4
  - 0.4
  - 0.4
  period: 2.5
  path: ''
faults:
  name: arm_case2
  items:
  - type: friction
    coulomb: 0.5
    viscous: 2.0
  - type: mass
    links:
    - -1
    factor: 2.0
    onset: 1.7
  - type: nonlinear
    joints:
    - 4
    - 6
    magnitude: 1.0
    onset: 3.6
sweep:
  beta:
  - 0.8
  - 0.5
  seeds: 32
  fault: -1
  onset: []
  magnitude: []
sim:
  steps: 1000
  dt: 0.005
  device: cpu
  dtype: float64
  threads: auto
  compile: auto
  scan_chunk: null
  scan_unroll: null
  record:
  - theta
  - theta_d
  - e
  - tau0
  - tauc
  - y_hat
  - r
  - d
  - alpha
  - guard_count
  record_every: 1
  record_dtype: float32
  angle_bound: 100.0
  velocity_bound: 1000.0
  recovery_tol: 0.01
  failure_tol: 0.3
  progress: false
  checkpoint_every: 0
experiment:
  name: arm_sim2sim
  controllers:
  - pd
  - pd_rnn
  plots: false
seed: 0
resume: null
overwrite: true
