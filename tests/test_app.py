"""The Hydra app: composition, sweeps, outputs, the command line and launchers."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from rnnctl.app import expand_sweep, run
from rnnctl.config import ConfigError
from tests.conftest import ROOT

# Tiny budget: 740 steps = 3.7 s covers both case 2 onsets (1.7 s, 3.6 s); no figures.
TINY = ("sim.steps=740", "experiment.plots=false", "sim.progress=false")


@pytest.mark.parametrize("experiment, n_rows", [("paper_case1", 2), ("paper_case2", 2), ("beta_sweep", 7)])
def test_every_experiment_composes_and_runs(compose_cfg, tmp_path, experiment, n_rows):
    cfg = compose_cfg(f"experiment={experiment}", *TINY)
    summary = run(cfg, tmp_path)
    data = json.loads((tmp_path / "metrics.json").read_text())
    rows = data["rollouts"]
    assert len(rows) == n_rows
    keys = {"label", "controller", "beta", "seed", "faults", "diverged", "diverged_step", "mse", "mse_per_joint",
            "mse_first20", "segments", "recovery_time", "guard_count"}
    for r in rows:
        assert keys <= set(r)
        assert r["controller"] in ("pd", "pd_rnn")
        for s in r["segments"]:
            assert {"t0", "t1", "mse", "mse_per_joint"} <= set(s)
    prov = json.loads((tmp_path / "provenance.json").read_text())
    assert prov["torch"] and prov["rnnctl"] and "git_rev" in prov
    assert (tmp_path / "config.yaml").is_file() and (tmp_path / "timing.json").is_file()
    assert np.isfinite(summary["objective"]) or experiment == "beta_sweep"
    with np.load(tmp_path / "rollout.npz") as z:
        assert z["theta"].shape == (740, n_rows, 6) and z["labels"].shape == (n_rows,)


def test_vectorized_sweep_axes_expand_into_the_batch(compose_cfg, tmp_path):
    cfg = compose_cfg("sweep.beta=[0.3,0.6]", "sweep.seeds=2", "sweep.fault=1", "sweep.onset=[1.0,2.0]",
                      "sweep.magnitude=[1.2,1.6]", *TINY, "sim.record=[e]")
    specs = expand_sweep(cfg)
    assert len(specs) == 2 * 2 * 2 + 2 * 2 * 2 * 2  # pd: onset x magnitude x seeds; pd_rnn: x beta
    run(cfg, tmp_path)
    rows = json.loads((tmp_path / "metrics.json").read_text())["rollouts"]
    assert len(rows) == len(specs) and len({r["label"] for r in rows}) == len(rows)
    target = [r for r in rows if r["controller"] == "pd_rnn" and r["beta"] == 0.6 and r["seed"] == 1
              and r["faults"][1]["onset"] == 2.0 and r["faults"][1]["factor"] == 1.6]
    assert len(target) == 1
    assert target[0]["segments"][1]["t0"] == 2.0
    # The same combination alone gives the same result: the batch does not mix rollouts.
    alone = compose_cfg("rnn.beta=0.6", "seed=1", "faults.items.1.onset=2.0", "faults.items.1.factor=1.6",
                        "experiment.controllers=[pd_rnn]", *TINY, "sim.record=[e]")
    run(alone, tmp_path / "alone")
    one = json.loads((tmp_path / "alone" / "metrics.json").read_text())["rollouts"][0]
    assert one["mse"] == pytest.approx(target[0]["mse"], rel=1e-9)


@pytest.mark.parametrize(
    "overrides, match",
    [
        (["rnn.beta=1.5"], "rnn.beta"),
        (["sim.steps=0"], "sim.steps"),
        (["sim.dt=-0.1"], "sim.dt"),
        (["controller.kp=3.0", "controller.kd=1.0"], "Jury"),
        (["rnn.law=adam"], "rnn.law"),
        (["sim.dtype=float16"], "sim.dtype"),
        (["sim.device=cuda:0"] if not __import__("torch").cuda.is_available() else ["sim.device=nope"], "sim.device"),
        (["+faults.items=[{type:gremlin}]"], "gremlin"),
        (["faults.items.1.links=[9]"], "1..6"),
        (["sweep.seeds=0"], "sweep.seeds"),
        (["experiment.controllers=[pid]"], "experiment.controllers"),
    ],
)
def test_bad_values_fail_validation_naming_the_field(compose_cfg, overrides, match):
    with pytest.raises(ConfigError, match=match):
        compose_cfg(*overrides)


def test_onset_after_the_run_is_rejected_before_work(compose_cfg, tmp_path):
    cfg = compose_cfg("sim.steps=100", "experiment.plots=false")
    with pytest.raises(ConfigError, match="after the run ends"):
        run(cfg, tmp_path / "x")
    assert not (tmp_path / "x").exists()


def _cli(*args, timeout=300):
    env = dict(os.environ, MPLBACKEND="Agg", HYDRA_FULL_ERROR="0")
    return subprocess.run([sys.executable, "train_sim.py", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=env)


@pytest.mark.slow
@pytest.mark.parametrize(
    "args, match",
    [
        (["rnn.beta=1.5"], "rnn.beta must lie in (0, 1]"),
        (["sim.steps=abc"], "sim.steps"),
        (["sim.stepz=5"], "stepz"),
        (["experiment=nope"], "experiment"),
        (["controller.kp=3.0", "controller.kd=1.0"], "Jury"),
    ],
)
def test_bad_overrides_exit_nonzero_without_traceback(tmp_path, args, match):
    p = _cli(*args, f"hydra.run.dir={tmp_path}")
    assert p.returncode != 0
    assert match in p.stderr, p.stderr
    assert "Traceback" not in p.stderr + p.stdout
    assert not (tmp_path / "metrics.json").exists()


def _is_image(path):
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    return img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100 and float(img.std()) > 0.01


@pytest.mark.slow
def test_default_run_writes_metrics_signals_and_figures(tmp_path):
    p = _cli(f"hydra.run.dir={tmp_path}")
    assert p.returncode == 0, p.stderr
    for f in ("metrics.json", "rollout.npz", "fig6_8_tracking.png", "fig7_9_squared_error.png",
              "fig10_compensation.png", "fig11_beta.png", "posture_filmstrip.png"):
        assert (tmp_path / f).is_file(), f
    for f in tmp_path.glob("*.png"):
        assert _is_image(f), f
    assert "pd_rnn" in p.stdout and "mse" in p.stdout  # the summary table
    rows = json.loads((tmp_path / "metrics.json").read_text())["rollouts"]
    assert [r["controller"] for r in rows] == ["pd", "pd_rnn"]
    assert (tmp_path / ".hydra" / "config.yaml").is_file()


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_multirun_gives_one_result_per_job(tmp_path, launcher):
    p = _cli("-m", f"hydra/launcher={launcher}", "rnn.beta=0.3,0.6", *TINY, f"hydra.sweep.dir={tmp_path}",
             timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    for job in ("0", "1"):
        rows = json.loads((tmp_path / job / "metrics.json").read_text())["rollouts"]
        assert len(rows) == 2
    betas = sorted(json.loads((tmp_path / j / "metrics.json").read_text())["rollouts"][1]["beta"] for j in "01")
    assert betas == [0.3, 0.6]
    rep = subprocess.run([sys.executable, "-m", "rnnctl.report", str(tmp_path)], capture_output=True, text=True,
                         cwd=ROOT, env=dict(os.environ, MPLBACKEND="Agg"))
    assert rep.returncode == 0, rep.stderr
    lines = (tmp_path / "report.csv").read_text().strip().splitlines()
    assert len(lines) == 1 + 4
    assert _is_image(tmp_path / "report.png")


def test_robot_mass_scale_is_a_model_error_the_controller_does_not_know(compose_cfg, tmp_path):
    base = ("faults=none", "sim.steps=300", "experiment.plots=false", "experiment.controllers=[pd]",
            "sim.record=[e]")
    run(compose_cfg(*base), tmp_path / "exact")
    run(compose_cfg(*base, "robot.mass_scale=[1,1.5,1,1.5,1,1]"), tmp_path / "heavy")
    exact = json.loads((tmp_path / "exact" / "metrics.json").read_text())["rollouts"][0]["mse"]
    heavy = json.loads((tmp_path / "heavy" / "metrics.json").read_text())["rollouts"][0]["mse"]
    assert exact < 1e-12 < heavy  # computed torque on an exact model tracks the gait exactly


@pytest.mark.slow
def test_shipped_slurm_launcher_config_composes():
    p = _cli("hydra/launcher=slurm", "--cfg", "hydra")
    assert p.returncode == 0, p.stderr
    assert "SlurmLauncher" in p.stdout and "timeout_min: 30" in p.stdout
