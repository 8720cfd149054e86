"""The closed loop: ordering, physics identities, faults, batching, divergence, paper cases."""
import math

import pytest
import torch

from rnnctl.robots.biped import BipedModel
from rnnctl.control.compensator import RNNCompensator
from rnnctl.control.controller import ComputedTorquePD, check_jury, gains_from_frequency
from rnnctl.sim.faults import (ActuatorLoss, FaultSet, Friction, MassFault, NonlinearFault, SensorFault,
                           TorqueBias, counter_normal, make_fault)
from rnnctl.sim.rollout import simulate
from rnnctl.sim.trajectory import GaitTrajectory, HoldTrajectory

DT = 0.005
KP, KD = gains_from_frequency(20.0, 1.0, DT)


@pytest.fixture(scope="module")
def model():
    return BipedModel.paper()


@pytest.fixture(scope="module")
def ctl(model):
    return ComputedTorquePD(model, DT, KP, KD)


def rnn(B, beta=0.8, init="zero_output", seeds=None, **kw):
    seeds = range(B) if seeds is None else seeds
    return RNNCompensator(6, 6, 50, batch=B, beta=beta, init=init,
                          generator=[torch.Generator().manual_seed(s) for s in seeds], **kw)


def test_gains_and_jury(model):
    kp, kd = gains_from_frequency(20.0, 1.0, DT)
    # Both closed-loop poles at exp(-omega_n Ts) (critical damping).
    z = math.exp(-20.0 * DT)
    assert kp + kd - 2 == pytest.approx(-2 * z, abs=1e-15) and 1 - kd == pytest.approx(z * z, abs=1e-15)
    for bad in [(0.0, 0.5), (0.5, 2.0), (2.0, 1.0), (-1, 0.1)]:
        with pytest.raises(ValueError, match="KP > 0, 0 < KD < 2 and KP \\+ 2 KD < 4"):
            ComputedTorquePD(model, DT, *bad)
    check_jury(torch.tensor([0.1, 0.2]), torch.tensor([0.5, 1.0]))


def test_hand_stepped_three_steps(model, ctl):
    """simulate() against the plain reference loop for 3 steps (PD + RNN, friction and F)."""
    from tests.reference_loop import PlainFaults, plain_rollout

    traj = GaitTrajectory()
    faults = FaultSet([Friction(), NonlinearFault(onset=0.0, magnitude=50.0)], 1)
    res = simulate(model, ctl, traj, 3, 1, faults, rnn(1, beta=0.7))
    want = plain_rollout(model, KP, KD, traj.table(3, DT), 3, rnn(1, beta=0.7),
                         PlainFaults(coulomb=0.5, viscous=2.0, nonlinear=(3, 4, 50.0, 0.0)))
    for name in ("theta", "tau0", "tauc", "y_hat", "r"):
        got = res.signals[name][:, 0]
        assert torch.allclose(got, want[name], rtol=1e-11, atol=1e-12), (name, (got - want[name]).abs().max())
    assert torch.allclose(res.signals["alpha"][:, 0], want["alpha"], rtol=1e-12, atol=0)
    # r(0) = 0 (at rest sign(0) = 0, so d(0) = 0); by k = 2 the RNN compensates.
    assert (res.signals["y_hat"][2].abs() > 0).all(), "the RNN must have started to compensate"


