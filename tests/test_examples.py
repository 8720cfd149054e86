"""The README's example of the compensator on another plant does what the README says."""
import importlib.util
import subprocess
import sys

from tests.conftest import ROOT


def test_pendulum_example_compensates_unknown_friction():
    spec = importlib.util.spec_from_file_location("pendulum", ROOT / "examples" / "pendulum.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    pd, rnn = mod.track(False), mod.track(True)
    assert rnn * 100 < pd, (pd, rnn)
    # Alone in a fresh interpreter it prints the same numbers as inside the test suite.
    p = subprocess.run([sys.executable, str(ROOT / "examples" / "pendulum.py")], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert f"PD {pd:.3e} rad^2, PD+RNN {rnn:.3e} rad^2" in p.stdout, (p.stdout, pd, rnn)
