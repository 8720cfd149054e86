"""Run directories are claimed: runs started together never mix their files (rnnctl.experiments.io)."""
import json
import os
import subprocess
import sys

import pytest
import yaml

from rnnctl.experiments.config import ConfigError
from rnnctl.experiments.io import CLAIM, claim_run_dir
from tests.conftest import ROOT

QUICK = ("sim.steps=30", "sweep.seeds=1", "experiment.plots=false", "sim.progress=false")


def start(cwd, *args):
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, str(ROOT / "train_sim.py"), *args, *QUICK], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def beta_of(run_dir):
    rows = json.loads((run_dir / "metrics.json").read_text())["rollouts"]
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    (beta,) = {r["beta"] for r in rows if r["controller"] == "pd_rnn"}
    return beta, cfg["rnn"]["beta"]


@pytest.mark.slow
def test_two_runs_started_together_get_their_own_directories(tmp_path):
    procs = [start(tmp_path, f"rnn.beta={b}") for b in (0.5, 0.8)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    dirs = sorted(d for d in (tmp_path / "outputs").glob("*/*") if (d / "metrics.json").exists())
    assert len(dirs) == 2, dirs  # one each, never one shared
    assert sorted(beta_of(d) for d in dirs) == [(0.5, 0.5), (0.8, 0.8)]  # each metrics beside its own config
    assert not any((d / CLAIM).exists() for d in dirs)


@pytest.mark.slow
def test_two_runs_into_one_named_directory_one_runs_and_the_other_stops(tmp_path):
    procs = [start(tmp_path, f"rnn.beta={b}", "hydra.run.dir=shared") for b in (0.5, 0.8)]
    outs = [p.communicate(timeout=300) for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], "\n----\n".join(f"exit {p.returncode}:\n{err}" for p, (_, err) in zip(procs, outs))
    loser = outs[[p.returncode for p in procs].index(2)][1]
    assert "being written by another run" in loser or "already holds the results" in loser, loser
    assert len(loser.strip().splitlines()) == 1, loser
    beta, cfg_beta = beta_of(tmp_path / "shared")
    assert beta == cfg_beta  # the winner's files only


def test_a_claim_is_exclusive_and_a_dead_runs_claim_is_taken_over(tmp_path):
    out = tmp_path / "run"
    with claim_run_dir(out):
        assert (out / CLAIM).exists()
        with pytest.raises(ConfigError, match="being written by another run"):
            with claim_run_dir(out):
                pass
    assert not out.exists()  # created by the claim and left empty: removed
    out.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    import socket

    (out / CLAIM).write_text(json.dumps({"pid": int(dead.stdout), "host": socket.gethostname(), "started": "x"}))
    with claim_run_dir(out):
        assert json.loads((out / CLAIM).read_text())["pid"] == os.getpid()
    assert out.exists() and not (out / CLAIM).exists()


def test_a_refused_run_leaves_a_directory_another_run_writes_in_alone(tmp_path, monkeypatch):
    """remove_if_clutter (a refused run tidying its run directory) never touches a directory
    that another run holds, nor fails when that run's files come and go while it looks (its
    temporary files renamed into place): seen as a refused run's exit 1 instead of 2."""
    import time
    from pathlib import Path

    from rnnctl.experiments.cli import remove_if_clutter

    since = time.time()
    held = tmp_path / "held"
    (held / ".hydra").mkdir(parents=True)
    (held / "train_sim.log").write_text("")
    (held / CLAIM).write_text("{}")
    remove_if_clutter(held, since)
    assert (held / ".hydra").is_dir() and (held / CLAIM).exists()

    busy = tmp_path / "busy"
    (busy / ".hydra").mkdir(parents=True)
    (busy / ".metrics.json.abc.tmp").write_text("")

    gone = tmp_path / "gone"  # a log that another process removes between listing and reading
    (gone / ".hydra").mkdir(parents=True)
    (gone / "gone.log").write_text("")
    real_stat = Path.stat

    def stat(self, *a, **kw):  # the other run renames its temporary file away meanwhile
        if self.name.endswith(".tmp") or self.name == "gone.log":
            raise FileNotFoundError(self)
        return real_stat(self, *a, **kw)

    monkeypatch.setattr(Path, "stat", stat)
    remove_if_clutter(busy, since)
    remove_if_clutter(gone, since)
    monkeypatch.undo()
    assert (busy / ".hydra").is_dir() and (gone / ".hydra").is_dir()

    mine = tmp_path / "mine"  # only what Hydra made for the refused run: removed, as before
    (mine / ".hydra").mkdir(parents=True)
    (mine / "train_sim.log").write_text("")
    remove_if_clutter(mine, since)
    assert not mine.exists()
