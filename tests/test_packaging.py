"""A package that installs like one: a real wheel in a fresh venv has its configs, its robots and
the ``rnnctl`` command, which runs the same app as ``python train_sim.py``."""
import json
import os
import subprocess
import sys
import sysconfig
import zipfile

import pytest

from tests.conftest import ROOT


@pytest.mark.slow
def test_a_wheel_in_a_fresh_venv_runs_the_app_and_composes_without_the_checkout(tmp_path):
    dist, venv, work = tmp_path / "dist", tmp_path / "venv", tmp_path / "elsewhere"
    work.mkdir()
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                        str(dist), str(ROOT)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    (wheel,) = dist.glob("rnnctl-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for must in ("rnnctl/configs/config.yaml", "rnnctl/configs/robot/panda.yaml", "rnnctl/configs/hydra/help/rnnctl.yaml",
                 "rnnctl/robots/data/panda.xml", "rnnctl/experiments/cli.py"):
        assert must in names, must
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py, exe = venv / "bin" / "python", venv / "bin" / "rnnctl"
    p = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    # The dependencies (torch, hydra, ...) from this interpreter's site-packages, as a path only:
    # its .pth files, the editable install of this checkout among them, are not read.
    env = dict(os.environ, PYTHONPATH=sysconfig.get_paths()["purelib"], MPLBACKEND="Agg")
    out = work / "run"
    p = subprocess.run([str(exe), "sim.steps=20", "sweep.seeds=2", "experiment.plots=false", f"hydra.run.dir={out}"],
                       cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert len(json.loads((out / "metrics.json").read_text())["rollouts"]) == 3
    code = ("import rnnctl; cfg = rnnctl.compose('robot=panda', 'sim.steps=5'); "
            "print(rnnctl.__file__, cfg.robot.name, rnnctl.make_robot('panda').n)")
    p = subprocess.run([str(py), "-c", code], cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    where, name, n = p.stdout.split()
    assert where.startswith(str(venv)) and name == "panda" and n == "7"
    p = subprocess.run([str(exe), "rnn.betta=1"], cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "did you mean rnn.beta?" in p.stderr
