"""The closed loop (rnnctl.sim.loop) and the app on robots other than the biped: every piece
sized by the robot's n joints and L links, checked against the plain loop of tests/reference_loop.py."""
from __future__ import annotations

import json

import pytest
import torch

import rnnctl
from rnnctl import (ActuatorLoss, ClosedLoop, ComputedTorquePD, FaultSet, Friction, GaitTrajectory, MassFault,
                    NonlinearFault, RNNCompensator, SensorFault, TorqueBias, load_mjcf, simulate)
from rnnctl.experiments.app import run
from rnnctl.experiments.config import ConfigError
from tests.reference_loop import PlainFaults, plain_rollout

pytest.importorskip("mujoco")

DT = 0.005


@pytest.mark.parametrize("name", ["panda", "two_link"])
def test_closed_loop_on_an_mjcf_robot_equals_a_plain_loop(name):
    model = load_mjcf(name)
    n, steps = model.n, 300
    kp, kd = rnnctl.gains_from_frequency(20.0, 1.0, DT)
    ref = GaitTrajectory(tuple(model.home().tolist()), (0.3,) * n, 1.0).table(steps, DT)
    # Viscous friction per joint (a list in the config). No Coulomb term here: sign(thd) at the
    # turning points would turn rounding differences of 1e-16 rad into 1e-8 rad.
    vis = torch.linspace(0.5, 2.0, n)
    i, j = (3, 5) if n == 7 else (0, 1)
    faults = [Friction(coulomb=0.0, viscous=vis.tolist()), MassFault(links=(model.link_names[-1],), factor=2.0, onset=0.5),
              NonlinearFault(joints=(i + 1, j + 1), onset=1.0)]

    def net():
        return RNNCompensator(n, n, 20, batch=1, beta=0.5, generator=torch.Generator().manual_seed(3))

    res = simulate(model, ComputedTorquePD(model, DT, kp, kd), ref, steps, 1, FaultSet(faults, 1, robot=model), net(),
                   record=("theta",))
    want = plain_rollout(model, kp, kd, ref, steps, net(),
                         PlainFaults(viscous=vis, mass=(model.n_links - 1, 2.0, 0.5), nonlinear=(i, j, 1.0, 1.0)))
    err = (res.signals["theta"][:, 0] - want["theta"]).abs().max()
    assert err < 1e-10, err
    assert (res.final_state.theta[0] - want["theta_final"]).abs().max() < 1e-10


def test_every_fault_type_binds_to_joint_and_link_names_and_numbers():
    model = load_mjcf("panda")
    fs = FaultSet([Friction(), MassFault(links=("link7", 3)), NonlinearFault(joints=("joint4", -2)),
                   ActuatorLoss(joints=(-1,)), TorqueBias(joints=("joint2",)), SensorFault(noise_std=1e-3)], 4,
                  robot=model)
    assert fs.n == 7 and fs.n_links == 7
    scale = fs.mass_scale(2.0)
    assert scale.shape == (4, 7) and scale[0].tolist() == [1, 1, 1.5, 1, 1, 1, 1.5]
    assert fs.actuator_gain(0.0)[0].tolist() == [1, 1, 1, 1, 1, 1, 0.5]
    theta = torch.zeros(4, 7)
    assert fs.measure(0.0, 3, theta, torch.arange(4)).shape == (4, 7)
    with pytest.raises(ValueError, match=r"mass.links: link 9 does not exist on panda: number its links 1..7"):
        FaultSet([MassFault(links=(9,))], 1, robot=model)
    with pytest.raises(ValueError, match="panda has no joint named 'knee'"):
        FaultSet([TorqueBias(joints=("knee",))], 1, robot=model)
    with pytest.raises(ValueError, match="per joint, give 7 values"):
        FaultSet([Friction(coulomb=[0.5, 0.5])], 1, robot=model)


