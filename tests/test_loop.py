"""The closed loop (rnnctl.sim.loop): ClosedLoop.step by hand against simulate, states, episodes,
per-rollout true robots, fault ends, a sensor fault against the plain reference loop, the
network's inputs, and a step that reads nothing back."""
import pytest
import torch

from rnnctl import (ActuatorLoss, ClosedLoop, ComputedTorquePD, FaultSet, Friction, GaitTrajectory,
                    MassFault, NonlinearFault, RNNCompensator, SensorFault, TorqueBias, simulate)
from tests.common import DT, KD, KP, biped_and_pd, seeded_net


def test_closed_loop_step_by_hand_equals_simulate_and_state_round_trips():
    model, ctl = biped_and_pd()
    B, steps = 3, 120
    ref = GaitTrajectory().table(steps, DT)

    def comp():
        return RNNCompensator(6, 6, 50, batch=B, generator=[torch.Generator().manual_seed(i) for i in range(B)])

    res = simulate(model, ctl, ref, steps, B, FaultSet.paper_case(2, B), comp(), record=("theta", "r"))
    c = comp()
    loop = ClosedLoop(model, ctl, ref, B, FaultSet.paper_case(2, B), c)
    state = loop.init_state()
    c.reset(u_prev=loop.rnn_input_of(state))
    for k in range(steps):
        if k == 60:  # a LoopState survives a state_dict round trip into a fresh one
            saved = state.state_dict()
            state = loop.init_state()
            state.load_state_dict(saved)
        assert torch.equal(state.theta, res.signals["theta"][k])
        state, sig = loop.step(state, k)
        assert torch.equal(sig.r, res.signals["r"][k])
    assert torch.equal(state.theta, res.final_state.theta) and state.k == steps
    bad = {**state.state_dict(), "theta": torch.zeros(2, 6)}
    with pytest.raises(ValueError, match="theta"):
        state.load_state_dict(bad)


def test_one_compensator_runs_two_episodes_starting_clean():
    model, ctl = biped_and_pd()
    c = RNNCompensator(6, 6, 50, generator=torch.Generator().manual_seed(0))
    first = simulate(model, ctl, GaitTrajectory(), 100, 1, FaultSet.paper_case(1, 1), c, record=("y_hat",))
    V_after = c.V.clone()
    second = simulate(model, ctl, GaitTrajectory(), 100, 1, FaultSet.paper_case(1, 1), c, record=("y_hat",))
    # A fresh network holding the learned weights: the second episode equals it bit for bit.
    fresh = RNNCompensator(6, 6, 50, generator=torch.Generator().manual_seed(0))
    fresh.V, fresh.W = V_after.clone(), c.W.clone()
    ref = simulate(model, ctl, GaitTrajectory(), 100, 1, FaultSet.paper_case(1, 1), fresh, record=("y_hat",))
    assert torch.equal(second.signals["y_hat"], ref.signals["y_hat"])
    assert not torch.equal(first.signals["y_hat"], second.signals["y_hat"])  # it kept what it learned


def test_batched_plant_model():
    """A per-rollout true robot (B, ...) parameters: each rollout equals its own single run."""
    model, ctl = biped_and_pd()
    scales = torch.tensor([[1.0] * 6, [1.2, 1, 1, 0.8, 1, 1]])
    plant = model.with_mass_scale(scales)
    both = simulate(model, ctl, GaitTrajectory(), 100, 2, FaultSet.paper_case(2, 2), plant_model=plant,
                    record=("theta",))
    for b in range(2):
        one = simulate(model, ctl, GaitTrajectory(), 100, 1, FaultSet.paper_case(2, 1),
                       plant_model=model.with_mass_scale(scales[b]), record=("theta",))
        assert (one.signals["theta"][:, 0] - both.signals["theta"][:, b]).abs().max() < 1e-12
    assert (both.signals["theta"][:, 0] - both.signals["theta"][:, 1]).abs().max() > 1e-6


