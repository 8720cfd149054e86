"""The Hydra app: composition, sweeps, outputs, the command line and launchers."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from rnnctl.experiments.app import run
from rnnctl.experiments.batch import expand_sweep
from rnnctl.experiments.config import ConfigError
from tests.conftest import ROOT

# Tiny budget: 740 steps = 3.7 s covers both case 2 onsets (1.7 s, 3.6 s); no figures.
TINY = ("sim.steps=740", "experiment.plots=false", "sim.progress=false")


@pytest.mark.parametrize("experiment, n_beta", [("paper_case1", 1), ("paper_case2", 1), ("beta_sweep", 7)])
def test_experiments_run_32_seeds_per_setting_and_pd_once(compose_cfg, experiment, n_beta):
    specs = expand_sweep(compose_cfg(f"experiment={experiment}"))
    rnn = [s for s in specs if s.controller == "pd_rnn"]
    assert len(rnn) == 32 * n_beta and len({(s.beta, s.seed) for s in rnn}) == len(rnn)
    assert [s.seed for s in specs if s.controller == "pd"] == [0]
    # Measurement noise makes PD depend on its seed: then it runs once per seed too.
    noisy = expand_sweep(compose_cfg(f"experiment={experiment}", "faults.items=[{type:friction},{type:sensor,noise_std:0.001}]"))
    assert len([s for s in noisy if s.controller == "pd"]) == 32


@pytest.mark.parametrize("experiment, n_rows", [("paper_case1", 3), ("paper_case2", 3), ("beta_sweep", 15)])
def test_every_experiment_composes_and_runs(compose_cfg, tmp_path, experiment, n_rows):
    cfg = compose_cfg(f"experiment={experiment}", *TINY, "sweep.seeds=2")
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
    timing = json.loads((tmp_path / "timing.json").read_text())  # (eager: nothing scanned, so nothing replayed)
    assert timing["compiled"] is False and timing["scan_replayed"] is False and timing["scan_replay_refused"] is None
    assert np.isfinite(summary["objective"]) or experiment == "beta_sweep"
    mses = [np.inf if r["mse"] is None else r["mse"] for r in rows if r["controller"] == "pd_rnn"]
    assert summary["objective"] == np.median(mses)  # for sweepers: robust to a few diverged seeds
    with np.load(tmp_path / "rollout.npz") as z:
        assert z["theta"].shape == (740, n_rows, 6) and z["labels"].shape == (n_rows,)


def test_vectorized_sweep_axes_expand_into_the_batch(compose_cfg, tmp_path):
    cfg = compose_cfg("sweep.beta=[0.3,0.6]", "sweep.seeds=2", "sweep.fault=1", "sweep.onset=[1.0,2.0]",
                      "sweep.magnitude=[1.2,1.6]", *TINY, "sim.record=[e]")
    specs = expand_sweep(cfg)
    # pd: onset x magnitude (no noise fault: its result cannot depend on the seed, so one run);
    # pd_rnn: onset x magnitude x seeds x beta.
    assert len(specs) == 2 * 2 + 2 * 2 * 2 * 2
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


def test_a_short_run_warns_of_faults_past_its_end_and_says_which_acted(compose_cfg, tmp_path, capsys):
    cfg = compose_cfg("sim.steps=400", "experiment.plots=false", "sweep.seeds=1")  # 2 s: mass acts, F does not
    run(cfg, tmp_path / "x")
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nonlinear@3.6s" in err[0] and "mass" not in err[0] and "sim.steps" in err[0], err
    rows = json.loads((tmp_path / "x" / "metrics.json").read_text())["rollouts"]
    assert all(r["faults_acted"] == ["friction", "mass"] for r in rows)
    # The class default onset counts where a spec gives none (MassFault: 1.7 s).
    cfg = compose_cfg("sim.steps=300", "experiment.plots=false", "sweep.seeds=1",
                      "faults.items=[{type:friction},{type:mass}]")
    run(cfg, tmp_path / "y")
    err = capsys.readouterr().err
    assert "mass@1.7s" in err
    rows = json.loads((tmp_path / "y" / "metrics.json").read_text())["rollouts"]
    assert all(r["faults_acted"] == ["friction"] for r in rows)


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
              "fig10_compensation.png", "fig_torques.png", "posture_filmstrip.png"):
        assert (tmp_path / f).is_file(), f
    assert not (tmp_path / "fig11_beta.png").exists()  # one beta: Fig. 11 would be one dot
    for f in tmp_path.glob("*.png"):
        assert _is_image(f), f
    assert "pd_rnn" in p.stdout and "median [p10, p90]" in p.stdout and "/32" in p.stdout  # the group table
    rows = json.loads((tmp_path / "metrics.json").read_text())["rollouts"]
    assert [r["controller"] for r in rows] == ["pd"] + ["pd_rnn"] * 32
    groups = json.loads((tmp_path / "metrics.json").read_text())["summary"]["groups"]
    assert [(g["controller"], g["n"]) for g in groups] == [("pd", 1), ("pd_rnn", 32)]
    assert (tmp_path / ".hydra" / "config.yaml").is_file()


def test_fig11_is_written_for_several_betas_with_the_spread(compose_cfg, tmp_path):
    cfg = compose_cfg("experiment=beta_sweep", "sweep.beta=[0.3,0.5]", "sweep.seeds=3", "sim.steps=60",
                      "sim.progress=false")
    run(cfg, tmp_path)
    assert _is_image(tmp_path / "fig11_beta.png")


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_multirun_gives_one_result_per_job(tmp_path, launcher):
    p = _cli("-m", f"hydra/launcher={launcher}", "rnn.beta=0.3,0.6", *TINY, "sweep.seeds=2",
             f"hydra.sweep.dir={tmp_path}", timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    for job in ("0", "1"):
        rows = json.loads((tmp_path / job / "metrics.json").read_text())["rollouts"]
        assert len(rows) == 3  # PD once, PD+RNN for 2 seeds
    betas = sorted(json.loads((tmp_path / j / "metrics.json").read_text())["rollouts"][1]["beta"] for j in "01")
    assert betas == [0.3, 0.6]
    rep = subprocess.run([sys.executable, "-m", "rnnctl.report", str(tmp_path)], capture_output=True, text=True,
                         cwd=ROOT, env=dict(os.environ, MPLBACKEND="Agg"))
    assert rep.returncode == 0, rep.stderr
    lines = (tmp_path / "report.csv").read_text().strip().splitlines()
    assert len(lines) == 1 + 6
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


def test_report_csv_holds_every_rollout_and_the_group_spread(compose_cfg, tmp_path):
    import csv

    from rnnctl.experiments import report

    for job, beta in (("0", 0.3), ("1", 0.6)):
        run(compose_cfg(f"rnn.beta={beta}", "sim.steps=60", "sweep.seeds=3", "experiment.plots=false",
                        "sim.progress=false"), tmp_path / job)
        (tmp_path / job / ".hydra").mkdir(exist_ok=True)
        (tmp_path / job / ".hydra" / "overrides.yaml").write_text(f"- rnn.beta={beta}\n")
    assert report.main([str(tmp_path)]) == 0
    with open(tmp_path / "report.csv") as f:
        rows = list(csv.DictReader(f))
    want = [(j, r) for j in "01" for r in json.loads((tmp_path / j / "metrics.json").read_text())["rollouts"]]
    assert len(rows) == len(want) == 8
    for got, (j, r) in zip(rows, want):
        assert got["job"] == j and got["overrides"] == f"rnn.beta={0.3 if j == '0' else 0.6}"
        assert got["label"] == r["label"] and float(got["mse"]) == r["mse"] and got["failed"] == str(r["failed"])
        assert json.loads(got["faults"]) == r["faults"]
    with open(tmp_path / "report_groups.csv") as f:
        groups = list(csv.DictReader(f))
    # PD is the same in both jobs (one group of 2); PD+RNN one group per beta.
    assert [(g["controller"], g["beta"], g["n"]) for g in groups] == [("pd", "", "2"), ("pd_rnn", "0.3", "3"),
                                                                      ("pd_rnn", "0.6", "3")]
    job0 = json.loads((tmp_path / "0" / "metrics.json").read_text())["summary"]["groups"][1]
    assert float(groups[1]["mse_median"]) == job0["mse_median"] and float(groups[1]["mse_p90"]) == job0["mse_p90"]
    assert _is_image(tmp_path / "report.png")


def test_the_recorded_signals_default_is_one_list(compose_cfg):
    from rnnctl.sim.rollout import DEFAULT_RECORD

    assert tuple(compose_cfg().sim.record) == DEFAULT_RECORD


REFERENCE_METRICS = ROOT / "outputs" / "reference" / "paper_case2" / "metrics.json"


@pytest.mark.slow
def test_a_fresh_default_run_reproduces_the_stored_reference_metrics(compose_cfg, tmp_path):
    """outputs/reference/paper_case2/metrics.json is what `python train_sim.py` writes, byte for
    byte: a change of any number needs a deliberate regeneration (scripts/make_reference.sh).
    On another CPU too, as far as the next test can tell (README, "Reproducibility")."""
    assert os.environ.get("MKL_CBWR"), "importing rnnctl sets MKL's reproducible mode unless the caller chose one"
    run(compose_cfg("experiment.plots=false", "sim.progress=false"), tmp_path)
    assert (tmp_path / "metrics.json").read_bytes() == REFERENCE_METRICS.read_bytes()


def default_run_on_other_code_paths(out: str) -> None:
    """The default run with MKL on its SSE4.2 branch (its oldest x86-64 code) and ATen's vector
    kernels at AVX2 width: the code another CPU would take. metrics.json's text (or the
    failure) to ``out``."""
    import tempfile
    from pathlib import Path

    import torch

    env = {**os.environ, "MKL_CBWR": "SSE4_2", "ATEN_CPU_CAPABILITY": "avx2"}
    with tempfile.TemporaryDirectory() as d:
        p = subprocess.run([sys.executable, "train_sim.py", f"hydra.run.dir={d}", "experiment.plots=false",
                            "sim.progress=false"], cwd=ROOT, env=env, capture_output=True, text=True)
        metrics = (Path(d) / "metrics.json").read_text() if p.returncode == 0 else ""
    torch.save({"rc": p.returncode, "output": (p.stdout + p.stderr)[-3000:], "metrics": metrics}, out)


def _vector_width_settable() -> bool:
    import platform

    import torch

    return platform.machine() in ("x86_64", "AMD64") and torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512")


@pytest.mark.slow
@pytest.mark.skipif(not _vector_width_settable(), reason="needs an x86-64 CPU with AVX2 (ATen's vector width is set)")
@pytest.mark.background("tests.test_app:default_run_on_other_code_paths")
def test_the_default_run_does_not_depend_on_mkls_branch_or_atens_vector_width(background_result):
    """The stored reference run's bytes come out again when MKL runs its SSE4.2 code and ATen its
    AVX2 kernels (on an AVX-512 machine: both differ from what it takes by itself). Without MKL's
    reproducible mode, MKL's own choice gave other bytes, and other per-rollout outcomes."""
    assert background_result["rc"] == 0, background_result["output"]
    assert background_result["metrics"] == REFERENCE_METRICS.read_text()


