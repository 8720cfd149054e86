"""The experiment app: the only part of rnnctl that imports Hydra, OmegaConf and matplotlib.

    config  the structured configs (schema, ranges, units) of train_sim.py
    batch   build(cfg): a config's batch of rollouts as objects
    app     run(cfg, out_dir): the train_sim.py job and its files
    io      atomic writes, checkpoints, provenance
    cli     the command line's checks before Hydra makes a run directory
    plots   figures of a run; report: the report over a sweep's run directories
"""