def test_fault_end_inside_simulate():
    """A mass fault from 0.1 s to 0.2 s: the rollout matches the fault-free one before, differs
    during, and after the end the robot is nominal again (the dynamics, not the state, match)."""
    model, ctl = biped_and_pd()
    base = simulate(model, ctl, GaitTrajectory(), 80, 1, FaultSet([Friction()], 1), record=("theta",))
    hit = simulate(model, ctl, GaitTrajectory(), 80, 1,
                   FaultSet([Friction(), MassFault(onset=0.1, end=0.2, factor=3.0)], 1), record=("theta",))
    a, b = base.signals["theta"][:, 0], hit.signals["theta"][:, 0]
    assert torch.equal(a[:21], b[:21]) and (a[21] - b[21]).abs().max() > 1e-9
    # After the end: re-simulating from the faulty run's state at k = 45 without faults gives
    # the same next steps (the true robot is nominal again).
    loop = ClosedLoop(model, ctl, GaitTrajectory().table(80, DT), 1,
                      FaultSet([Friction(), MassFault(onset=0.1, end=0.2, factor=3.0)], 1))
    free = ClosedLoop(model, ctl, GaitTrajectory().table(80, DT), 1, FaultSet([Friction()], 1))
    s = loop.init_state()
    for k in range(45):
        s, _ = loop.step(s, k)
    s1, _ = loop.step(s, 45)
    s2, _ = free.step(s, 45)
    assert torch.equal(s1.theta, s2.theta)
    assert torch.equal(s.theta, b[45:46])


def test_sensor_fault_loop_against_a_hand_stepped_one():
    """Bias 0.02 rad on joint 3 from t = 0: the controller acts on theta_m = theta + bias, the
    plant moves theta, the metrics and d use the true error (against the plain reference loop)."""
    from tests.reference_loop import PlainFaults, plain_rollout

    model, ctl = biped_and_pd()
    steps = 4
    ref = GaitTrajectory().table(steps, DT)
    faults = FaultSet([Friction(), SensorFault(joints=(3,), bias=0.02, onset=0.0)], 1)
    mk = lambda: RNNCompensator(6, 6, 50, beta=0.6, generator=torch.Generator().manual_seed(3))  # noqa: E731
    res = simulate(model, ctl, ref, steps, 1, faults, mk(), record=("theta", "theta_meas", "e", "r", "d", "tau0"))
    bias = torch.tensor([0, 0, 0.02, 0, 0, 0])
    want = plain_rollout(model, KP, KD, ref, steps, mk(), PlainFaults(coulomb=0.5, viscous=2.0, sensor_bias=bias))
    for name, rtol, atol in (("theta", 0, 1e-13), ("theta_meas", 0, 1e-13), ("e", 0, 1e-13), ("tau0", 1e-11, 1e-9),
                             ("r", 0, 1e-13), ("d", 0, 1e-13)):
        got = res.signals[name][:, 0]
        assert torch.allclose(got, want[name], rtol=rtol, atol=atol), (name, (got - want[name]).abs().max())


@pytest.mark.parametrize("kw", [dict(rnn_input="error"), dict(train_w=True)], ids=["rnn_input=error", "train_w"])
def test_the_loop_feeds_the_network_its_input_and_r(kw):
    """Replay: a second network fed the recorded u(k) and r(k) reproduces the loop's yhat(k)
    bit for bit (with train_w, W moves the same way too)."""
    model, ctl = biped_and_pd()
    B, steps = 2, 60
    net_kw = dict(train_w=True, lr_w=1e-3) if kw.get("train_w") else {}
    mk = lambda: RNNCompensator(6, 6, 50, batch=B, generator=[torch.Generator().manual_seed(i) for i in range(B)],  # noqa: E731
                                **net_kw)
    a = mk()
    res = simulate(model, ctl, GaitTrajectory(), steps, B, FaultSet.paper_case(2, B), a,
                   rnn_input=kw.get("rnn_input", "theta"), record=("theta", "e", "y_hat", "r"))
    u = res.signals["e"] if kw.get("rnn_input") == "error" else res.signals["theta"]
    b = mk()
    b.reset(u_prev=u[0])
    for k in range(steps):
        assert torch.equal(b(u[k]), res.signals["y_hat"][k]), k
        b.adapt(res.signals["r"][k])
    assert torch.equal(a.V, b.V) and torch.equal(a.W, b.W)
    if kw.get("train_w"):
        assert not torch.equal(a.W, mk().W)