def test_r_equals_d_minus_yhat_when_nominal_is_exact(model, ctl):
    B = 2
    faults = FaultSet([Friction(), NonlinearFault(onset=0.0, magnitude=20.0)], B)
    res = simulate(model, ctl, GaitTrajectory(), 200, B, faults, rnn(B), use_rnn=torch.tensor([False, True]))
    th = res.signals["theta"]  # (T, B, 6)
    th_prev = torch.cat((th[:1], th[:-1]))
    thd = (th - th_prev) / DT
    T = th.shape[0]
    M = model.mass_matrix(th.reshape(-1, 6)).reshape(T, B, 6, 6)
    D = 0.5 * torch.sign(thd) + 2 * thd
    f = torch.zeros_like(th)
    f[..., 3] = 0.6 * th[..., 3] ** 2 * thd[..., 4] ** 2
    f[..., 4] = 0.5 * thd[..., 3] * th[..., 4]
    F = 20.0 * (M @ f[..., None])[..., 0]
    d = DT**2 * torch.linalg.solve(M, D + F)
    # d is O(1e-4) rad per step; agreement to rounding.
    assert (res.signals["d"] - d).abs().max() < 1e-13
    assert (res.signals["r"] - (d - res.signals["y_hat"])).abs().max() < 1e-13
    assert (res.signals["y_hat"][:, 1] != 0).any() and (res.signals["tauc"][:, 1] != 0).any()
    assert (res.signals["tauc"][:, 0] == 0).all()  # the PD rollout's network never acts


FAULTS_AT = [
    MassFault(onset=0.3),
    NonlinearFault(onset=0.3, magnitude=50.0),
    ActuatorLoss(onset=0.3, joints=(2, 4), effectiveness=0.3),
    TorqueBias(onset=0.3, joints=(4,), bias=5.0),
]


@pytest.mark.parametrize("fault", FAULTS_AT, ids=lambda f: f.kind)
def test_each_fault_acts_exactly_from_its_onset(model, ctl, fault):
    k_on = 60  # 0.3 s / 5 ms
    base = simulate(model, ctl, GaitTrajectory(), 100, 1, FaultSet([Friction()], 1))
    hit = simulate(model, ctl, GaitTrajectory(), 100, 1, FaultSet([Friction(), fault], 1))
    th0, th1 = base.signals["theta"][:, 0], hit.signals["theta"][:, 0]
    # theta(k) for k <= k_on is made before the fault acts; theta(k_on + 1) feels it.
    assert torch.equal(th0[: k_on + 1], th1[: k_on + 1])
    assert (th0[k_on + 1] - th1[k_on + 1]).abs().max() > 1e-12


def test_sensor_fault_acts_from_onset_and_noise_is_per_rollout(model, ctl):
    sf = SensorFault(onset=0.3, bias=0.01, noise_std=1e-3, joints=(3,))
    res = simulate(model, ctl, GaitTrajectory(), 100, 2, FaultSet([sf], 2), seeds=[5, 9],
                   record=("theta", "theta_meas"))
    diff = res.signals["theta_meas"] - res.signals["theta"]
    assert (diff[:60] == 0).all() and (diff[60:, :, 2] != 0).all()
    assert (diff[60:, :, [0, 1, 3, 4, 5]] == 0).all()
    assert (diff[60:, 0, 2] - diff[60:, 1, 2]).abs().max() > 0  # different seeds, different noise
    z = counter_normal(torch.arange(4000), 3, 6)
    assert abs(z.mean()) < 0.03 and abs(z.std() - 1) < 0.03
    assert torch.equal(counter_normal(torch.tensor([7]), 3, 6), counter_normal(torch.tensor([1, 7]), 3, 6)[1:])


def test_fault_end_and_composition(model, ctl):
    fs = FaultSet([MassFault(onset=0.1, end=0.2, factor=2.0), MassFault(links=(4,), onset=0.15, factor=1.5)], 1)
    assert fs.mass_scale(0.05) is None  # no mass fault acts yet: the nominal robot
    assert fs.mass_scale(0.17).tolist() == [[1, 2, 1, 3, 1, 1]]
    assert fs.mass_scale(0.25).tolist() == [[1, 1, 1, 1.5, 1, 1]]
    with pytest.raises(ValueError, match="unknown fault type"):
        make_fault("gremlin")
    with pytest.raises(ValueError, match="1..6"):
        FaultSet([MassFault(links=(7,))], 1)
    with pytest.raises(ValueError, match="no parameter"):
        make_fault("mass", factr=2.0)