def test_the_loop_refuses_parts_built_for_another_robot():
    panda, biped = load_mjcf("panda"), rnnctl.BipedModel.paper()
    ctl = ComputedTorquePD.from_frequency(panda, DT, 20.0)
    ref = GaitTrajectory(tuple(panda.home().tolist()), (0.1,) * 7).table(10, DT)
    with pytest.raises(ValueError, match="build the FaultSet with robot=model"):
        ClosedLoop(panda, ctl, ref, 1, FaultSet([Friction()], 1))  # a biped FaultSet
    with pytest.raises(ValueError, match=r"n_u = n_y = 7"):
        ClosedLoop(panda, ctl, ref, 1, compensator=RNNCompensator(6, 6, 10))
    with pytest.raises(ValueError, match=r"shape \(steps \+ 2, 7\)"):
        ClosedLoop(panda, ctl, GaitTrajectory().table(10, DT), 1)
    with pytest.raises(ValueError, match="the controller's model has 6 joints"):
        ClosedLoop(panda, ComputedTorquePD.from_frequency(biped, DT, 20.0), ref, 1)


TINY = ("sim.steps=200", "sim.progress=false", "sweep.seeds=2")


@pytest.mark.parametrize("robot, faults, n", [("panda", "arm_case2", 7), ("two_link", "two_link_case2", 2)])
def test_the_app_runs_each_shipped_robot_with_figures_sized_by_its_joints(compose_cfg, tmp_path, robot, faults, n):
    cfg = compose_cfg(f"robot={robot}", f"faults={faults}", *TINY, "faults.items.1.onset=0.5",
                      "faults.items.2.onset=0.8")
    run(cfg, tmp_path)
    rows = json.loads((tmp_path / "metrics.json").read_text())["rollouts"]
    assert len(rows) == 3 and all(len(r["mse_per_joint"]) == n for r in rows)
    assert all(not r["diverged"] for r in rows)
    pd = next(r for r in rows if r["controller"] == "pd")
    assert all(r["mse"] < pd["mse"] for r in rows if r["controller"] == "pd_rnn")
    for fig in ("fig6_8_tracking.png", "fig7_9_squared_error.png", "fig10_compensation.png", "posture_filmstrip.png"):
        assert (tmp_path / fig).stat().st_size > 10_000, fig


def test_arm_case2_composes_on_the_panda_with_two_betas(compose_cfg):
    cfg = compose_cfg("experiment=arm_case2")
    assert cfg.robot.name == "panda" and cfg.faults.name == "arm_case2" and cfg.sweep.beta == [0.8, 0.5]
    assert cfg.trajectory.theta0 == cfg.robot.home and len(cfg.trajectory.amplitude) == 7


def test_a_users_mjcf_file_is_a_robot_of_the_app(compose_cfg, tmp_path):
    arm = tmp_path / "arm.xml"
    arm.write_text("""<mujoco model="arm"><worldbody><body name="a"><joint name="j1" axis="0 1 0"/>
      <inertial pos="0.2 0 0" mass="1" diaginertia="0.01 0.01 0.01"/><body name="b" pos="0.4 0 0">
      <joint name="j2" axis="0 1 0"/><inertial pos="0.1 0 0" mass="0.5" diaginertia="0.01 0.01 0.01"/>
      </body></body></worldbody></mujoco>""")
    cfg = compose_cfg("robot=mjcf", f"robot.path={arm}", "faults=none", *TINY)
    assert cfg.trajectory.theta0 is None  # the file's home (qpos0 here) and 0.2 rad on each joint
    run(cfg, tmp_path / "out")
    rows = json.loads((tmp_path / "out" / "metrics.json").read_text())["rollouts"]
    assert len(rows) == 3 and len(rows[0]["mse_per_joint"]) == 2


@pytest.mark.parametrize("overrides, match", [
    (("robot=two_link",), r"faults.items\[1\] \(mass\) on two_link: mass.links: link 4 does not exist"),
    (("robot=panda", "robot.mass_scale=[1,2]"), "robot.mass_scale must have one factor per link of panda"),
    (("robot=panda", "robot.gait_amplitude=[0.1,0.1]"), "trajectory.amplitude has 2 angles; panda has 7 joints"),
    (("robot=mjcf",), "robot.path"),
    (("robot=menagerie",), "robot.name"),
    (("robot=mjcf", "robot.path=/no/such.xml"), "does not exist"),
])
def test_a_config_that_does_not_fit_the_robot_fails_with_one_line(compose_cfg, overrides, match):
    with pytest.raises(Exception, match=match):
        compose_cfg(*overrides)


