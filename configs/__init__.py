"""The configs of train_sim.py, shipped inside the installed package as ``rnnctl.configs`` (see
pyproject.toml): ``rnnctl.compose()`` and the ``rnnctl`` command find them there."""