def _rollouts(model, ctl, B, idx, steps=150):
    """Heterogeneous rollouts: per-rollout beta, fault magnitude, onset, seeds, PD or PD+RNN."""
    betas = torch.tensor([0.2, 0.5, 0.8, 0.3, 0.6, 0.7])[idx]
    onset = torch.tensor([0.2, 0.3, 0.25, 0.4, 0.1, 0.35])[idx]
    factor = torch.tensor([1.5, 2.0, 1.2, 1.8, 1.5, 1.1])[idx]
    use = torch.tensor([True, True, False, True, False, True])[idx]
    seeds = torch.tensor([3, 1, 4, 1, 5, 9])[idx]
    fs = FaultSet([Friction(), MassFault(onset=onset, factor=factor),
                   SensorFault(onset=0.05, noise_std=1e-4)], B)
    return simulate(model, ctl, GaitTrajectory(), steps, B, fs, rnn(B, beta=betas, seeds=seeds.tolist()),
                    use_rnn=use, seeds=seeds)


def test_batch_equals_loop_of_singles_and_is_independent_of_company(model, ctl):
    full = _rollouts(model, ctl, 6, list(range(6)))
    pair = _rollouts(model, ctl, 2, [4, 1])
    for j, b in enumerate([4, 1]):
        assert torch.allclose(pair.signals["theta"][:, j], full.signals["theta"][:, b], rtol=0, atol=1e-12)
    for b in range(6):
        one = _rollouts(model, ctl, 1, [b])
        # Batched BLAS kernels round differently from single ones; the loop amplifies nothing.
        # Tolerances: 1e-12 rad (angles, errors, rad per step); torques are Mn / Ts^2 ~ 1e5
        # times larger, so 1e-8 N m.
        for name, tol in (("theta", 1e-12), ("e", 1e-12), ("y_hat", 1e-12), ("r", 1e-12), ("tauc", 1e-8)):
            err = (one.signals[name][:, 0] - full.signals[name][:, b]).abs().max()
            assert err < tol, (b, name, err)
        assert one.metrics[0]["mse"] == pytest.approx(full.metrics[b]["mse"], rel=1e-10)


def test_diverging_rollout_is_flagged_and_spreads_no_nan(model, ctl):
    B = 3
    net = rnn(B)
    with torch.no_grad():  # rollout 1 gets a huge output layer: it will blow up
        net.V[1] = 50.0 * (2 * torch.rand(6, 50, generator=torch.Generator().manual_seed(0)) - 1)
    fs = FaultSet.paper_case(2, B)
    res = simulate(model, ctl, GaitTrajectory(), 400, B, fs, net)
    assert res.diverged.tolist() == [False, True, False]
    k = res.metrics[1]["diverged_step"]
    assert isinstance(k, int) and 0 <= k < 400
    for name, s in res.signals.items():
        assert torch.isfinite(s[:, [0, 2]].double()).all(), name
    assert torch.isfinite(res.signals["theta"]).all()  # the broken one is frozen, not NaN
    assert (res.signals["theta"][k + 1:, 1] == res.signals["theta"][k + 1, 1]).all()
    ref = simulate(model, ctl, GaitTrajectory(), 400, 2, FaultSet.paper_case(2, 2), rnn(2, seeds=[0, 2]))
    for j, b in enumerate([0, 2]):
        assert res.metrics[b]["mse"] == pytest.approx(ref.metrics[j]["mse"], rel=1e-10)
        assert math.isfinite(res.metrics[b]["mse"])
    assert res.metrics[1]["mse"] is None and res.metrics[1]["diverged"]


