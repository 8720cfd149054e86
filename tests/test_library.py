"""rnnctl as a library: the compensator's contract with a caller, the loop's pieces, faults and
gains that can be shared, and a package without import cycles."""
import ast
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

import rnnctl
from rnnctl import (ActuatorLoss, BipedModel, ClosedLoop, ComputedTorquePD, FaultSet, FileTrajectory, Friction,
                    GaitTrajectory, LoopState, MassFault, NonlinearFault, RNNCompensator, SensorFault, TorqueBias,
                    filtered_error, gains_from_frequency, simulate)
from rnnctl.sim.faults import counter_normal, id_salt

DT = 0.005
KP, KD = gains_from_frequency(20.0, 1.0, DT)


def net(B=1, U=2, Y=3, H=7, **kw):
    return RNNCompensator(U, Y, H, batch=B, init="paper", generator=[torch.Generator().manual_seed(i) for i in range(B)],
                          **kw)


# ------------------------------------------------------------------ the compensator's contract
def test_forward_returns_a_tensor_the_caller_owns():
    a, b = net(), net()
    u = torch.randn(1, 2, generator=torch.Generator().manual_seed(0))
    ya, yb = a(u), b(u)
    ya.clamp_(min=1e9)  # the caller scribbles on its result ...
    assert torch.equal(a.y_last, yb) and torch.equal(a(u), b(u))  # ... the network's history is intact


def test_histories_are_detached_and_no_graph_grows():
    m = net()
    u = torch.zeros(1, 2, requires_grad=True)
    for _ in range(30):
        y = m(u)
        m.adapt(0.01 * torch.ones(1, 3))
    assert not m.u_last.requires_grad and not m.y_last.requires_grad and not m.y_last2.requires_grad

    def nodes(t):
        seen, todo = set(), [t.grad_fn]
        while todo:
            f = todo.pop()
            if f is None or f in seen:
                continue
            seen.add(f)
            todo += [g for g, _ in f.next_functions]
        return len(seen)

    n5 = nodes(y)
    for _ in range(50):
        y = m(u)
        m.adapt(0.01 * torch.ones(1, 3))
    assert nodes(y) == n5  # one step's graph, however long the run


def test_a_graph_through_yhat_survives_adapt():
    """Learning something upstream of u through yhat: backward after adapt must work and give
    the gradient of the step that built the graph."""
    m = net(B=2)
    w = torch.tensor([0.3, -0.2], requires_grad=True)  # an upstream parameter
    u = torch.ones(2, 2) * w
    y = m(u)
    V0, W0, x0 = m.V.clone(), m.W.clone(), m.x_last.clone()
    m.adapt(0.1 * torch.ones(2, 3))
    assert not torch.equal(m.V, V0)
    y.sum().backward()  # raised "modified by an inplace operation" when adapt wrote V in place

    def f(w):
        x = torch.cat((torch.ones(2, 2) * w, x0[:, 2:]), -1)
        return torch.einsum("byh,bh->by", V0, torch.sigmoid(m.lam * torch.einsum("bhx,bx->bh", W0, x))).sum()

    g = torch.func.grad(f)(w.detach())  # the same step's network, rebuilt from its saved weights
    assert torch.allclose(w.grad, g, rtol=1e-12, atol=1e-14)


def test_weights_are_buffers_not_parameters():
    class Parent(nn.Module):
        def __init__(self):
            super().__init__()
            self.head = nn.Linear(3, 3, dtype=torch.float64)
            self.comp = net()

    p = Parent()
    assert {n for n, _ in p.named_parameters()} == {"head.weight", "head.bias"}
    assert {"comp.V", "comp.W"} <= set(p.state_dict())
    p.requires_grad_(True)
    p.comp(torch.zeros(1, 2))
    p.comp.adapt(torch.ones(1, 3))  # broke when V was a Parameter that requires_grad_ switched on
    assert not p.comp.V.requires_grad


def test_adapt_needs_a_forward_first():
    m = net()
    with pytest.raises(RuntimeError, match="forward first"):
        m.adapt(torch.ones(1, 3))
    m(torch.zeros(1, 2))
    m.adapt(torch.ones(1, 3))
    with pytest.raises(RuntimeError, match="forward first"):
        m.adapt(torch.ones(1, 3))
    m(torch.zeros(1, 2))
    state = m.state_dict()  # between a forward and its adapt
    other = net()
    other.load_state_dict(state)
    other.adapt(torch.ones(1, 3))  # the pending forward travels with the state
    m.reset()
    with pytest.raises(RuntimeError, match="forward first"):
        m.adapt(torch.ones(1, 3))


