import os
from pathlib import Path

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True, scope="module")
def _float64_default():
    """Tensors made without a dtype are float64 in the tests (physics and derivative checks),
    restored afterwards so that no test module changes another's default."""
    import torch

    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


@pytest.fixture
def compose_cfg():
    """compose(overrides) -> the validated AppConfig, through Hydra's compose API."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from rnnctl.experiments.config import register_configs, to_app_config

    register_configs()

    def _compose(*overrides):
        GlobalHydra.instance().clear()
        with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
            return to_app_config(compose("config", overrides=list(overrides)))

    yield _compose
    GlobalHydra.instance().clear()
