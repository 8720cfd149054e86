# Runs under outputs/<date>/<time>/, sweeps under outputs/multirun/<date>/<time>/<job>; the time has
# microseconds (%f), so that runs started in the same second never share a directory (a run also
# claims its directory: rnnctl.experiments.io.claim_run_dir).
run:
  dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
sweep:
  dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  subdir: ${hydra.job.num}
job:
  chdir: false
  name: rnnctl  # the same for python train_sim.py and the rnnctl command
