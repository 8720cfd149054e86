"""The first hour of a new user, through train_sim.py as they would type it: smoke runs, typos,
help, labels, validation, and no clutter from refused runs."""
import json
import os
import subprocess
import sys

import pytest

from tests.conftest import ROOT

pytestmark = pytest.mark.slow


def cli(*args, cwd=ROOT, timeout=300):
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run([sys.executable, str(ROOT / "train_sim.py"), *args], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout, env=env)


def one_line(p) -> str:
    lines = [l for l in (p.stderr + p.stdout).splitlines() if l.strip()]
    assert len(lines) == 1, p.stderr + p.stdout
    return lines[0]


def test_a_short_smoke_run_works_and_names_the_faults_that_did_not_act(tmp_path):
    p = cli("sim.steps=100", f"hydra.run.dir={tmp_path / 'run'}")
    assert p.returncode == 0, p.stderr
    warn = [l for l in p.stderr.splitlines() if l.strip()]
    assert len(warn) == 1 and "mass@1.7s" in warn[0] and "nonlinear@3.6s" in warn[0] and "do not act" in warn[0]
    rows = json.loads((tmp_path / "run" / "metrics.json").read_text())["rollouts"]
    assert {tuple(r["faults_acted"]) for r in rows} == {("friction",)}
    assert "(faults: paper_case2)" in p.stdout


def test_a_compiled_run_says_so_and_matches_the_eager_one(tmp_path):
    from rnnctl.sim.compiled import compiler_problem

    if compiler_problem() is not None:
        pytest.skip("no C++ compiler for inductor here")
    runs = {}
    for mode in ("true", "false"):
        p = cli("sim.steps=40", "experiment.plots=false", "sweep.seeds=2", f"sim.compile={mode}",
                f"hydra.run.dir={tmp_path / mode}")
        assert p.returncode == 0, p.stderr
        assert ("compiled step" if mode == "true" else "eager step") in p.stdout.splitlines()[0]
        timing = json.loads((tmp_path / mode / "timing.json").read_text())
        assert timing["compiled"] is (mode == "true") and (timing["compile_s"] > 0) is (mode == "true")
        # the rate after the compile counts neither the compile's time nor the step it ran
        assert timing["compile_steps"] == (1 if mode == "true" else 0)
        assert timing["rollout_steps_per_s_after_compile"] == pytest.approx(
            3 * (40 - timing["compile_steps"]) / (timing["wall_time_s"] - timing["compile_s"]))
        runs[mode] = json.loads((tmp_path / mode / "metrics.json").read_text())["rollouts"]
    assert len(runs["true"]) == len(runs["false"]) == 3  # PD and two PD+RNN seeds
    for a, b in zip(runs["true"], runs["false"]):
        assert a["mse"] == pytest.approx(b["mse"], rel=1e-9)


MISTAKES = [
    (["rnn.betta=0.5"], ["rnn.betta", "did you mean rnn.beta?"]),
    (["+rnn.betta=0.5"], ["rnn.betta", "did you mean rnn.beta?"]),
    (["sim.stepz=5"], ["sim.stepz", "did you mean sim.steps?"]),
    (["expriment=paper_case1"], ["expriment", "did you mean experiment?"]),
    (["experiment=paper_cse2"], ["experiment=paper_cse2", "did you mean paper_case2?", "beta_sweep"]),
    (["rnn=nlm"], ["rnn=nlm", "did you mean nlms?"]),
    (["sim.steps=abc"], ["sim.steps", "an integer", "'abc'"]),
    (["rnn.beta=abc"], ["rnn.beta", "a number"]),
    (["sim.progress=maybe"], ["sim.progress", "true or false"]),
    (["sim.compile=maybe"], ["sim.compile", "auto, true, false or scan"]),
    (["sim.scan_chunk=-1"], ["sim.scan_chunk", "an integer >= 0"]),
    (["sim.scan_unroll=3"], ["sim.scan_unroll", "divides the scan's block of"]),
    (["sweep.beta=0.5"], ["sweep.beta", "a list"]),
    (["rnn.beta=1.5"], ["rnn.beta", "(0, 1]"]),
    (["-m", "rnn.beta=0.5,1.5"], ["rnn.beta=1.5", "(0, 1]"]),
    (["rnn.rate_scale=3"], ["rnn.rate_scale", "(0, 2]"]),
    (["rnn.bracket_max=0.5"], ["rnn.bracket_max", ">= 1"]),
    (["faults.items.0.coulomb=-1"], ["coulomb", ">= 0"]),
    (["~sim.record"], ["sim.record", "cannot be deleted"]),
    (["trajectory=file", "trajectory.path=/no/such.csv"], ["/no/such.csv", "trajectory.path"]),
    # suggestions among the keys of the node the typo is in (a fault item's parameters)
    (["faults.items.0.colomb=1"], ["colomb", "did you mean faults.items.0.coulomb?"]),
    # a sweep without -m: one line instead of Hydra's four-line "Ambiguous value"
    (["rnn.beta=0.2,0.5,0.8"], ["rnn.beta=0.2,0.5,0.8 is a sweep", "add -m", "sweep.beta=[0.2,0.5,0.8]"]),
    (["robot=panda", "faults=paper_case1", "robot.mass_scale=[1,2]"], ["robot.mass_scale", "one factor per link"]),
]


