# python train_sim.py --help
app_name: train_sim.py
header: |
  train_sim.py: the biped of "Robust Recurrent Neural Network Control of Biped Robot" (or any
  robot: robot=panda, robot=mjcf robot.path=arm.xml) under computed-torque PD, with and without
  the RNN compensator, many rollouts in one batch.
footer: |
  Outputs go to outputs/<date>/<time>/ (multirun: outputs/multirun/<date>/<time>/<job>/):
  metrics.json (per rollout and per group of seeds), rollout.npz, figures, config.yaml,
  provenance.json, timing.json. A mistyped key or value stops with one line and exit 2.
  Units and ranges of every key: rnnctl/experiments/config.py. Hydra's own options: --hydra-help.
template: |
  ${hydra.help.header}
  Usage: python train_sim.py [key=value ...]      one job (an installed rnnctl: rnnctl [key=value ...])
         python train_sim.py -m key=a,b ...       one job per value (Hydra multirun)

  == Experiments (experiment=...) ==
    paper_case2   (default) friction, links 2 and 4 1.5x heavier from 1.7 s, the fault F of
                  Eq. 36 from 3.6 s; PD once, PD+RNN over 32 weight seeds
    paper_case1   friction only (Eq. 35)
    beta_sweep    Fig. 11: beta = 0.2 ... 1.0, 32 seeds each, in one batch
    arm_case2     the Franka Panda under the case-2 faults carried over (faults/arm_case2)
    arm_sim2sim   the same, with MuJoCo as the true robot (its damping unknown to the controller)

  == Robots (robot=...; MJCF robots need pip install -e ".[mujoco]") ==
    biped (default; the paper's, closed form)   two_link   panda   iiwa14
    biped_mjcf (the biped through the generic rigid-body algorithm)
    mjcf robot.path=my_arm.xml (any MJCF or URDF of hinge and slide joints)
    menagerie robot.name=universal_robots_ur5e (needs mujoco-menagerie and the network)
    per robot: robot.home, robot.gait_amplitude, robot.omega_n, robot.mass_scale, robot.damping
    controller.model_path=nominal.xml: the controller's own model of the robot (a model error)

  == The true robot (plant=...) ==
    torch (default) Eq. 11 on the robot's model | mujoco: the robot's MJCF file in MuJoCo
    plant.integrator=implicitfast (euler | implicit | rk4), plant.exact=false (true: Eq. 11
    exactly), plant.joint_limits=true, plant.torque_limits=true, plant.threads=1

  == Main keys (key=default) ==
    rnn.beta=0.8             scaling factor of Eq. 22, in (0, 1]
    rnn.law=conic            conic (Eq. 23) | nlms (no bracket) | fixed (rate rnn.lr)
    rnn=nlms                 the nlms group
    rnn.rate_scale=2         the constant c of Eq. 23, in (0, 2]; 1: the proof's reading
    rnn.bracket_max=null     cap on Eq. 23's bracket (>= 1; 1: rnnctl's robust setting)
    rnn.hidden=50            hidden units; rnn.init=zero_output | paper
    controller.omega_n=20    closed-loop natural frequency, rad/s (robot.omega_n; controller.zeta=1),
                             or controller.kp=... controller.kd=... (discrete gains)
    sim.steps=1000           steps of sim.dt=0.005 s (Ts); a short run: sim.steps=100
    sim.dtype=float64        float64 | float32; sim.device=cpu | cuda
    sim.failure_tol=0.3      rad: a rollout whose max |e| passes it has failed
    sim.threads=auto         torch intra-op threads: auto (1 below 256 rollouts) | 0 (all cores) | n
    sim.compile=auto         torch.compile the step: auto (where it pays) | true | false | scan
    sim.checkpoint_every=0   steps between checkpoints; resume=<checkpoint .pt>
    faults=paper_case2       fault sets: paper_case1 | paper_case2 | actuator | none | arm_case2 |
                             two_link_case2; joints and links by number (-1: last) or name
    faults.items.1.onset=1.7 s; each item: {type: friction|mass|nonlinear|actuator|bias|sensor, ...}
    trajectory=gait          gait | hold | file (trajectory.path=my.csv: time s + one angle rad per joint)
    seed=0                   base seed of the weights and the measurement noise

  == Sweep axes, expanded into the batch of one job ==
    sweep.beta=[0.2,0.5,0.8]   sweep.seeds=32   sweep.fault=1 (which faults.items entry)
    sweep.onset=[1.0,1.7]      sweep.magnitude=[1.25,1.5] (the fault's main parameter)

  == Launchers (with -m; pip install -e ".[sweep]") ==
    hydra/launcher=basic (one job after another) | joblib | submitit_local | slurm
    then: python -m rnnctl.report outputs/multirun/<date>/<time>

  == Config groups ==
  $APP_CONFIG_GROUPS

  ${hydra.help.footer}
