"""The metrics report what they name (rnnctl.sim.metrics): the true tracking error, the
failure labels at their boundaries, several PD baselines by their median."""
import math

import pytest
import torch

from rnnctl import FaultSet, Friction, GaitTrajectory, SensorFault, simulate
from rnnctl.sim.metrics import label_failures
from tests.common import biped_and_pd

DT = 0.005


def test_the_mse_is_of_the_true_error_even_when_the_sensor_lies():
    """With a 0.02 rad sensor bias the controller tracks the measured angles; the reported MSE must
    be recomputed from the recorded true angles and the reference, not from what was measured."""
    model, ctl = biped_and_pd()
    steps = 300
    ref = GaitTrajectory().table(steps, DT)
    faults = FaultSet([Friction(), SensorFault(bias=0.02, joints=(2, 4))], 2)
    res = simulate(model, ctl, ref, steps, 2, faults, record=("theta", "e", "theta_meas"))
    theta = torch.cat((res.signals["theta"][1:], res.final_state.theta[None]))  # theta(1..steps)
    e_true = ref[2:steps + 2, None, :] - theta  # the samples the metrics take: e(k + 1)
    for b in range(2):
        want = float(e_true[:, b].square().mean())
        assert res.metrics[b]["mse"] == pytest.approx(want, rel=1e-12)
        assert res.metrics[b]["max_abs_error"] == pytest.approx(float(e_true[:, b].abs().max()), rel=1e-12)
    measured = ref[2:steps + 2, None, :] - torch.cat((res.signals["theta_meas"][1:], res.final_state.theta_m[None]))
    assert abs(float(measured[:, 0].square().mean()) / res.metrics[0]["mse"] - 1) > 0.05  # they do differ


def row(controller, mse, max_abs=0.01, faults=(), diverged=False):
    return {"controller": controller, "mse": mse, "max_abs_error": max_abs, "faults": list(faults),
            "diverged": diverged}


def test_tracking_fails_only_past_the_tolerance():
    rows = [row("pd_rnn", 1e-4, max_abs=0.3), row("pd_rnn", 1e-4, max_abs=0.3 + 1e-12)]
    label_failures(rows, failure_tol=0.3)
    assert [r["failure"] for r in rows] == [None, "tracking"]  # exactly at the tolerance is not a failure


def test_worse_than_pd_compares_with_the_median_of_several_pd_baselines():
    """Under measurement noise PD runs once per seed: a PD+RNN rollout is worse than PD when its
    MSE passes the baselines' median, not their best."""
    noisy = [{"type": "sensor", "noise_std": 0.001}]
    pds = [row("pd", m, faults=noisy) for m in (1.0, 2.0, 3.0)]
    rnn = [row("pd_rnn", 1.5, faults=noisy), row("pd_rnn", 2.5, faults=noisy), row("pd_rnn", 2.5)]
    rows = pds + rnn
    label_failures(rows, failure_tol=0.3)
    assert [r["failure"] for r in rnn] == [None, "worse_than_pd", None]  # the last has no PD twin


def test_a_swept_noise_level_runs_pd_once_per_seed(compose_cfg):
    from rnnctl.experiments.batch import expand_sweep

    cfg = compose_cfg("faults.items=[{type:friction},{type:sensor,noise_std:0.0}]", "sweep.fault=1",
                      "sweep.magnitude=[0.001,0.002]", "sweep.seeds=3")
    pd = [s for s in expand_sweep(cfg) if s.controller == "pd"]
    assert len(pd) == 6 and len({(s.seed, s.faults[1]["noise_std"]) for s in pd}) == 6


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


