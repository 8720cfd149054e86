"""MuJoCo as the true plant (rnnctl.MujocoPlant) against rnnctl's own Eq. 11, and the engine's
bookkeeping: threads, torque limits, model edits, divergence, checkpoints (float64 throughout).

Under ``exact=True`` MuJoCo's Euler step is Eq. 11 (rnnctl/control/mujoco_plant.py), so a whole
closed loop with the compensator learning online and all three case-2 faults must agree with
the torch plant to rounding: the two compute the same sums in other orders (measured: 3e-15 rad
over 1000 steps on the Panda); 1e-10 rad leaves five orders of margin and still catches any
missing term (the damping of 1 N m s/rad moves the Panda's joints by 1e-4 rad in 100 steps).
"""
from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

import rnnctl
from rnnctl import ClosedLoop, ComputedTorquePD, FaultSet, GaitTrajectory, MujocoPlant, load_mjcf, make_fault, simulate
from rnnctl.control.mujoco_plant import torque_range
from rnnctl.experiments.config import ConfigError
from rnnctl.robots.mjcf import compile_mjcf
from tests.common import DT, KP, KD, seeded_net

mujoco = pytest.importorskip("mujoco")

ARM_FAULTS = [{"type": "friction", "coulomb": 0.5, "viscous": 2.0}, {"type": "mass", "links": [-1], "factor": 2.0,
              "onset": 1.7}, {"type": "nonlinear", "joints": [4, 6], "magnitude": 1.0, "onset": 3.6}]


def faults_for(model, B, items=ARM_FAULTS):
    return FaultSet([make_fault(**dict(f)) for f in items], B, robot=model)


def setup(name: str, B: int):
    """The nominal model (no damping), the true one (with it), PD and the robot's gait."""
    nominal = load_mjcf(name)
    true = load_mjcf(name, damping=True)
    home = nominal.home()
    amp = {"panda": (0.4, 0.3, 0.3, 0.4, 0.4, 0.4, 0.4), "biped": (0.25, 0.05, -0.4, 0.2, -0.1, -0.1)}[name]
    return nominal, true, ComputedTorquePD(nominal, DT, KP, KD), GaitTrajectory(tuple(home.tolist()), amp, 2.5)


def run(name, B, steps, plant=None, items=ARM_FAULTS, beta=0.8, **kw):
    nominal, true, ctl, traj = setup(name, B)
    net = seeded_net(B, nominal.n, nominal.n, 10, init="zero_output", beta=beta)
    extra = {"plant": plant} if plant is not None else {"plant_model": true}
    return simulate(nominal, ctl, traj, steps, B, faults_for(nominal, B, items), net, compile=False,
                    record=("theta", "tauc"), use_rnn=torch.tensor([False] + [True] * (B - 1)), **extra, **kw)


@pytest.mark.slow
@pytest.mark.parametrize("name, items, beta", [
    ("panda", ARM_FAULTS, 0.8),
    # The biped's MJCF twin under the paper's case 2 (F on joints 4 and 5) at c beta = 0.6 < 1:
    # from c beta = 1 on the training law amplifies ulps (measured: PD alone 9e-16 rad over the
    # 1000 steps, the RNN's rollouts 2e-13 at beta 0.3 and 2e-10 at beta 0.5; README, chatter).
    ("biped", [dict(f, **({"joints": [4, 5]} if f["type"] == "nonlinear" else {})) for f in ARM_FAULTS], 0.3)])
def test_exact_mujoco_plant_equals_eq11_over_1000_steps_with_the_rnn_and_all_case2_faults(name, items, beta):
    B, steps = 3, 1000
    ref = run(name, B, steps, items=items, beta=beta)
    got = run(name, B, steps, plant=MujocoPlant(name, B, DT, exact=True), items=items, beta=beta)
    assert not bool(ref.diverged.any()) and not bool(got.diverged.any())
    err = (ref.signals["theta"] - got.signals["theta"]).abs().max().item()
    assert err < 1e-10, err
    assert ref.signals["tauc"][-1, 1:].abs().max() > 1e-3  # the compensator acted (and learned) in both
    for a, b in zip(ref.metrics, got.metrics):
        assert a["mse"] == pytest.approx(b["mse"], rel=1e-8)