def test_a_sweep_over_onsets_names_segments_by_index_and_each_figure_its_fault_setting(compose_cfg, tmp_path, capsys):
    from rnnctl.experiments import plots
    from rnnctl.experiments.batch import build

    cfg = compose_cfg("sweep.beta=[0.5,0.8]", "sweep.seeds=2", "sweep.fault=1", "sweep.onset=[0.1,0.2]",
                      "sim.steps=60", "sim.progress=false")
    run(cfg, tmp_path)
    table = capsys.readouterr().out
    assert "segments from (s)" in table and "mse seg 1" in table and "mse 0.1s-" not in table
    assert "0, 0.1" in table and "0, 0.2" in table  # each row's own segment times
    # Fig. 11 draws one curve per fault setting and says so; the others name their setting
    groups = json.loads((tmp_path / "metrics.json").read_text())["summary"]["groups"]
    assert len(plots.beta_curves_by_faults(groups)) == 2
    from types import SimpleNamespace

    batch = build(cfg)
    rows = json.loads((tmp_path / "metrics.json").read_text())["rollouts"]
    shown = plots.shown_rollouts(SimpleNamespace(metrics=rows), batch.specs)
    cap = plots.caption(None, batch.specs, shown)
    assert "(1 of 2 fault settings)" in cap and "mass@0.1s factor=1.5" in cap
    assert _is_image(tmp_path / "fig11_beta.png") and _is_image(tmp_path / "fig_torques.png")


def test_signals_are_recorded_in_float32_by_default_and_the_metrics_do_not_change(compose_cfg, tmp_path):
    base = ("sim.steps=80", "sweep.seeds=2", "experiment.plots=false", "sim.progress=false")
    run(compose_cfg(*base), tmp_path / "f32")
    run(compose_cfg(*base, "sim.record_dtype=float64"), tmp_path / "f64")
    with np.load(tmp_path / "f32" / "rollout.npz") as a, np.load(tmp_path / "f64" / "rollout.npz") as b:
        assert a["theta"].dtype == np.float32 and b["theta"].dtype == np.float64
        assert np.abs(a["theta"] - b["theta"]).max() < 1e-6 * np.abs(b["theta"]).max()
    assert (tmp_path / "f32" / "metrics.json").read_bytes() == (tmp_path / "f64" / "metrics.json").read_bytes()