def test_metrics_match_recorded_error(model, ctl):
    res = simulate(model, ctl, GaitTrajectory(), 500, 1, FaultSet.paper_case(2, 1), rnn(1))
    m = res.metrics[0]
    # The online metric averages e(1)..e(500); the recording holds e(0)..e(499).
    e_last = GaitTrajectory().table(500, DT)[501] - res.final_state.theta
    e = torch.cat((res.signals["e"][1:, 0], e_last))
    assert (e**2).mean().item() == pytest.approx(m["mse"], rel=1e-10)
    assert ((e**2).mean(0) - torch.tensor(m["mse_per_joint"])).abs().max() < 1e-15
    assert (res.signals["e"][1:21] ** 2).mean().item() == pytest.approx(m["mse_first20"], rel=1e-10)
    seg0 = m["segments"][0]
    assert seg0["t0"] == 0.0 and seg0["t1"] == 1.7 and m["segments"][1]["t0"] == 1.7
    # Samples e(1)..e(339) lie before 1.7 s.
    assert (res.signals["e"][1:340] ** 2).mean().item() == pytest.approx(seg0["mse"], rel=1e-10)


def test_bad_arguments(model, ctl):
    with pytest.raises(ValueError, match="steps"):
        simulate(model, ctl, GaitTrajectory(), 0)
    with pytest.raises(ValueError, match="unknown signal"):
        simulate(model, ctl, GaitTrajectory(), 5, record=("thetta",))
    with pytest.raises(ValueError, match="batch 2"):
        simulate(model, ctl, GaitTrajectory(), 5, 1, FaultSet([], 2))
    with pytest.raises(ValueError, match="compensator"):
        simulate(model, ctl, GaitTrajectory(), 5, 2, compensator=rnn(3))


def test_record_every_and_metrics_only(model, ctl):
    res = simulate(model, ctl, GaitTrajectory(), 100, 2, FaultSet.paper_case(2, 2), rnn(2),
                   record=("e",), record_every=10)
    assert res.signals["e"].shape == (10, 2, 6) and list(res.signals) == ["e"]
    assert res.times.tolist() == pytest.approx([k * 10 * DT for k in range(10)])
    none = simulate(model, ctl, HoldTrajectory(), 50, 2, record=())
    assert none.signals == {} and none.metrics[0]["mse"] < 1e-20  # holding the start: no error


# ------------------------------------------------------------------- the paper's cases
@pytest.fixture(scope="module")
def case2(model, ctl):
    B = 2
    return simulate(model, ctl, GaitTrajectory(), 1000, B, FaultSet.paper_case(2, B), rnn(B, beta=0.8),
                    use_rnn=torch.tensor([False, True]), record=("e",))


@pytest.mark.slow
def test_case1_pd_tracks_well(model, ctl):
    res = simulate(model, ctl, GaitTrajectory(), 1000, 1, FaultSet.paper_case(1, 1), record=("e",))
    m = res.metrics[0]
    assert not m["diverged"]
    assert m["mse"] < 2e-3  # RMS error below 0.045 rad over the 5 s gait
    assert res.signals["e"].abs().max() < 0.15


@pytest.mark.slow
def test_case2_pd_degrades_after_faults_and_rnn_recovers(case2):
    pd, rn = case2.metrics
    seg_pd = [s["mse"] for s in pd["segments"]]
    seg_rn = [s["mse"] for s in rn["segments"]]
    assert [s["t0"] for s in pd["segments"]] == [0.0, 1.7, 3.6]
    assert seg_pd[0] < seg_pd[1] < seg_pd[2], seg_pd  # PD's error grows after each fault
    for s in (1, 2):
        assert seg_rn[s] * 10 <= seg_pd[s], (s, seg_pd[s], seg_rn[s])
    assert not rn["diverged"]


BETAS = [0.2, 0.35, 0.5, 0.65, 0.8]
SEEDS = range(8)


def _first20_medians(model, ctl, betas, rate_scale):
    """Median over 8 weight seeds of the first-20-step MSE, per beta (100 steps of case 2)."""
    runs = [(b, s) for b in betas for s in SEEDS]
    B = len(runs)
    res = simulate(model, ctl, GaitTrajectory(), 100, B, FaultSet.paper_case(2, B),
                   rnn(B, beta=torch.tensor([b for b, _ in runs]), seeds=[s for _, s in runs], rate_scale=rate_scale),
                   record=())
    out = {}
    for b in betas:
        vals = [m["mse_first20"] for (bb, _), m in zip(runs, res.metrics) if bb == b]
        out[b] = float(torch.tensor(vals).median())
    return out