def test_exact_mode_equals_eq11_under_actuator_loss_and_sensor_noise():
    """The faults that act on the controller's side (measurement) and on the drive (gain)."""
    items = [{"type": "actuator", "joints": [2, 5], "effectiveness": 0.6, "onset": 0.3},
             {"type": "sensor", "noise_std": 1e-3, "onset": 0.0}]
    ref = run("panda", 2, 200, items=items)
    got = run("panda", 2, 200, plant=MujocoPlant("panda", 2, DT, exact=True), items=items)
    assert (ref.signals["theta"] - got.signals["theta"]).abs().max() < 1e-10
    assert not bool(ref.diverged.any())


def test_exact_mode_is_not_the_realistic_one():
    """The default setting (implicitfast, eulerdamp, limits) is a different plant: the check above
    would fail for it, so it is not passing by construction."""
    ref = run("panda", 2, 100)
    got = run("panda", 2, 100, plant=MujocoPlant("panda", 2, DT))
    assert (ref.signals["theta"] - got.signals["theta"]).abs().max() > 1e-6


def test_threads_give_the_same_rollouts_as_one_thread_with_limits_and_per_rollout_mass_edits():
    """Joint 4 is driven into its limit (a reference of 0 rad against a range ending at -0.07
    rad), so the constraint solver and its warm start work; the mass factor differs by rollout."""
    B, steps = 12, 150
    nominal = load_mjcf("panda")
    ctl = ComputedTorquePD(nominal, DT, KP, KD)
    ref = nominal.home().expand(steps + 2, 7).clone()
    ref[:, 3] = 0.0
    items = [{"type": "friction", "coulomb": 0.5, "viscous": 2.0},
             {"type": "mass", "links": [-1], "factor": torch.linspace(1.0, 3.0, B), "onset": 0.2}]
    thetas = []
    for threads in (1, 2, 3):
        plant = MujocoPlant("panda", B, DT, threads=threads)
        res = simulate(nominal, ctl, ref, steps, B, faults_for(nominal, B, items), compile=False, record=("theta",),
                       plant=plant)
        thetas.append(res.signals["theta"])
    assert float(thetas[0][-1, :, 3].max()) <= -0.0698 + 1e-3  # held at the limit, not at the reference
    assert torch.equal(thetas[0], thetas[1]) and torch.equal(thetas[0], thetas[2])
    assert not torch.equal(thetas[0][:, 0], thetas[0][:, -1])  # the rollouts differ (their mass factors)


def test_the_mass_fault_edits_the_models_only_where_and_when_it_acts():
    plant = MujocoPlant("panda", 4, DT)
    m0 = plant._models[0]
    scale = torch.ones(4, 7)
    scale[2:, -1] = 2.0
    plant.set_link_scale(scale)
    models = plant._models
    assert models[0] is m0 and models[1] is m0 and models[2] is models[3] and models[2] is not m0
    body = plant._bodies[-1]
    assert models[2].body_mass[body] == pytest.approx(2 * m0.body_mass[body], rel=1e-15)
    assert np.allclose(models[2].body_inertia[body], 2 * m0.body_inertia[body], rtol=1e-15)
    assert models[2].body_mass[body - 1] == m0.body_mass[body - 1]


def test_torque_limits_clip_the_command_not_the_fault_torques():
    plant = MujocoPlant("panda", 2, DT, joint_limits=False)
    assert plant.torque_range.tolist() == [[-87.0, 87.0]] * 4 + [[-12.0, 12.0]] * 3
    tau = torch.zeros(2, 7, dtype=torch.float64)
    tau[0, 4], tau[1, 4] = 500.0, 12.0
    a = plant.step(tau)
    assert torch.equal(a[0], a[1])  # 500 N m on joint 5 is clipped to its 12
    ext = torch.zeros(2, 7, dtype=torch.float64)
    ext[0, 4] = 20.0
    b = plant.step(tau, ext)
    assert not torch.equal(b[0], b[1])  # a fault torque is not clipped: 12 - 20 against 12


def test_torque_range_reads_joint_limits_motors_and_servos():
    xml = """<mujoco><worldbody>
      <body><joint name="a" axis="0 0 1" actuatorfrcrange="-5 7"/><inertial pos="0.1 0 0" mass="1" diaginertia="1 1 1"/>
      <body><joint name="b" axis="0 1 0"/><inertial pos="0.1 0 0" mass="1" diaginertia="1 1 1"/>
      <body><joint name="c" axis="0 1 0"/><inertial pos="0.1 0 0" mass="1" diaginertia="1 1 1"/>
      <body><joint name="d" axis="0 1 0"/><inertial pos="0.1 0 0" mass="1" diaginertia="1 1 1"/>
      </body></body></body></body></worldbody>
      <actuator><motor joint="b" gear="2" ctrlrange="-1 3"/><position joint="c" kp="100" forcerange="-4 4"/>
        <motor joint="d"/></actuator></mujoco>"""
    assert torque_range(compile_mjcf(xml)).tolist() == [[-5, 7], [-2, 6], [-4, 4], [-np.inf, np.inf]]


