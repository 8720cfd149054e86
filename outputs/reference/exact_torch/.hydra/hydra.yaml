hydra:
  run:
    dir: outputs/reference/exact_torch
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
    subdir: ${hydra.job.num}
  launcher:
    _target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params: null
  help:
    app_name: train_sim.py
    header: 'train_sim.py: the biped of "Robust Recurrent Neural Network Control of
      Biped Robot" (or any

      robot: robot=panda, robot=mjcf robot.path=arm.xml) under computed-torque PD,
      with and without

      the RNN compensator, many rollouts in one batch.

      '
    footer: 'Outputs go to outputs/<date>/<time>/ (multirun: outputs/multirun/<date>/<time>/<job>/):

      metrics.json (per rollout and per group of seeds), rollout.npz, figures, config.yaml,

      provenance.json, timing.json. A mistyped key or value stops with one line and
      exit 2.

      Units and ranges of every key: rnnctl/experiments/config.py. Hydra''s own options:
      --hydra-help.

      '
    template: "${hydra.help.header}\nUsage: python train_sim.py [key=value ...]  \
      \    one job (an installed rnnctl: rnnctl [key=value ...])\n       python train_sim.py\
      \ -m key=a,b ...       one job per value (Hydra multirun)\n\n== Experiments\
      \ (experiment=...) ==\n  paper_case2   (default) friction, links 2 and 4 1.5x\
      \ heavier from 1.7 s, the fault F of\n                Eq. 36 from 3.6 s; PD\
      \ once, PD+RNN over 32 weight seeds\n  paper_case1   friction only (Eq. 35)\n\
      \  beta_sweep    Fig. 11: beta = 0.2 ... 1.0, 32 seeds each, in one batch\n\
      \  arm_case2     the Franka Panda under the case-2 faults carried over (faults/arm_case2)\n\
      \  arm_sim2sim   the same, with MuJoCo as the true robot (its damping unknown\
      \ to the controller)\n\n== Robots (robot=...; MJCF robots need pip install -e\
      \ \".[mujoco]\") ==\n  biped (default; the paper's, closed form)   two_link\
      \   panda   iiwa14\n  biped_mjcf (the biped through the generic rigid-body algorithm)\n\
      \  mjcf robot.path=my_arm.xml (any MJCF or URDF of hinge and slide joints)\n\
      \  menagerie robot.name=universal_robots_ur5e (needs mujoco-menagerie and the\
      \ network)\n  per robot: robot.home, robot.gait_amplitude, robot.omega_n, robot.mass_scale,\
      \ robot.damping\n  controller.model_path=nominal.xml: the controller's own model\
      \ of the robot (a model error)\n\n== The true robot (plant=...) ==\n  torch\
      \ (default) Eq. 11 on the robot's model | mujoco: the robot's MJCF file in MuJoCo\n\
      \  plant.integrator=implicitfast (euler | implicit | rk4), plant.exact=false\
      \ (true: Eq. 11\n  exactly), plant.joint_limits=true, plant.torque_limits=true,\
      \ plant.threads=1\n\n== Main keys (key=default) ==\n  rnn.beta=0.8         \
      \    scaling factor of Eq. 22, in (0, 1]\n  rnn.law=conic            conic (Eq.\
      \ 23) | nlms (no bracket) | fixed (rate rnn.lr)\n  rnn=nlms                \
      \ the nlms group\n  rnn.rate_scale=2         the constant c of Eq. 23, in (0,\
      \ 2]; 1: the proof's reading\n  rnn.bracket_max=null     cap on Eq. 23's bracket\
      \ (>= 1; 1: rnnctl's robust setting)\n  rnn.hidden=50            hidden units;\
      \ rnn.init=zero_output | paper\n  controller.omega_n=20    closed-loop natural\
      \ frequency, rad/s (robot.omega_n; controller.zeta=1),\n                   \
      \        or controller.kp=... controller.kd=... (discrete gains)\n  sim.steps=1000\
      \           steps of sim.dt=0.005 s (Ts); a short run: sim.steps=100\n  sim.dtype=float64\
      \        float64 | float32; sim.device=cpu | cuda\n  sim.failure_tol=0.3   \
      \   rad: a rollout whose max |e| passes it has failed\n  sim.threads=auto  \
      \       torch intra-op threads: auto (1 below 256 rollouts) | 0 (all cores)\
      \ | n\n  sim.compile=auto         torch.compile the step: auto (where it pays)\
      \ | true | false | scan\n  sim.checkpoint_every=0   steps between checkpoints;\
      \ resume=<checkpoint .pt>\n  faults=paper_case2       fault sets: paper_case1\
      \ | paper_case2 | actuator | none | arm_case2 |\n                          \
      \ two_link_case2; joints and links by number (-1: last) or name\n  faults.items.1.onset=1.7\
      \ s; each item: {type: friction|mass|nonlinear|actuator|bias|sensor, ...}\n\
      \  trajectory=gait          gait | hold | file (trajectory.path=my.csv: time\
      \ s + one angle rad per joint)\n  seed=0                   base seed of the\
      \ weights and the measurement noise\n\n== Sweep axes, expanded into the batch\
      \ of one job ==\n  sweep.beta=[0.2,0.5,0.8]   sweep.seeds=32   sweep.fault=1\
      \ (which faults.items entry)\n  sweep.onset=[1.0,1.7]      sweep.magnitude=[1.25,1.5]\
      \ (the fault's main parameter)\n\n== Launchers (with -m; pip install -e \".[sweep]\"\
      ) ==\n  hydra/launcher=basic (one job after another) | joblib | submitit_local\
      \ | slurm\n  then: python -m rnnctl.report outputs/multirun/<date>/<time>\n\n\
      == Config groups ==\n$APP_CONFIG_GROUPS\n\n${hydra.help.footer}\n"
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '%(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    disable_existing_loggers: false
  env: {}
  mode: RUN
  searchpath: []
  callbacks: {}
  output_subdir: .hydra
  overrides:
    hydra:
    - hydra.run.dir=outputs/reference/exact_torch
    - hydra.mode=RUN
    task:
    - experiment=arm_case2
    - robot.damping=true
    - sweep.seeds=4
    - sim.record_dtype=float64
    - experiment.plots=false
    - sim.progress=false
    - overwrite=true
  job:
    name: rnnctl
    chdir: false
    override_dirname: experiment.plots=false,experiment=arm_case2,overwrite=true,robot.damping=true,sim.progress=false,sim.record_dtype=float64,sweep.seeds=4
    id: ???
    num: ???
    config_name: config
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys: []
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/main
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: rnnctl.configs
      schema: pkg
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: /work/main/outputs/reference/exact_torch
    choices:
      experiment: arm_case2
      hydra: default
      sim: default
      sweep: none
      faults: arm_case2
      trajectory: gait
      rnn: conic
      controller: pd
      plant: torch
      robot: panda
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: stdout
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: rnnctl
      hydra/sweeper: basic
      hydra/launcher: basic
      hydra/output: default
  verbose: false