def test_the_step_reads_nothing_back_from_its_tensors(monkeypatch):
    """ClosedLoop.step is plain tensor operations: no bool(), .item() or .tolist() on a tensor
    (a host sync on a GPU), whatever faults act, with the compensator and a diverging rollout."""
    model, ctl = biped_and_pd()
    B, steps = 3, 40
    faults = FaultSet([Friction(), MassFault(onset=0.05), NonlinearFault(onset=0.1), ActuatorLoss(onset=0.02),
                       TorqueBias(onset=0.03), SensorFault(onset=0.04, noise_std=1e-4, bias=1e-3)], B)
    net = RNNCompensator(6, 6, 50, batch=B, generator=[torch.Generator().manual_seed(i) for i in range(B)])
    net.V[2] = 50.0 * (2 * torch.rand(6, 50, generator=torch.Generator().manual_seed(0)) - 1)  # diverges
    loop = ClosedLoop(model, ctl, GaitTrajectory().table(steps, DT), B, faults, net, need_d=True)
    state = loop.init_state()
    net.reset(u_prev=loop.rnn_input_of(state))
    for k in range(steps):
        loop.phase(k)  # the per-interval terms are built outside the step's hot path (once each)

    def refuse(*a, **kw):
        raise AssertionError("a host sync inside ClosedLoop.step")

    with monkeypatch.context() as mp:
        for name in ("__bool__", "item", "tolist", "__float__", "__int__"):
            mp.setattr(torch.Tensor, name, refuse)
        for k in range(steps):
            state, _ = loop.step(state, k)
    assert not bool(state.alive[2]) and bool(state.alive[:2].all())


def test_a_selected_loop_runs_its_rollouts_as_the_whole_batch_runs_them():
    """ClosedLoop.select (what the scan's chunks are made of): per-rollout gains, fault
    parameters and onsets, noise, RNN switches, betas and networks follow the rollouts picked,
    repeats included; shared settings stay shared."""
    model, _ = biped_and_pd()
    B, steps = 5, 150
    f64 = {"dtype": torch.float64}
    kp = torch.tensor([KP, 0.9 * KP, KP, 1.1 * KP, KP], **f64)
    ctl = ComputedTorquePD(model, DT, kp, KD)
    faults = FaultSet([Friction(coulomb=[0.5, 0.4, 0.3, 0.5, 0.6, 0.2]),
                       MassFault(onset=torch.tensor([0.2, 0.3, 0.25, 0.4, 0.2], **f64),
                                 factor=torch.tensor([1.5, 1.2, 2.0, 1.5, 1.1], **f64)),
                       NonlinearFault(onset=0.5),
                       SensorFault(noise_std=torch.tensor([1e-3, 0.0, 2e-3, 0.0, 1e-3], **f64))], B)
    net = seeded_net(B, 6, 6, 50, init="zero_output", beta=torch.tensor([0.5, 0.5, 0.4, 0.3, 0.2], **f64))
    ref = GaitTrajectory().table(steps, DT)
    loop = ClosedLoop(model, ctl, ref, B, faults, net, use_rnn=torch.tensor([False, True, True, True, True]),
                      seeds=[7, 8, 9, 10, 11])
    idx = [3, 1, 1, 4]
    part = loop.select(idx)  # before the run: it copies the networks as they are now
    assert part.batch == 4 and part.seeds.tolist() == [10, 8, 8, 11] and part.rnn_on.tolist() == [True] * 4
    assert part.controller.kp.tolist() == kp[idx].tolist() and part.controller.kd is ctl.kd  # shared gain kept
    assert torch.equal(part.compensator.beta, net.beta[idx])
    whole = simulate(loop, record=("theta", "tauc", "alpha"))
    sel = simulate(part, record=("theta", "tauc", "alpha"))
    # Equal to rounding, not bit for bit: torch's vectorized kernels take the last elements of
    # a batch through a scalar tail (other libm calls), so a row's last ulp may depend on where
    # it sits (measured: 1e-16 rad, 2e-12 N m). A wrong selection is off by 1e-3 rad or more.
    for name, tol in (("theta", 1e-13), ("tauc", 1e-9), ("alpha", 1e-13)):
        assert (sel.signals[name] - whole.signals[name][:, idx]).abs().max() <= tol, name
    assert [m["mse"] for m in sel.metrics] == pytest.approx([whole.metrics[i]["mse"] for i in idx], rel=1e-10)
    with pytest.raises(ValueError, match="index must name rollouts 0..4"):
        loop.select([5])
    with pytest.raises(ValueError, match="index must name rollouts"):
        loop.faults.select([])