@pytest.mark.parametrize("threads", [1, 2])  # 2: MuJoCo's worker threads call the warning handler
def test_a_diverging_mujoco_rollout_is_frozen_and_labelled_while_the_others_go_on(tmp_path, monkeypatch, threads):
    """A feather-light wrist takes a 1e4 N m bias to MuJoCo's "huge value" warning (rollout 1),
    a 1e12 N m one never reaches MuJoCo (rollout 2); rollout 0 tracks on. MuJoCo's warnings are
    counted, not written to MUJOCO_LOG.TXT in the working directory."""
    monkeypatch.chdir(tmp_path)
    xml = """<mujoco model="light"><option gravity="0 0 -9.81"/><worldbody>
      <body name="upper"><joint name="j1" axis="0 1 0"/><inertial pos="0.2 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
      <body name="hand" pos="0.4 0 0"><joint name="j2" axis="0 1 0"/>
        <inertial pos="0.01 0 0" mass="1e-6" diaginertia="1e-10 1e-10 1e-10"/></body></body></worldbody></mujoco>"""
    model = load_mjcf(xml)
    B, steps = 3, 40
    bias = torch.tensor([0.0, 1e4, 1e12], dtype=torch.float64)
    faults = FaultSet([make_fault("bias", bias=bias, joints=[2], onset=0.05)], B, robot=model)
    plant = MujocoPlant(xml, B, DT, threads=threads)
    res = simulate(model, ComputedTorquePD(model, DT, KP, KD), torch.zeros(steps + 2, 2, dtype=torch.float64),
                   steps, B, faults, compile=False, record=("theta",), plant=plant)
    assert res.diverged.tolist() == [False, True, True]
    assert res.diverged_step.tolist() == [-1, 10, 10]
    assert torch.isfinite(res.signals["theta"]).all()
    assert torch.equal(res.signals["theta"][-1, 1:], res.signals["theta"][11, 1:])  # frozen at theta(10)
    assert res.metrics[0]["mse"] is not None and res.metrics[1]["mse"] is None
    assert sum(plant.warnings.values()) >= 1, plant.warnings
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_a_checkpointed_run_resumed_inside_equals_the_uninterrupted_one():
    B, steps = 3, 60
    saved = {}
    whole = run("panda", B, steps, plant=MujocoPlant("panda", B, DT), checkpoint_every=25,
                on_checkpoint=lambda k, st: saved.setdefault(k, st))
    assert saved[25]["plant"]["state"].shape[0] == B
    resumed = run("panda", B, steps, plant=MujocoPlant("panda", B, DT), start_state=saved[25])
    assert torch.equal(whole.signals["theta"], resumed.signals["theta"])
    assert whole.metrics == resumed.metrics
    run("panda", B, steps, checkpoint_every=25, on_checkpoint=lambda k, st: saved.setdefault(("torch", k), st))
    with pytest.raises(ValueError, match="no MuJoCo plant state"):
        run("panda", B, steps, plant=MujocoPlant("panda", B, DT), start_state=saved[("torch", 25)])


def test_bad_plants_are_refused_before_any_work():
    nominal, _, ctl, traj = setup("panda", 2)
    with pytest.raises(ValueError, match="integrator"):
        MujocoPlant("panda", 2, DT, integrator="verlet")
    with pytest.raises(ValueError, match="batch 3"):
        ClosedLoop(nominal, ctl, traj.table(10, DT), 2, plant=MujocoPlant("panda", 3, DT))
    with pytest.raises(ValueError, match="not both"):
        ClosedLoop(nominal, ctl, traj.table(10, DT), 2, plant=MujocoPlant("panda", 2, DT), plant_model=nominal)
    with pytest.raises(ValueError, match="joints"):
        ClosedLoop(nominal, ctl, traj.table(10, DT), 2, plant=MujocoPlant("two_link", 2, DT))