def test_wrong_dtype_or_device_is_a_clear_error():
    m = net()
    with pytest.raises(ValueError, match=r"u is torch.float32 on cpu; this network is torch.float64 on cpu"):
        m(torch.zeros(1, 2, dtype=torch.float32))
    m(torch.zeros(1, 2))
    with pytest.raises(ValueError, match="r is torch.float32"):
        m.adapt(torch.zeros(1, 3, dtype=torch.float32))
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="cuda"):
            m(torch.zeros(1, 2, device="cuda"))


def test_unbatched_use_and_the_sensitivity_copy():
    a, b = net(), net()
    u = torch.tensor([0.2, -0.4])
    y = a(u)
    assert y.shape == (3,) and torch.equal(y, b(u[None])[0])
    assert a.adapt(torch.ones(3)).shape == () and a.grad_V(torch.ones(3)).shape == (3, 7)
    b.adapt(torch.ones(1, 3))
    P = a.sensitivity()
    assert torch.equal(P, a.dy_dV) and P.data_ptr() != a.dy_dV.data_ptr()
    for _ in range(3):
        a(u)
        a.adapt(torch.ones(3))
    assert not torch.equal(P, a.dy_dV)  # the copy stays as it was
    with pytest.raises(ValueError, match=r"\(batch, 2\) = \(2, 2\), got \(2,\)"):
        net(B=2)(u)


def test_select_keeps_a_subset_of_the_batch_exactly():
    B, T = 5, 12
    g = torch.Generator().manual_seed(1)
    us, rs = torch.randn(T, B, 2, generator=g), 0.1 * torch.randn(T, B, 3, generator=g)
    full = net(B=B, beta=torch.linspace(0.2, 0.9, B))
    for k in range(6):
        full(us[k])
        full.adapt(rs[k])
    keep = [3, 0]
    sub = full.select(keep)
    sub_mask = full.select(torch.tensor([True, False, False, True, False]))
    assert sub.batch == 2 and sub_mask.batch == 2 and torch.equal(sub.beta, full.beta[keep])
    # Batched kernels round differently at another batch size: 1e-12, as batch-equals-singles.
    for k in range(6, T):
        y_full = full(us[k])
        assert torch.allclose(sub(us[k, keep]), y_full[keep], rtol=0, atol=1e-12)
        assert torch.allclose(sub.adapt(rs[k, keep]), full.adapt(rs[k])[keep], rtol=1e-12, atol=0)
    assert torch.allclose(sub.V, full.V[keep], rtol=0, atol=1e-12)
    assert torch.equal(sub.guard_count, full.guard_count[keep])
    assert full.batch == B  # the original is untouched
    with pytest.raises(ValueError, match="index"):
        full.select([])


def test_filtered_error_is_eq15():
    g = torch.Generator().manual_seed(2)
    e_next, e, e_prev = (torch.randn(4, 6, generator=g) for _ in range(3))
    want = e_next + (KP + KD - 2) * e + (1 - KD) * e_prev
    assert torch.equal(filtered_error(e_next, e, e_prev, KP, KD), want)
    ctl = ComputedTorquePD(BipedModel.paper(), DT, KP, KD)
    assert torch.equal(ctl.filtered_error(e_next, e, e_prev), want)


# ---------------------------------------------------------------------------- the loop
def test_closed_loop_step_by_hand_equals_simulate_and_state_round_trips():
    model = BipedModel.paper()
    ctl = ComputedTorquePD(model, DT, KP, KD)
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
    model = BipedModel.paper()
    ctl = ComputedTorquePD(model, DT, KP, KD)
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


# --------------------------------------------------------------------------- faults
def test_binding_a_fault_does_not_change_it():
    f = Friction(coulomb=torch.tensor([0.5]))
    one = FaultSet([f], 1)
    FaultSet([Friction()], 8)
    eight = FaultSet([f, MassFault()], 1)
    thd = torch.ones(1, 6)
    assert one.external_torque(0.0, thd, thd, None).shape == (1, 6)
    assert not hasattr(f, "_B") and eight.faults[0] is not f