@pytest.fixture(scope="module")
def beta_study(model, ctl):
    return _first20_medians(model, ctl, BETAS, 2.0)


@pytest.mark.slow
def test_first20_mse_falls_as_beta_rises_to_one_half(beta_study):
    first = beta_study
    assert first[0.2] > first[0.35] > first[0.5], first


@pytest.mark.slow
@pytest.mark.finding
def test_finding_first20_mse_rises_again_past_one_half(beta_study):
    """Documented finding: the paper's Fig. 11 has the first-20-step MSE falling all the way to
    beta = 0.8. Under the printed constant c = 2 of Eq. 23 the median over seeds is smallest
    near beta = 0.5 (normalized LMS is deadbeat there, docs/model.md §4) and rises again: at
    beta = 0.8 it is several times the beta = 0.5 value (11 times in the 32-seed reference)."""
    assert beta_study[0.8] > 3 * beta_study[0.5], beta_study


@pytest.mark.slow
@pytest.mark.finding
def test_finding_fig11_claim_holds_with_the_proofs_constant(model, ctl):
    """Under c = 1 (rnn.rate_scale=1, the constant the proof's energy balance supports) the
    median first-20-step MSE falls monotonically over beta in 0.2 ... 1.0, as the paper's
    Fig. 11 says (the 32-seed reference: 5.4e-7 at 0.2 down to 6.0e-8 at 1.0)."""
    betas = [0.2, 0.5, 0.8, 1.0]
    first = _first20_medians(model, ctl, betas, 1.0)
    vals = [first[b] for b in betas]
    assert all(a > 1.05 * b for a, b in zip(vals, vals[1:])), first


@pytest.mark.slow
@pytest.mark.finding
def test_finding_paper_init_diverges(model, ctl):
    """Documented finding: with the paper's initialization (V, W ~ U(-1, 1)) yhat(0) is of order
    radians per step; every beta tried diverges within the first few dozen steps."""
    B = len(BETAS)
    res = simulate(model, ctl, GaitTrajectory(), 100, B, FaultSet.paper_case(2, B),
                   rnn(B, beta=torch.tensor(BETAS), init="paper", seeds=[0] * B), record=())
    assert res.diverged.all()
    assert max(m["diverged_step"] for m in res.metrics) < 50


def test_batch_summary_failure_rate_and_cvar():
    from rnnctl.sim.metrics import batch_summary, cvar

    v = torch.arange(1.0, 11.0)  # 1..10
    assert cvar(v, 0.9) == 10.0 and cvar(v, 0.8) == 9.5 and cvar(v, 0.0) == 5.5
    rows = [{"diverged": False, "mse": float(x)} for x in range(1, 10)] + [{"diverged": True, "mse": None}]
    s = batch_summary(rows)
    assert s["failure_rate"] == 0.1 and s["n_rollouts"] == 10
    assert s["cvar90_mse"] == 9.0 and s["mean_mse"] == 5.0  # over the 9 healthy rollouts