# ------------------------------------------------------------------------- the app
def test_plant_mujoco_config_checks():
    with pytest.raises(ConfigError, match="robot=biped_mjcf"):
        rnnctl.compose("plant=mujoco")
    with pytest.raises(ConfigError, match="sim.compile"):
        rnnctl.compose("robot=panda", "faults=arm_case2", "plant=mujoco", "sim.compile=true")
    with pytest.raises(ConfigError, match="integrator"):
        rnnctl.compose("robot=panda", "faults=arm_case2", "plant=mujoco", "plant.integrator=verlet")
    with pytest.raises(ConfigError, match="mass_scale"):
        rnnctl.compose("robot=panda", "faults=arm_case2", "plant=mujoco", "robot.mass_scale=[1,1,1,1,1,1,1,2]")


def test_without_mujoco_plant_mujoco_stops_with_one_line_naming_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)  # import mujoco raises ImportError
    with pytest.raises(ConfigError) as err:
        rnnctl.compose("robot=panda", "faults=arm_case2", "plant=mujoco")
    msg = str(err.value)
    assert 'pip install -e ".[mujoco]"' in msg and "\n" not in msg


def test_the_sim2sim_experiment_runs_and_the_rnn_learns_the_unmodelled_damping(tmp_path):
    from rnnctl.experiments.app import run as app_run

    cfg = rnnctl.compose("experiment=arm_sim2sim", "sim.steps=300", "sweep.seeds=2", "sweep.beta=[0.8]",
                         "experiment.plots=false", "sim.progress=false", "plant.threads=2")
    summary = app_run(cfg, tmp_path / "run")
    g = {x["controller"]: x for x in summary["groups"]}
    assert g["pd_rnn"]["n_failed"] == 0 and g["pd_rnn"]["mse_median"] < 0.01 * g["pd"]["mse_median"]
    assert (tmp_path / "run" / "config.yaml").read_text().count("kind: mujoco") == 1


def test_controller_model_path_gives_the_controller_its_own_nominal_model(tmp_path):
    from rnnctl.robots.mjcf import data_path

    heavy = data_path("panda").read_text().replace('mass="7.35522e-01"', 'mass="1.5"')
    (tmp_path / "heavy.xml").write_text(heavy)
    batch = rnnctl.build(rnnctl.compose("robot=panda", "faults=none", f"controller.model_path={tmp_path / 'heavy.xml'}",
                                        "sim.steps=20"))
    assert float(batch.model.mass[-1]) == 1.5 and float(batch.plant_model.mass[-1]) == pytest.approx(0.735522)
    (tmp_path / "two.xml").write_text(data_path("two_link").read_text())
    with pytest.raises(ConfigError, match="same robot"):
        rnnctl.compose("robot=panda", "faults=none", f"controller.model_path={tmp_path / 'two.xml'}")


def test_app_checkpoint_of_a_mujoco_run_resumes_to_the_same_bytes(tmp_path):
    from rnnctl.experiments.app import run as app_run

    common = ("experiment=arm_sim2sim", "sim.steps=120", "sweep.seeds=2", "sweep.beta=[0.8]", "experiment.plots=false",
              "sim.progress=false")
    app_run(rnnctl.compose(*common, "sim.checkpoint_every=50"), tmp_path / "full")
    ck = tmp_path / "full" / "checkpoints" / "step_50.pt"
    app_run(rnnctl.compose(*common, f"resume={ck}"), tmp_path / "resumed")
    assert (tmp_path / "full" / "metrics.json").read_bytes() == (tmp_path / "resumed" / "metrics.json").read_bytes()


def test_a_checkpoint_written_before_the_plant_keys_existed_still_resumes(tmp_path):
    """Keys a checkpoint lacks (plant.*, controller.model_path: added with the MuJoCo plant) take
    their defaults, the behaviour of the rnnctl that wrote it."""
    from rnnctl.experiments.app import run as app_run

    common = ("sim.steps=60", "sweep.seeds=2", "experiment.plots=false", "sim.progress=false")
    app_run(rnnctl.compose(*common, "sim.checkpoint_every=30"), tmp_path / "full")
    ck = tmp_path / "full" / "checkpoints" / "step_30.pt"
    old = torch.load(ck, weights_only=True)
    old["config"].pop("plant")
    old["config"]["controller"].pop("model_path")
    torch.save(old, tmp_path / "old.pt")
    app_run(rnnctl.compose(*common, f"resume={tmp_path / 'old.pt'}"), tmp_path / "resumed")
    assert (tmp_path / "full" / "metrics.json").read_bytes() == (tmp_path / "resumed" / "metrics.json").read_bytes()