def test_two_sensor_faults_draw_different_noise():
    a, b = SensorFault(joints=(3,), noise_std=1e-3), SensorFault(joints=(3,), noise_std=1e-3)
    fs = FaultSet([a, b], 2)
    s0, s1 = fs.faults[0]._salt, fs.faults[1]._salt
    assert s0 != s1 and s0 == id_salt(a)
    seeds = torch.tensor([0, 1])
    n0, n1 = counter_normal(seeds, 5, 6, salt=s0), counter_normal(seeds, 5, 6, salt=s1)
    assert (n0 - n1).abs().min() > 0
    # Adding a fault of another type does not change the sensor's stream.
    fs2 = FaultSet([Friction(), a], 2)
    assert fs2.faults[1]._salt == s0


def test_actuator_loss_and_torque_bias_have_the_right_size_and_sign():
    fs = FaultSet([ActuatorLoss(joints=(2, 4), effectiveness=0.3, onset=0.0), TorqueBias(joints=(5,), bias=4.0)], 1)
    assert fs.actuator_gain(0.1)[0].tolist() == pytest.approx([1, 0.3, 1, 0.3, 1, 1], abs=1e-15)
    tb = fs.external_torque(0.1, torch.zeros(1, 6), torch.zeros(1, 6), None)
    assert tb.tolist() == [[0, 0, 0, 0, 4.0, 0]]  # N m, added to D + F: it opposes the actuators
    # In the loop: the applied torque is the gain times the command, so at the first step
    # (robot at rest) theta(1) moves by Ts^2 M^-1 (gain tau - C thd - G - bias).
    model = BipedModel.paper()
    ctl = ComputedTorquePD(model, DT, KP, KD)
    res = simulate(model, ctl, GaitTrajectory(), 2, 1, fs, record=("theta", "tau0"))
    th0, tau0 = res.signals["theta"][0], res.signals["tau0"][0]
    gain = fs.actuator_gain(0.0)
    M = model.mass_matrix(th0)
    rhs = gain * tau0 - model.gravity(th0) - torch.tensor([[0, 0, 0, 0, 4.0, 0]])
    want = th0 + DT**2 * torch.linalg.solve(M, rhs)
    assert torch.allclose(res.signals["theta"][1], want, rtol=0, atol=1e-13)


def test_sensor_bias_value():
    fs = FaultSet([SensorFault(joints=(2,), bias=0.01, onset=0.0)], 1)
    th = torch.full((1, 6), 0.3)
    out = fs.measure(0.0, 0, th, torch.zeros(1, dtype=torch.int64))
    assert (out - th)[0].tolist() == pytest.approx([0, 0.01, 0, 0, 0, 0], abs=1e-16)


def test_negative_friction_is_rejected():
    with pytest.raises(ValueError, match="coulomb must be >= 0"):
        FaultSet([Friction(coulomb=-1.0)], 1)


# ---------------------------------------------------------------------------- gains
def test_per_rollout_and_per_joint_gains():
    model = BipedModel.paper()
    B = 3
    g = torch.Generator().manual_seed(5)
    th, th_prev = model_state(B, g), model_state(B, g)
    e, e_prev = 0.01 * torch.randn(B, 6, generator=g), 0.01 * torch.randn(B, 6, generator=g)
    ref = GaitTrajectory().table(3, DT)
    kp_j = torch.tensor([[KP, 2 * KP, KP, 3 * KP, KP, KP]])  # (1, 6): per joint, shared by the batch
    tau0, _ = ComputedTorquePD(model, DT, kp_j, KD).torques(th, th_prev, ref[2], ref[1], ref[0], e, e_prev)
    thd = (th - th_prev) / DT
    incr = ref[2] - 2 * ref[1] + ref[0] + kp_j * e + KD * (e - e_prev)  # Eq. 13, joint by joint
    want = (model.mass_matrix(th) @ incr[..., None])[..., 0] / DT**2 + model.coriolis(th, thd) + model.gravity(th)
    assert torch.allclose(tau0, want, rtol=1e-13, atol=1e-9)
    # In the loop: (1, 6) gains all equal to KP are the scalar KP; (B, 6) rows equal to kp_b
    # are the per-rollout (B,) gains kp_b; each per-rollout gain is its own single run.
    kp_b = torch.tensor([KP, 2 * KP, 3 * KP])

    def run(kp, B=B):
        return simulate(model, ComputedTorquePD(model, DT, kp, KD), GaitTrajectory(), 80, B,
                        FaultSet.paper_case(1, B), record=("e",)).signals["e"]

    assert torch.equal(run(torch.full((1, 6), KP)), run(KP))
    assert torch.equal(run(kp_b[:, None].expand(B, 6).clone()), run(kp_b))
    per_roll = run(kp_b)
    for b in range(B):
        assert (run(float(kp_b[b]), B=1)[:, 0] - per_roll[:, b]).abs().max() < 1e-13
    assert not torch.equal(run(kp_j), run(KP))
    # A (6,) gain is per rollout: refused at B = 1 and B = 3, with the fix named.
    for B_bad in (1, 3):
        with pytest.raises(ValueError, match=r"per-joint gains pass shape \(1, 6\)"):
            simulate(model, ComputedTorquePD(model, DT, kp_j[0], KD), GaitTrajectory(), 5, B_bad)
    with pytest.raises(ValueError, match="kp must be a float"):
        ComputedTorquePD(model, DT, torch.ones(2, 3, 6) * KP, KD)