# The whole command line, in a subprocess, for a few of them (each costs a Python start): exit 2,
# one line, nothing left behind; the check itself for every one in-process below.
ON_THE_COMMAND_LINE = [m for m in MISTAKES if m[0] in (["rnn.betta=0.5"], ["-m", "rnn.beta=0.5,1.5"],
                                                        ["rnn.beta=0.2,0.5,0.8"], ["faults.items.0.colomb=1"],
                                                        ["trajectory=file", "trajectory.path=/no/such.csv"])]


@pytest.mark.parametrize("args, names", [m for m in MISTAKES if m[0][0] != "trajectory=file"],
                         ids=[" ".join(a) for a, _ in MISTAKES if a[0] != "trajectory=file"])
def test_every_mistake_is_caught_before_hydra_naming_the_key_and_the_fix(args, names):
    from rnnctl.experiments.cli import precheck

    line = "rnnctl: configuration error: " + (precheck(args) or "")
    for n in names:
        assert n in line, (n, line)
    assert "\n" not in line


@pytest.mark.parametrize("args, names", ON_THE_COMMAND_LINE, ids=[" ".join(a) for a, _ in ON_THE_COMMAND_LINE])
def test_a_mistake_gets_one_line_naming_the_key_and_the_fix_and_leaves_nothing(tmp_path, args, names):
    run_dir = tmp_path / "run"
    p = cli(*args, f"hydra.run.dir={run_dir}", f"hydra.sweep.dir={tmp_path / 'sweep'}")
    assert p.returncode == 2, p.stderr
    line = one_line(p)
    assert line.startswith("rnnctl: configuration error: ")
    for n in names:
        assert n in line, (n, line)
    assert "Traceback" not in line and "append to your config" not in line
    assert not run_dir.exists() and not (tmp_path / "sweep").exists()


def test_a_refused_run_leaves_no_dated_folder(tmp_path):
    """In the default layout (outputs/<date>/<time>) neither folder survives a refusal found only
    once the run started (a missing trajectory file)."""
    (tmp_path / "outputs").mkdir()
    p = cli("trajectory=file", "trajectory.path=/no/such.csv", "hydra.run.dir=outputs/2026-01-01/00-00-00", cwd=tmp_path)
    assert p.returncode == 2 and "/no/such.csv" in one_line(p)
    assert list((tmp_path / "outputs").iterdir()) == []


def test_hydra_syntax_still_works(tmp_path):
    p = cli("--cfg", "job", "++rnn.beta=0.3", "+hydra.job.env_set.RNNCTL_X=1")  # --cfg prints the config
    assert p.returncode == 0 and "beta: 0.3" in p.stdout, p.stderr
    p = cli("-m", "hydra/launcher=basic", "rnn.beta=0.3,0.6", "sim.steps=30", "sweep.seeds=1",
            "experiment.plots=false", "sim.progress=false", f"hydra.sweep.dir={tmp_path}")
    assert p.returncode == 0, p.stderr
    # Each job's table is headed by its overrides, and the tables do not interleave.
    out = p.stdout
    i0, i1 = out.index("rnnctl: job #0: rnn.beta=0.3"), out.index("rnnctl: job #1: rnn.beta=0.6")
    assert i0 < out.index("pd_rnn", i0) < i1


def test_help_lists_experiments_keys_with_units_launchers_and_outputs():
    p = cli("--help")
    assert p.returncode == 0, p.stderr
    for word in ("paper_case1", "paper_case2", "beta_sweep", "rnn.beta", "rnn.rate_scale", "rad/s", "sim.steps",
                 "sweep.seeds", "joblib", "submitit_local", "slurm", "outputs/<date>/<time>", "metrics.json"):
        assert word in p.stdout, word


def test_labels_name_the_fault_set_and_coarse_sampling_is_warned(tmp_path):
    p = cli("sim.steps=100", "faults=paper_case1", "sweep.seeds=1", "experiment.plots=false",
            f"hydra.run.dir={tmp_path / 'a'}")
    assert p.returncode == 0 and "paper_case2 (faults: paper_case1)" in p.stdout, p.stdout
    p = cli("sim.dt=0.5", "sim.steps=10", "sweep.seeds=1", "experiment.plots=false", f"hydra.run.dir={tmp_path / 'b'}")
    assert p.returncode == 0, p.stderr
    warn = [l for l in p.stderr.splitlines() if "omega Ts" in l]
    assert len(warn) == 1 and "10.00" in warn[0] and "sim.dt <= 0.025 s" in warn[0], p.stderr
