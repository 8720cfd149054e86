"""Simulate the biped (or any robot) under PD and PD+RNN control (Hydra app).

    python train_sim.py                                # the paper's case 2, PD against PD+RNN
    python train_sim.py experiment=beta_sweep           # Fig. 11: all betas in one batch
    python train_sim.py -m rnn.beta=0.2,0.5,0.8         # one job per beta (Hydra multirun)
    python train_sim.py --help                          # experiments, keys with units, launchers

An installed rnnctl has the same app as the ``rnnctl`` command. Settings and their units:
rnnctl/experiments/config.py; groups: configs/. The app itself: rnnctl.experiments.cli.
"""
from rnnctl.experiments.cli import main

if __name__ == "__main__":
    main()