@pytest.mark.parametrize("B", [1, 3])
def test_optimized_loop_matches_a_straightforward_one_through_faults(model, ctl, B):
    """200 steps of case 2 with the faults moved early (mass at step 60, F at step 120) against a
    plain loop that rebuilds the true robot every step and solves with torch.linalg.solve: the
    optimized loop (shared trig and M, fault phases, event-time mass switching) stays within
    1e-12 rad."""
    steps, k_mass, k_f = 200, 60, 120
    faults = FaultSet([Friction(), MassFault(onset=k_mass * DT), NonlinearFault(onset=k_f * DT)], B)
    betas = torch.linspace(0.3, 0.8, B)
    res = simulate(model, ctl, GaitTrajectory(), steps, B, faults, rnn(B, beta=betas), record=("theta", "y_hat"))
    ref = GaitTrajectory().table(steps, DT)
    net = rnn(B, beta=betas)
    heavy = torch.ones(6)
    heavy[[1, 3]] = 1.5
    th_prev = th = ref[1].expand(B, 6).clone()
    net.reset(u_prev=th)
    e_prev = e = ref[1] - th
    worst = 0.0
    for k in range(steps):
        worst = max(worst, (res.signals["theta"][k] - th).abs().max().item())
        true = model.with_mass_scale(heavy) if k >= k_mass else model
        y = net(th)
        thd = (th - th_prev) / DT
        Mn = model.mass_matrix(th)
        a = ref[k + 2] - 2 * ref[k + 1] + ref[k] + KP * e + KD * (e - e_prev) + y
        tau = (Mn @ a[..., None])[..., 0] / DT**2 + model.coriolis(th, thd) + model.gravity(th)
        M = true.mass_matrix(th)
        ext = 0.5 * torch.sign(thd) + 2 * thd
        if k >= k_f:
            f = torch.zeros(B, 6)
            f[:, 3] = 0.6 * th[:, 3] ** 2 * thd[:, 4] ** 2
            f[:, 4] = 0.5 * thd[:, 3] * th[:, 4]
            ext = ext + (M @ f[..., None])[..., 0]
        acc = torch.linalg.solve(M, tau - true.coriolis(th, thd) - true.gravity(th) - ext)
        th_next = 2 * th - th_prev + DT**2 * acc
        e_next = ref[k + 2] - th_next
        net.adapt(e_next + (KP + KD - 2) * e + (1 - KD) * e_prev)
        th_prev, th, e_prev, e = th, th_next, e, e_next
    assert worst < 1e-12, worst
    assert (res.signals["y_hat"][-1].abs() > 0).all()


@pytest.mark.parametrize("every", [1, 3, 7])
def test_a_recorded_block_lands_where_its_steps_one_by_one_land(every):
    """_Recorder.block (a scanned block's stacked signals) against the per-step recorder, for
    blocks that start off the recording grid, end before it, and skip it entirely."""
    from types import SimpleNamespace

    from rnnctl.sim.rollout import _Recorder

    steps, B, n = 40, 2, 3
    fk = {"dtype": torch.float64, "device": torch.device("cpu")}
    theta = torch.randn(steps, B, n, dtype=torch.float64)
    alpha = torch.rand(steps, B, dtype=torch.float64)
    guard = torch.arange(steps * B).reshape(steps, B)
    theta_d = torch.randn(steps, n, dtype=torch.float64)  # one reference row for every rollout
    names = ("theta", "theta_d", "alpha", "guard_count")
    one = _Recorder(names, steps, every, B, fk, n)
    for k in range(steps):
        one(k, SimpleNamespace(theta=theta[k], theta_d=theta_d[k], alpha=alpha[k]), SimpleNamespace(guard_count=guard[k]))
    blocks = _Recorder(names, steps, every, B, fk, n)
    for a, b in ((0, 5), (5, 6), (6, 17), (17, 40)):
        blocks.block(a, {"theta": theta[a:b], "theta_d": theta_d[a:b], "alpha": alpha[a:b], "guard_count": guard[a:b]})
        assert blocks.count == one.count if b == steps else blocks.count == (b + every - 1) // every
    for name in one.buf:
        assert torch.equal(one.buf[name], blocks.buf[name]), name
    # a signal the loop does not produce (alpha of PD alone) stays zero, as eagerly
    pd = _Recorder(("theta", "alpha"), steps, every, B, fk, n)
    pd.block(0, {"theta": theta})
    assert torch.equal(pd.buf["theta"], one.buf["theta"]) and not pd.buf["alpha"].any()
