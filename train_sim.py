"""Simulate the biped under PD and PD+RNN control (Hydra app).

    python train_sim.py                                # the paper's case 2, PD against PD+RNN
    python train_sim.py experiment=beta_sweep           # Fig. 11: all betas in one batch
    python train_sim.py -m rnn.beta=0.2,0.5,0.8         # one job per beta (Hydra multirun)
    python train_sim.py --help                          # experiments, keys with units, launchers

Settings and their units: rnnctl/experiments/config.py; groups: configs/.
"""
import sys
import time

import hydra
from omegaconf import DictConfig

from rnnctl.experiments.config import ConfigError, register_configs, to_app_config

register_configs()


@hydra.main(version_base="1.3", config_path="configs", config_name="config")
def main(cfg: DictConfig) -> float:
    from hydra.core.hydra_config import HydraConfig

    from rnnctl.experiments.app import run
    from rnnctl.experiments.cli import fail, remove_if_clutter
    from rnnctl.sim.threads import concurrent_jobs_of

    started = time.time()
    hc = HydraConfig.get()
    # Under multirun, each job's table is headed by its number and overrides.
    job = f"#{hc.job.num}: {' '.join(hc.overrides.task) or '(defaults)'}" if hc.mode.name == "MULTIRUN" else None
    try:
        app_cfg = to_app_config(cfg)
        summary = run(app_cfg, hc.runtime.output_dir, job=job, concurrent_jobs=concurrent_jobs_of(hc))
    except ConfigError as err:  # found only once built (a trajectory file, a checkpoint, ...)
        remove_if_clutter(hc.runtime.output_dir, started)
        fail(str(err))
    return summary["objective"]  # median MSE of the PD+RNN rollouts (diverged: inf), for sweepers


if __name__ == "__main__":
    from rnnctl.experiments.cli import fail, precheck

    problem = precheck(sys.argv[1:])  # before Hydra makes a run directory
    if problem:
        fail(problem)
    main()