def model_state(B, g):
    return torch.tensor([0.37, -1.0, 0.75, -0.15, 0.56, 3.85]) + 0.05 * torch.randn(B, 6, generator=g)


# -------------------------------------------------------------------------- the package
def test_no_import_cycle_inside_rnnctl():
    root = Path(rnnctl.__file__).parent
    mods = {p.stem: p for p in root.glob("*.py")}
    graph = {}
    for m, p in mods.items():
        deps = set()
        for n in ast.parse(p.read_text()).body:
            if isinstance(n, ast.ImportFrom) and n.level == 1:
                deps |= {n.module.split(".")[0]} if n.module else {a.name for a in n.names}
        graph[m] = deps & set(mods)

    def reach(start):
        seen, todo = set(), list(graph[start])
        while todo:
            d = todo.pop()
            if d not in seen:
                seen.add(d)
                todo += graph[d]
        return seen

    assert [m for m in graph if m != "__init__" and m in reach(m)] == []


def test_file_trajectory_values_equal_numpy_interpolation(tmp_path):
    t = np.array([0.0, 0.013, 0.05, 0.2, 0.41])
    q = np.random.default_rng(0).normal(size=(5, 6))
    f = tmp_path / "traj.csv"
    np.savetxt(f, np.column_stack((t, q)), delimiter=",", header="t,q1,q2,q3,q4,q5,q6")
    table = FileTrajectory(str(f)).table(60, DT)
    ts = np.arange(-1, 61) * DT
    ts[0] = 0.0
    want = np.stack([np.interp(ts, t, q[:, j]) for j in range(6)], -1)
    assert np.abs(table.numpy() - want).max() < 1e-15


def test_batched_plant_model():
    """A per-rollout true robot (B, ...) parameters: each rollout equals its own single run."""
    model = BipedModel.paper()
    ctl = ComputedTorquePD(model, DT, KP, KD)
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
    model = BipedModel.paper()
    ctl = ComputedTorquePD(model, DT, KP, KD)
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


def test_recovery_times_against_a_hand_computation():
    from rnnctl.sim.metrics import TrackingMetrics

    dt = 0.01
    onsets = torch.tensor([[0.05, 0.12], [0.05, math.inf]])
    m = TrackingMetrics(onsets, dt, 0.2, 20, recovery_tol=0.1)
    # max |e| per sample at t = 0.01 .. 0.20; rollout 0: out of tolerance at 0.06, 0.07 then
    # fine (recovers: last bad 0.07 -> 0.07 + dt - 0.05 = 0.03 s); after 0.12 bad to the end
    # (None). Rollout 1: never out of tolerance after 0.05 (0.0).
    bad0 = {0.06, 0.07, 0.12, 0.13, 0.14, 0.15, 0.16, 0.17, 0.18, 0.19, 0.20}
    for k in range(1, 21):
        t = round(k * dt, 10)
        e = torch.zeros(2, 6)
        e[0, 2] = 0.5 if t in bad0 else 0.01
        e[1, 0] = 0.05
        m.update(t, e)
    r = m.results(torch.tensor([False, False]))
    assert r[0]["recovery_time"][0] == pytest.approx(0.03, abs=1e-12) and r[0]["recovery_time"][1] is None
    assert r[1]["recovery_time"] == [0.0]


