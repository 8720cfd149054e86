"""Computed-torque PD and the error filter (rnnctl.control.controller): Eq. 15, gains shared, per
rollout and per joint."""
import pytest
import torch

from rnnctl import BipedModel, ComputedTorquePD, FaultSet, GaitTrajectory, filtered_error, simulate
from tests.common import DT, KD, KP


def test_filtered_error_is_eq15():
    g = torch.Generator().manual_seed(2)
    e_next, e, e_prev = (torch.randn(4, 6, generator=g) for _ in range(3))
    want = e_next + (KP + KD - 2) * e + (1 - KD) * e_prev
    assert torch.equal(filtered_error(e_next, e, e_prev, KP, KD), want)
    ctl = ComputedTorquePD(BipedModel.paper(), DT, KP, KD)
    assert torch.equal(ctl.filtered_error(e_next, e, e_prev), want)


def model_state(B, g):
    return torch.tensor([0.37, -1.0, 0.75, -0.15, 0.56, 3.85]) + 0.05 * torch.randn(B, 6, generator=g)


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
