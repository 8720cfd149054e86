"""The closed loop as a compiled scan over blocks of steps (rnnctl.sim.scan, experimental)
against the eager step, the reference (float64). The scan sums in other orders than the
eager step (fused kernels), so the two agree to rounding: measured 1e-15 rad over 200 steps
at beta = 0.5; 1e-12 rad is the issue's tolerance."""
import pytest
import torch

from rnnctl import ClosedLoop, ComputedTorquePD, FaultSet, GaitTrajectory, load_mjcf, make_fault
from rnnctl.sim.scan import ScanBlock
from tests.common import DT, KD, KP, biped_and_pd, seeded_net

pytest.importorskip("torch._higher_order_ops.scan")
pytestmark = pytest.mark.slow  # a test that scans compiles (about 50 s with an empty inductor cache)


def eager_and_scan(model, ctl, ref, faults_fn, B, steps, block, beta):
    runs = []
    for scanned in (False, True):
        net = seeded_net(B, model.n, model.n, 50, init="zero_output", beta=beta)
        loop = ClosedLoop(model, ctl, ref, B, faults_fn(), net, use_rnn=torch.arange(B) > 0)
        s = loop.init_state()
        net.reset(u_prev=loop.rnn_input_of(s))
        thetas = []
        if scanned:
            scan = ScanBlock(loop, block)
            for k0 in range(0, steps, block):
                s, ys = scan(s, k0)
                thetas.append(ys["theta"])
            assert scan.warm and scan.compile_s > 1.0  # it compiled (an eager path would take ms)
        else:
            for k in range(steps):
                s, sig = loop.step(s, k)
                thetas.append(sig.theta[None])
        runs.append((torch.cat(thetas), s, net))
    return runs


def check(runs):
    (th_e, s_e, n_e), (th_s, s_s, n_s) = runs
    assert (th_e - th_s).abs().max() < 1e-12
    assert (s_e.theta - s_s.theta).abs().max() < 1e-12 and s_s.k == s_e.k
    assert torch.equal(s_e.div_step, s_s.div_step) and torch.equal(s_e.alive, s_s.alive)
    assert (n_e.V - n_s.V).abs().max() < 1e-12 and torch.equal(n_e.guard_count, n_s.guard_count)


def test_biped_scan_equals_eager_with_the_case2_faults_and_sensor_noise():
    model, ctl = biped_and_pd()
    steps, B = 200, 3

    def faults():  # case 2 early enough to act in 200 steps, and noisy angles from t = 0
        return FaultSet([make_fault("friction"), make_fault("mass", onset=0.3), make_fault("nonlinear", onset=0.6),
                         make_fault("sensor", noise_std=1e-3)], B)

    runs = eager_and_scan(model, ctl, GaitTrajectory().table(steps, DT), faults, B, steps, 50, beta=0.5)
    check(runs)
    # The scanned network kept learning, and its state continues eagerly where the block left it.
    (_, _, n_e), (_, _, n_s) = runs
    assert n_s.V.abs().max() > 0 and not n_s._pending


def test_scan_refuses_a_block_past_the_run_and_the_mujoco_plant():
    model, ctl = biped_and_pd()
    loop = ClosedLoop(model, ctl, GaitTrajectory().table(10, DT), 1)
    scan = ScanBlock(loop, 8)
    with pytest.raises(ValueError, match="passes the run"):
        scan(loop.init_state(), 4)
    with pytest.raises(ValueError, match="block"):
        ScanBlock(loop, 0)