def test_a_reference_outside_the_joint_ranges_is_refused_before_work(compose_cfg, tmp_path):
    cfg = compose_cfg("robot=panda", "faults=arm_case2", "robot.gait_amplitude=[0,3,0,0,0,0,0]", *TINY)
    with pytest.raises(ConfigError, match=r"joint joint2 to \[0.000, 2.71\d\] rad, outside its range \[-1.763, 1.763\]"):
        run(cfg, tmp_path)
    assert not (tmp_path / "metrics.json").exists()


def test_a_checkpointed_and_resumed_arm_run_equals_the_uninterrupted_one():
    model = load_mjcf("two_link")
    ctl = ComputedTorquePD.from_frequency(model, DT, 20.0)
    traj = GaitTrajectory(tuple(model.home().tolist()), (0.4, 0.5), 1.0)

    def go(**kw):
        net = RNNCompensator(2, 2, 10, batch=2, beta=0.5, generator=[torch.Generator().manual_seed(s) for s in (0, 1)])
        faults = FaultSet([Friction(viscous=[1.0, 0.5]), MassFault(links=("forearm",), factor=2.0, onset=0.3)], 2,
                          robot=model)
        return simulate(model, ctl, traj, 120, 2, faults, net, record=("theta", "y_hat"), **kw)

    saved = {}
    whole = go(checkpoint_every=50, on_checkpoint=lambda k, st: saved.setdefault(k, st))
    resumed = go(start_state=saved[50])
    assert torch.equal(whole.signals["theta"], resumed.signals["theta"])
    assert torch.equal(whole.signals["y_hat"], resumed.signals["y_hat"])
    assert whole.metrics == resumed.metrics


def test_simulate_runs_a_loop_built_already_and_refuses_its_parts_twice():
    model = load_mjcf("two_link")
    ctl = ComputedTorquePD.from_frequency(model, DT, 20.0)
    ref = GaitTrajectory(tuple(model.home().tolist()), (0.4, 0.5), 1.0).table(60, DT)
    faults = FaultSet([Friction()], 2, robot=model)
    loop = ClosedLoop(model, ctl, ref, 2, faults, seeds=[3, 4])
    a = simulate(loop, record=("theta",))
    b = simulate(model, ctl, ref, 60, 2, faults, seeds=[3, 4], record=("theta",))
    assert torch.equal(a.signals["theta"], b.signals["theta"]) and a.signals["theta"].shape == (60, 2, 2)
    with pytest.raises(ValueError, match=r"simulate\(loop\) takes the loop's own parts"):
        simulate(loop, ctl)
    with pytest.raises(ValueError, match="has 60 steps, got steps=10"):
        simulate(loop, steps=10)
    with pytest.raises(TypeError):
        ClosedLoop(model, ctl, ref, 2, faults, None, True)  # use_rnn is keyword-only


def test_the_velocity_bound_stops_a_rollout_at_the_first_step_past_it():
    """A rollout whose |theta(k+1) - theta(k)| / Ts passes velocity_bound is frozen at theta(k)
    and flagged with step k."""
    model = load_mjcf("two_link")
    ctl = ComputedTorquePD.from_frequency(model, DT, 20.0)
    ref = GaitTrajectory(tuple(model.home().tolist()), (0.4, 0.5), 1.0).table(200, DT)
    free = simulate(model, ctl, ref, 200, 1, record=("theta",))
    th = torch.cat((free.signals["theta"][:, 0], free.final_state.theta))  # theta(0..200)
    speed = ((th[1:] - th[:-1]).abs() / DT).max(-1).values  # rad/s over step k
    bound = float(speed.max()) * 0.7
    k_first = int(torch.nonzero(speed > bound)[0])
    res = simulate(model, ctl, ref, 200, 1, velocity_bound=bound, record=("theta",))
    assert res.diverged.tolist() == [True] and res.diverged_step.tolist() == [k_first]
    assert torch.equal(res.final_state.theta[0], th[k_first])  # frozen at theta(k)
    ok = simulate(model, ctl, ref, 200, 1, velocity_bound=float(speed.max()) * 1.01, record=())
    assert not bool(ok.diverged.any())
