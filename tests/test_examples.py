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


def test_own_robot_example_runs_an_mjcf_arm_through_the_library_loop():
    import pytest

    pytest.importorskip("mujoco")
    p = subprocess.run([sys.executable, str(ROOT / "examples" / "own_robot.py")], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    import re

    pd, rnn = (float(x) for x in re.search(r"PD (\S+) rad\^2, PD\+RNN (\S+) rad\^2", p.stdout).groups())
    assert rnn * 100 < pd, p.stdout
