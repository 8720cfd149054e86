robot:
  kind: biped
  name: biped
  path: ''
  damping: false
  home:
  - 0.37
  - -1.0
  - 0.75
  - -0.15
  - 0.56
  - 3.85
  gait_amplitude:
  - 0.25
  - 0.3
  - -0.1
  - 0.5
  - 0.4
  - 0.3
  gait_period: 2.5
  omega_n: 20.0
  friction_coulomb: 0.5
  friction_viscous: 2.0
  mass_scale:
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 1.0
plant:
  kind: torch
  integrator: implicitfast
  exact: false
  joint_limits: true
  torque_limits: true
  threads: 1
controller:
  kp: null
  kd: null
  model_path: ''
  omega_n: ${robot.omega_n}
  zeta: 1.0
rnn:
  hidden: 50
  lam: 1.0
  beta: 0.8
  law: conic
  lr: 0.1
  init: zero_output
  input: theta
  truncate: false
  train_w: false
  lr_w: 0.0
  guard_tol: 0.001
  rate_scale: 1.0
  bracket_max: null
trajectory:
  kind: gait
  theta0: ${robot.home}
  amplitude: ${robot.gait_amplitude}
  period: ${robot.gait_period}
  path: ''
faults:
  name: paper_case2
  items:
  - type: friction
    coulomb: 0.5
    viscous: 2.0
  - type: mass
    links:
    - 2
    - 4
    factor: 1.5
    onset: 1.7
  - type: nonlinear
    magnitude: 1.0
    onset: 3.6
sweep:
  beta:
  - 0.2
  - 0.35
  - 0.5
  - 0.65
  - 0.8
  - 0.9
  - 1.0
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
  name: beta_sweep
  controllers:
  - pd
  - pd_rnn
  plots: true
seed: 0
resume: null
overwrite: true