def test_a_block_of_samples_adds_what_the_samples_one_by_one_add():
    """TrackingMetrics.update_block (a scanned block's samples) against K calls of update: onsets
    inside blocks, the first-20 window across a block boundary, a checkpoint between blocks."""
    from rnnctl.sim.metrics import TrackingMetrics

    dt, steps = 0.01, 90
    onsets = torch.tensor([[0.155, 0.42], [0.3, math.inf], [math.inf, math.inf]], dtype=torch.float64)
    E = torch.randn(steps, 3, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(3)) * 0.05
    times = [(k + 1) * dt for k in range(steps)]
    one = TrackingMetrics(onsets, dt, steps * dt, steps, recovery_tol=0.08)
    for k in range(steps):
        one.update(times[k], E[k])
    blocks = TrackingMetrics(onsets, dt, steps * dt, steps, recovery_tol=0.08)
    for a, b in ((0, 13), (13, 40), (40, 41), (41, 90)):
        if a == 41:  # resumed between blocks from a checkpoint
            state, blocks = blocks.state_dict(), TrackingMetrics(onsets, dt, steps * dt, steps, recovery_tol=0.08)
            blocks.load_state_dict(state)
        blocks.update_block(times[a:b], E[a:b])
    assert blocks.n == one.n == steps and blocks.times == one.times and blocks.n_first == one.n_first == 20
    assert torch.equal(blocks.emax, one.emax)  # a max is exact
    blocks._flush(), one._flush()
    assert torch.equal(blocks.n_seg, one.n_seg)
    for name in ("sum_seg", "sum_first"):  # sums in another order: to rounding (rad^2)
        a, b = getattr(blocks, name), getattr(one, name)
        assert (a - b).abs().max() <= 1e-15 * b.abs().max(), name
    div = torch.tensor([False, False, False])
    for ra, rb in zip(blocks.results(div), one.results(div)):
        assert ra["recovery_time"] == rb["recovery_time"] and ra["max_abs_error"] == rb["max_abs_error"]
        assert ra["mse"] == pytest.approx(rb["mse"], rel=1e-13)
    with pytest.raises(ValueError, match="2 samples and 1 times"):
        blocks.update_block([1.0], E[:2])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_sums_a_scan_carries_are_the_sums_the_samples_one_by_one_add(dtype):
    """rnnctl.sim.metrics.accumulate (a compiled block's carry, rnnctl.sim.scan), run here
    eagerly sample by sample from TrackingMetrics.carry and handed back by take_block, against
    update: onsets inside blocks (one at a sample's own time, which update counts as reached),
    the first-20 window across a block boundary, an eager sample between blocks, a checkpoint,
    the segment counts exact and the squared sums to rounding."""
    from rnnctl.sim.metrics import TrackingMetrics, accumulate

    dt, steps = 0.01, 90
    onsets = torch.tensor([[0.155, 0.42], [0.3, math.inf], [math.inf, math.inf]], dtype=dtype)
    E = (torch.randn(steps, 3, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(4)) * 0.05).to(dtype)
    times = [(k + 1) * dt for k in range(steps)]

    def fresh():
        return TrackingMetrics(onsets, dt, steps * dt, steps, recovery_tol=0.08)

    one = fresh()
    for k in range(steps):
        one.update(times[k], E[k])
    carried = fresh()
    for a, b in ((0, 13), (13, 40), (40, 41), (41, 60), (60, 90)):
        if a == 40:  # one sample the eager way between blocks
            carried.update(times[a], E[a])
            continue
        if a == 41:  # resumed between blocks from a checkpoint
            state, carried = carried.state_dict(), fresh()
            carried.load_state_dict(state)
        sums = carried.carry(a)
        for k in range(a, b):
            kt = torch.tensor(k)
            sums = accumulate(sums, kt, (kt + 1).to(torch.float64) * dt, E[k], onsets, carried.first_n)
        carried.take_block(sums, E[a:b].abs().amax(-1), times[a:b])
    assert carried.n == one.n == steps and carried.times == one.times and carried.n_first == one.n_first == 20
    assert carried._next == one._next == 3
    assert torch.equal(carried.emax, one.emax)
    carried._flush(), one._flush()
    assert torch.equal(carried.n_seg, one.n_seg) and carried.n_seg.sum() == 3 * steps
    eps = torch.finfo(dtype).eps
    for name in ("sum_seg", "sum_first"):  # (rad^2)
        x, y = getattr(carried, name), getattr(one, name)
        assert (x - y).abs().max() <= 8 * eps * y.abs().max(), name
    div = torch.tensor([False, False, False])
    for ra, rb in zip(carried.results(div), one.results(div)):
        assert ra["recovery_time"] == rb["recovery_time"] and ra["max_abs_error"] == rb["max_abs_error"]
        assert [s["t0"] for s in ra["segments"]] == [s["t0"] for s in rb["segments"]]
        assert ra["mse"] == pytest.approx(rb["mse"], rel=8 * eps)
    with pytest.raises(ValueError, match="a block from step 5, but 90 samples taken"):
        carried.carry(5)
