"""Reliability: bad inputs, divergence, checkpoints and resume, atomic outputs, reproducibility."""
import json
import os
import random
import subprocess
import sys

import numpy as np
import pytest
import torch

from rnnctl.experiments.app import run
from rnnctl.experiments.config import ConfigError
from tests.conftest import ROOT

TINY = ("sim.steps=740", "experiment.plots=false", "sim.progress=false")


def _npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _same_arrays(a, b):
    return a.keys() == b.keys() and all(
        np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f") for k in a)


# ----------------------------------------------------------------- bad inputs, up front
def _traj_file(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def _good_csv(T=6.0, dt=0.01):
    t = np.arange(0, T + dt / 2, dt)
    q = np.array([0.37, -1.0, 0.75, -0.15, 0.56, 3.85]) + 0.1 * np.sin(t)[:, None]
    return "t,q1,q2,q3,q4,q5,q6\n" + "\n".join(",".join(f"{v:.6f}" for v in (ti, *qi)) for ti, qi in zip(t, q))


BAD_FILES = {
    "missing": (None, "does not exist"),
    "columns": ("t,a,b\n0,1,2\n1,2,3\n", r"2 angle column\(s\) \(read as comma-separated\); the robot has 6 joints"),
    "nonfinite": ("0,1,1,1,1,1,1\n0.5,1,1,nan,1,1,1\n10,1,1,1,1,1,1\n", "non-finite"),
    "time": ("0,1,1,1,1,1,1\n2,1,1,1,1,1,1\n1,1,1,1,1,1,1\n10,1,1,1,1,1,1\n", "increase strictly"),
    "short": ("0,1,1,1,1,1,1\n1,1,1,1,1,1,1\n", "covers up to t = 1"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_trajectory_files_fail_before_work(compose_cfg, tmp_path, case):
    text, match = BAD_FILES[case]
    path = str(tmp_path / "nope.csv") if text is None else _traj_file(tmp_path, f"{case}.csv", text)
    cfg = compose_cfg("trajectory=file", f"trajectory.path={path}", *TINY)
    with pytest.raises(ConfigError, match=match):
        run(cfg, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_good_trajectory_file_runs(compose_cfg, tmp_path):
    path = _traj_file(tmp_path, "gait.csv", _good_csv())
    cfg = compose_cfg("trajectory=file", f"trajectory.path={path}", *TINY, "faults=paper_case1")
    run(cfg, tmp_path / "out")
    npz = tmp_path / "gait.npz"
    t = np.arange(0, 6.0, 0.01)
    np.savez(npz, t=t, theta=np.tile([0.37, -1.0, 0.75, -0.15, 0.56, 3.85], (len(t), 1)))
    run(compose_cfg("trajectory=file", f"trajectory.path={npz}", *TINY, "faults=paper_case1"), tmp_path / "o2")


@pytest.mark.parametrize(
    "overrides, match",
    [
        (["faults.items.0.coulomb=-1"], "coulomb must be >= 0"),
        (["faults.items.0.viscous=-0.5"], "viscous must be >= 0"),
        (["rnn.rate_scale=0"], "rnn.rate_scale"),
        (["rnn.rate_scale=2.5"], "rnn.rate_scale"),
        (["rnn.bracket_max=0.5"], "rnn.bracket_max"),
        (["sim.failure_tol=0"], "sim.failure_tol"),
        (["faults.items.1.onset=-1.0"], "onset must be finite and >= 0"),
        (["faults.items.1.links=[0,4]"], "1..6"),
        (["faults.items.1.factor=-2.0"], "factor must be > 0"),
        (["+faults.items.0.wobble=1.0"], "no parameter"),
        (["robot.mass_scale=[1,1,0,1,1,1]"], "robot.mass_scale"),
        (["robot.mass_scale=[1,1,1]"], "robot.mass_scale"),
        (["sim.dtype=bfloat16"], "sim.dtype"),
        (["sim.device=tpu"], "sim.device"),
        (["controller.kp=0.5"], "give both"),
        (["controller.omega_n=-3"], "omega_n"),
        (["sim.checkpoint_every=-1"], "checkpoint_every"),
        (["sweep.beta=[0.5,1.2]"], "sweep.beta"),
        (["sweep.onset=[1.0]", "sweep.fault=7"], "sweep.fault"),
        (["rnn.train_w=true"], "lr_w"),
    ],
)
def test_bad_values_name_the_field(compose_cfg, tmp_path, overrides, match):
    with pytest.raises(ConfigError, match=match):
        run(compose_cfg(*overrides, *TINY), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_unknown_config_key_is_rejected(compose_cfg):
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="sim.stepz"):  # at compose time (exit 1 on the CLI)
        compose_cfg("sim.stepz=3")
    with pytest.raises(ConfigError, match="wobble"):  # appended with +, then the schema refuses it
        compose_cfg("+sim.wobble=3")


# ------------------------------------------------------------------ numerics and outputs
def test_diverging_rollout_is_reported_and_no_nan_reaches_outputs(compose_cfg, tmp_path):
    cfg = compose_cfg("experiment=beta_sweep", "sweep.beta=[0.5,0.95]", "sweep.seeds=1", *TINY)
    run(cfg, tmp_path)
    rows = json.loads((tmp_path / "metrics.json").read_text())["rollouts"]  # strict JSON: no NaN
    bad = [r for r in rows if r["diverged"]]
    assert [r["beta"] for r in bad] == [0.95] and isinstance(bad[0]["diverged_step"], int)
    assert bad[0]["mse"] is None and bad[0]["segments"][0]["mse"] is None
    for r in rows:
        if not r["diverged"]:
            assert np.isfinite(r["mse"]) and all(np.isfinite(s["mse"]) for s in r["segments"])
            assert np.isfinite(r["mse_per_joint"]).all()
    for name, a in _npz(tmp_path / "rollout.npz").items():
        if a.dtype.kind == "f" and name != "betas":
            assert np.isfinite(a).all(), name


def test_same_config_and_seed_give_identical_metrics(compose_cfg, tmp_path):
    cfg = compose_cfg("sweep.seeds=2", "faults.items.1.onset=0.5", "faults.items.2.onset=1.0", "sim.steps=300",
                      "experiment.plots=false")
    run(cfg, tmp_path / "a")
    run(cfg, tmp_path / "b")
    assert (tmp_path / "a" / "metrics.json").read_bytes() == (tmp_path / "b" / "metrics.json").read_bytes()
    za, zb = _npz(tmp_path / "a" / "rollout.npz"), _npz(tmp_path / "b" / "rollout.npz")
    assert _same_arrays(za, zb)


def test_rerun_into_existing_dir_is_refused_unless_overwrite(compose_cfg, tmp_path):
    cfg = compose_cfg("sim.steps=100", "faults=paper_case1", "experiment.plots=false")
    run(cfg, tmp_path)
    before = (tmp_path / "metrics.json").read_bytes()
    with pytest.raises(ConfigError, match="already holds"):
        run(cfg, tmp_path)
    assert (tmp_path / "metrics.json").read_bytes() == before
    run(compose_cfg("sim.steps=100", "faults=paper_case1", "experiment.plots=false", "overwrite=true"), tmp_path)


def test_outputs_are_written_atomically(tmp_path, monkeypatch):
    from rnnctl.experiments import io as app

    app.write_json(tmp_path / "m.json", {"a": 1})
    with pytest.raises(ValueError):
        app.write_json(tmp_path / "m.json", {"a": float("nan")})  # fails mid-way ...
    assert json.loads((tmp_path / "m.json").read_text()) == {"a": 1}  # ... the old file is intact
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]  # and no temporary is left


# --------------------------------------------------------------------------- checkpoints
CK = ("sim.steps=740", "sim.progress=false", "experiment.plots=false", "sweep.beta=[0.5,0.8]",
      "faults.items.1.onset=0.5", "faults.items.2.onset=1.5", "sweep.seeds=3")


def test_checkpoint_and_resume_reproduce_the_uninterrupted_run(compose_cfg, tmp_path):
    run(compose_cfg(*CK, "sim.checkpoint_every=200"), tmp_path / "full")
    ckpts = sorted(p.name for p in (tmp_path / "full" / "checkpoints").iterdir())
    assert ckpts == ["step_200.pt", "step_400.pt", "step_600.pt", "step_740.pt"]  # and one at the end
    state = torch.load(tmp_path / "full" / "checkpoints" / "step_400.pt", weights_only=True)
    assert state["state"]["k"] == 400 and "V" in state["state"]["compensator"]
    run(compose_cfg(*CK, f"resume={tmp_path / 'full' / 'checkpoints' / 'step_400.pt'}"), tmp_path / "resumed")
    full, resumed = tmp_path / "full", tmp_path / "resumed"
    assert (full / "metrics.json").read_bytes() == (resumed / "metrics.json").read_bytes()
    zf, zr = _npz(full / "rollout.npz"), _npz(resumed / "rollout.npz")
    assert _same_arrays(zf, zr)
    prov = json.loads((resumed / "provenance.json").read_text())
    assert prov["resumed_from"].endswith("step_400.pt")


@pytest.mark.parametrize("extra", [
    ["faults.items=[{type:friction},{type:mass,onset:0.5},{type:nonlinear,onset:1.5},"
     "{type:sensor,noise_std:0.002,onset:0.2}]"],  # measurement noise
    ["sim.record_every=3"],  # a recording stride that does not divide the checkpoint step
    ["sweep.beta=[0.5,1.0]"],  # beta = 1 diverges before the checkpoint
], ids=["noise", "record_every", "diverged"])
def test_resume_variants_reproduce_the_uninterrupted_run(compose_cfg, tmp_path, extra):
    common = ("sim.steps=400", "sim.progress=false", "experiment.plots=false", "sweep.seeds=2",
              "faults.items.1.onset=0.5", "faults.items.2.onset=1.5", *extra)
    if extra[0].startswith("faults.items="):
        common = common[:4] + tuple(extra)
    run(compose_cfg(*common, "sim.checkpoint_every=200"), tmp_path / "full")
    ck = tmp_path / "full" / "checkpoints" / "step_200.pt"
    state = torch.load(ck, weights_only=True)["state"]
    if "sweep.beta=[0.5,1.0]" in extra:
        assert not state["loop"]["alive"].all()  # resumed with a rollout already frozen
    n_rec = state["signals"]["theta"].shape[0]
    assert n_rec == (200 + 2) // 3 if "sim.record_every=3" in extra else n_rec == 200  # only what was recorded
    run(compose_cfg(*common, f"resume={ck}"), tmp_path / "resumed")
    assert (tmp_path / "full" / "metrics.json").read_bytes() == (tmp_path / "resumed" / "metrics.json").read_bytes()
    assert _same_arrays(_npz(tmp_path / "full" / "rollout.npz"), _npz(tmp_path / "resumed" / "rollout.npz"))


def test_corrupt_or_mismatched_checkpoints_fail_clearly(compose_cfg, tmp_path):
    run(compose_cfg(*CK, "sim.checkpoint_every=300"), tmp_path / "full")
    good = tmp_path / "full" / "checkpoints" / "step_300.pt"
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    cut = tmp_path / "cut.pt"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    for path, match in [(tmp_path / "none.pt", "no such checkpoint"), (junk, "not a readable"),
                        (cut, "not a readable"), (foreign, "not an rnnctl checkpoint")]:
        with pytest.raises(ConfigError, match=match):
            run(compose_cfg(*CK, f"resume={path}"), tmp_path / "x")
    with pytest.raises(ConfigError, match=r"another config.*rnn.beta"):
        run(compose_cfg(*CK, "rnn.beta=0.3", f"resume={good}"), tmp_path / "y")
    with pytest.raises(ConfigError, match=r"is at step 300; sim.steps=200 must be larger"):
        run(compose_cfg(*CK[1:], "sim.steps=200", f"resume={good}"), tmp_path / "z")
    assert not any((tmp_path / d).exists() for d in "xyz")


def test_a_finished_run_extended_equals_the_longer_run_at_once(compose_cfg, tmp_path):
    """From the last checkpoint of a 300-step run to 900 steps, through a fault that starts after
    the short run's end (3.6 s is inside 900 steps, not 300): the same bytes as 900 steps at once."""
    base = ("sim.progress=false", "experiment.plots=false", "sweep.seeds=2", "faults.items.1.onset=0.5")
    run(compose_cfg(*base, "sim.steps=300", "sim.checkpoint_every=100"), tmp_path / "short")
    assert (tmp_path / "short" / "checkpoints" / "step_300.pt").is_file()
    run(compose_cfg(*base, "sim.steps=900", f"resume={tmp_path / 'short'}"), tmp_path / "extended",
        overrides=["sim.steps=900", f"resume={tmp_path / 'short'}"])  # the run's config from its checkpoint
    run(compose_cfg(*base, "sim.steps=900"), tmp_path / "long")
    assert (tmp_path / "extended" / "metrics.json").read_bytes() == (tmp_path / "long" / "metrics.json").read_bytes()
    assert _same_arrays(_npz(tmp_path / "extended" / "rollout.npz"), _npz(tmp_path / "long" / "rollout.npz"))


@pytest.mark.slow
def test_resume_from_a_run_directory_takes_its_config_and_refuses_other_settings(tmp_path):
    env = dict(os.environ, MPLBACKEND="Agg")

    def cli(*args):
        return subprocess.run([sys.executable, "train_sim.py", *args, "sim.progress=false", "experiment.plots=false"],
                              cwd=ROOT, capture_output=True, text=True, env=env, timeout=300)

    p = cli("sim.steps=300", "rnn.beta=0.5", "sweep.seeds=2", "sim.checkpoint_every=150", f"hydra.run.dir={tmp_path / 'a'}")
    assert p.returncode == 0, p.stderr[-2000:]
    p = cli(f"resume={tmp_path / 'a'}", "sim.steps=400", f"hydra.run.dir={tmp_path / 'b'}")  # nothing retyped
    assert p.returncode == 0, p.stderr[-2000:]
    assert "resuming at step 300" in p.stdout
    rows = json.loads((tmp_path / "b" / "metrics.json").read_text())["rollouts"]
    assert len(rows) == 3 and {r["beta"] for r in rows if r["controller"] == "pd_rnn"} == {0.5}
    p = cli(f"resume={tmp_path / 'a'}", "sim.steps=400", "rnn.beta=0.8", f"hydra.run.dir={tmp_path / 'c'}")
    assert p.returncode == 2 and "takes the run's own config, where rnn.beta is 0.5: drop rnn.beta=0.8" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_checkpoint_and_resume_on_the_command_line(tmp_path):
    env = dict(os.environ, MPLBACKEND="Agg")

    def cli(*args):
        p = subprocess.run([sys.executable, "train_sim.py", *args], cwd=ROOT, capture_output=True, text=True,
                           env=env, timeout=300)
        assert p.returncode == 0, p.stderr[-2000:]

    common = ["sim.steps=740", "experiment.plots=false", "faults.items.1.onset=0.5", "faults.items.2.onset=1.5"]
    cli(*common, "sim.checkpoint_every=370", f"hydra.run.dir={tmp_path / 'a'}")
    cli(*common, f"resume={tmp_path / 'a' / 'checkpoints' / 'step_370.pt'}", f"hydra.run.dir={tmp_path / 'b'}")
    assert (tmp_path / "a" / "metrics.json").read_bytes() == (tmp_path / "b" / "metrics.json").read_bytes()


# ------------------------------------------------------------------------------- fuzzing
def _random_overrides(rng: random.Random) -> list[str]:
    steps = rng.randint(5, 150)
    dt = rng.choice([0.002, 0.005, 0.01])
    o = [f"sim.steps={steps}", f"sim.dt={dt}", "experiment.plots=false", "sim.progress=false",
         f"sim.dtype={rng.choice(['float64', 'float32'])}", f"seed={rng.randint(0, 10**6)}",
         f"rnn.beta={rng.uniform(0.05, 1.0):.3f}", f"rnn.law={rng.choice(['conic', 'nlms', 'fixed'])}",
         f"rnn.init={rng.choice(['zero_output', 'paper'])}", f"rnn.input={rng.choice(['theta', 'error'])}",
         f"rnn.hidden={rng.randint(1, 60)}", f"rnn.lam={rng.uniform(0.1, 4):.3f}",
         f"rnn.truncate={rng.choice(['true', 'false'])}", f"sim.record_every={rng.randint(1, 7)}",
         f"experiment.controllers={rng.choice(['[pd]', '[pd_rnn]', '[pd,pd_rnn]'])}",
         f"sweep.seeds={rng.randint(1, 3)}", f"rnn.rate_scale={rng.choice([2.0, 1.0, 0.5])}",
         f"rnn.bracket_max={rng.choice(['null', '1.5', '3.0'])}", f"sim.checkpoint_every={rng.choice([0, 0, 7])}",
         "robot.mass_scale=[" + ",".join(f"{rng.uniform(0.7, 1.5):.2f}" for _ in range(6)) + "]"]
    if rng.random() < 0.3:
        o += ["rnn.train_w=true", f"rnn.lr_w={rng.uniform(1e-4, 1e-2):.5f}"]
    if rng.random() < 0.5:
        o += [f"controller.omega_n={rng.uniform(3, 80):.2f}", f"controller.zeta={rng.uniform(0.3, 2.5):.2f}"]
    else:
        o += [f"controller.kp={rng.uniform(0.001, 0.5):.4f}", f"controller.kd={rng.uniform(0.01, 1.5):.4f}"]
    o.append(f"trajectory={rng.choice(['gait', 'hold'])}")
    horizon = steps * dt
    items = []
    for _ in range(rng.randint(0, 4)):
        kind = rng.choice(["friction", "mass", "nonlinear", "actuator", "bias", "sensor"])
        onset = rng.uniform(0, horizon * 1.2)  # sometimes after the run: a warning, the fault does not act
        spec = {"friction": f"{{type:friction,coulomb:{rng.uniform(0, 2):.2f},viscous:{rng.uniform(0, 5):.2f}}}",
                "mass": f"{{type:mass,links:[{rng.randint(1, 6)}],factor:{rng.uniform(0.5, 3):.2f},onset:{onset:.3f}}}",
                # magnitudes, sometimes out of range: a documented error
                "nonlinear": f"{{type:nonlinear,magnitude:{rng.uniform(0, 5):.2f},onset:{onset:.3f}}}",
                "actuator": f"{{type:actuator,joints:[{rng.randint(1, 6)}],effectiveness:{rng.uniform(0, 1):.2f},onset:{onset:.3f}}}",
                "bias": f"{{type:bias,joints:[{rng.randint(1, 6)}],bias:{rng.uniform(-10, 10):.2f},onset:{onset:.3f}}}",
                "sensor": f"{{type:sensor,noise_std:{rng.uniform(0, 0.01):.4f},bias:{rng.uniform(-0.01, 0.01):.4f},onset:{onset:.3f}}}",
                }[kind]
        items.append(spec)
    o.append(f"faults.items=[{','.join(items)}]")
    if items and rng.random() < 0.3:
        o += [f"sweep.onset=[{rng.uniform(0, horizon):.3f}]", f"sweep.fault={rng.randint(0, len(items) - 1)}"]
    if items and rng.random() < 0.3:
        o += [f"sweep.magnitude=[{rng.uniform(0, 2):.2f},{rng.uniform(0, 2):.2f}]",
              f"sweep.fault={rng.randint(0, len(items) - 1)}"]
    if rng.random() < 0.3:
        o.append(f"sweep.beta=[{rng.uniform(0.1, 1):.2f},{rng.uniform(0.1, 1):.2f}]")
    return o


@pytest.mark.slow
def test_fuzz_random_valid_configs_complete_or_fail_with_documented_errors(compose_cfg, tmp_path):
    rng = random.Random(20261212)
    outcomes = {"completed": 0, "config_error": 0, "diverged_rollouts": 0}
    for i in range(30):
        overrides = _random_overrides(rng)
        try:
            cfg = compose_cfg(*overrides)
            run(cfg, tmp_path / str(i))
        except ConfigError as err:
            outcomes["config_error"] += 1
            assert str(err), overrides
            continue
        rows = json.loads((tmp_path / str(i) / "metrics.json").read_text())["rollouts"]
        outcomes["completed"] += 1
        outcomes["diverged_rollouts"] += sum(r["diverged"] for r in rows)
    print("fuzz outcomes", outcomes)
    assert outcomes["completed"] >= 10  # most draws are valid and must run


def test_figures_survive_a_batch_in_which_every_rollout_diverges(compose_cfg, tmp_path):
    # Ts = 50 ms is far too coarse for this robot: both rollouts blow up within a few steps.
    cfg = compose_cfg("sim.dt=0.05", "sim.steps=100", "controller.omega_n=1000", "faults=paper_case1",
                      "sim.progress=false", "sweep.beta=[0.5,0.8]", "sweep.seeds=1")
    run(cfg, tmp_path)
    rows = json.loads((tmp_path / "metrics.json").read_text())["rollouts"]
    assert all(r["diverged"] for r in rows)
    for name in ("fig6_8_tracking.png", "fig7_9_squared_error.png", "fig11_beta.png", "posture_filmstrip.png"):
        assert (tmp_path / name).stat().st_size > 0, name


@pytest.mark.parametrize("sep, name", [(";", "semicolon"), (" ", "space"), ("\t", "tab")])
def test_trajectory_files_with_other_separators_read_and_name_the_separator(tmp_path, sep, name):
    from rnnctl.sim.trajectory import FileTrajectory

    p = tmp_path / "traj.csv"
    p.write_text("\n".join(sep.join(str(x) for x in (t, 0.1, 0.2)) for t in (0, 1, 10)) + "\n")
    traj = FileTrajectory(str(p), joints=2)
    assert traj.table(4, 0.005).shape == (6, 2)
    with pytest.raises(ValueError, match=rf"has 2 angle column\(s\) \(read as {name}-separated\); the robot has 6"):
        FileTrajectory(str(p), joints=6)
