"""The README's example of the compensator on another plant does what the README says."""
import importlib.util

from tests.conftest import ROOT


def test_pendulum_example_compensates_unknown_friction():
    spec = importlib.util.spec_from_file_location("pendulum", ROOT / "examples" / "pendulum.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    pd, rnn = mod.track(False), mod.track(True)
    assert rnn * 100 < pd, (pd, rnn)