# ----------------------------------------------------------- the loop against hand-stepped ones
def _model_ctl():
    model = BipedModel.paper()
    return model, ComputedTorquePD(model, DT, KP, KD)


def test_sensor_fault_loop_against_a_hand_stepped_one():
    """Bias 0.02 rad on joint 3 from t = 0: the controller acts on theta_m = theta + bias, the
    plant moves theta, the metrics and d use the true error."""
    model, ctl = _model_ctl()
    steps = 4
    ref = GaitTrajectory().table(steps, DT)
    faults = FaultSet([Friction(), SensorFault(joints=(3,), bias=0.02, onset=0.0)], 1)
    mk = lambda: RNNCompensator(6, 6, 50, beta=0.6, generator=torch.Generator().manual_seed(3))  # noqa: E731
    res = simulate(model, ctl, ref, steps, 1, faults, mk(), record=("theta", "theta_meas", "e", "r", "d", "tau0"))
    bias = torch.tensor([[0, 0, 0.02, 0, 0, 0]])
    net = mk()
    th_prev = th = ref[1][None].clone()
    thm_prev = thm = th + bias
    e_prev = e = ref[1] - thm
    et_prev = et = ref[1] - th
    net.reset(u_prev=thm)
    for k in range(steps):
        for name, want in (("theta", th), ("theta_meas", thm), ("e", et), ):
            assert torch.allclose(res.signals[name][k], want, rtol=0, atol=1e-13), (k, name)
        y = net(thm)
        thd_m, thd = (thm - thm_prev) / DT, (th - th_prev) / DT
        Mn = model.mass_matrix(thm)
        a = ref[k + 2] - 2 * ref[k + 1] + ref[k] + KP * e + KD * (e - e_prev)
        tau0 = (Mn @ a[..., None])[..., 0] / DT**2 + model.coriolis(thm, thd_m) + model.gravity(thm)
        tau = tau0 + (Mn @ y[..., None])[..., 0] / DT**2
        D = 0.5 * torch.sign(thd) + 2 * thd
        acc = torch.linalg.solve(model.mass_matrix(th), tau - model.coriolis(th, thd) - model.gravity(th) - D)
        th_next = 2 * th - th_prev + DT**2 * acc
        thm_next = th_next + bias
        e_next, et_next = ref[k + 2] - thm_next, ref[k + 2] - th_next
        r = e_next + (KP + KD - 2) * e + (1 - KD) * e_prev
        d = y + et_next + (KP + KD - 2) * et + (1 - KD) * et_prev
        assert torch.allclose(res.signals["tau0"][k], tau0, rtol=1e-11, atol=1e-9), k
        assert torch.allclose(res.signals["r"][k], r, rtol=0, atol=1e-13), k
        assert torch.allclose(res.signals["d"][k], d, rtol=0, atol=1e-13), k
        net.adapt(r)
        th_prev, th, thm_prev, thm = th, th_next, thm, thm_next
        e_prev, e, et_prev, et = e, e_next, et, et_next


@pytest.mark.parametrize("kw", [dict(rnn_input="error"), dict(train_w=True)], ids=["rnn_input=error", "train_w"])
def test_the_loop_feeds_the_network_its_input_and_r(kw):
    """Replay: a second network fed the recorded u(k) and r(k) reproduces the loop's yhat(k)
    bit for bit (with train_w, W moves the same way too)."""
    model, ctl = _model_ctl()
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


def test_fig11_takes_the_first_20_steps_whatever_the_recording_stride():
    from rnnctl.experiments.plots import first_steps

    model, ctl = _model_ctl()
    for every, want in ((1, list(range(1, 21))), (3, [1, 2, 3, 4, 5, 6])):  # samples k = 3, 6, ..., 18
        res = simulate(model, ctl, GaitTrajectory(), 60, 1, record=("e",), record_every=every)
        idx = first_steps(res, 20)
        assert idx == want, every
        assert [round(float(res.times[i]) / DT) for i in idx] == [i * every for i in want]


def test_the_step_reads_nothing_back_from_its_tensors(monkeypatch):
    """ClosedLoop.step is plain tensor operations: no bool(), .item() or .tolist() on a tensor
    (a host sync on a GPU), whatever faults act, with the compensator and a diverging rollout."""
    model, ctl = _model_ctl()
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
