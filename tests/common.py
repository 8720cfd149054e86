"""What many tests build the same way: the sampling period and the default gains, the paper's
biped with its PD controller, and seeded compensators (one generator per rollout)."""
import pytest
import torch

from rnnctl import BipedModel, ComputedTorquePD, RNNCompensator, gains_from_frequency

DT = 0.005  # s, the paper's Ts
KP, KD = gains_from_frequency(20.0, 1.0, DT)  # omega_n = 20 rad/s, zeta = 1: the default gains


def biped_and_pd() -> tuple[BipedModel, ComputedTorquePD]:
    model = BipedModel.paper()
    return model, ComputedTorquePD(model, DT, KP, KD)


def seeded_net(B: int = 1, U: int = 2, Y: int = 3, H: int = 7, init: str = "paper", **kw) -> RNNCompensator:
    """B networks, rollout b's weights from seed b (so they do not depend on the batch)."""
    return RNNCompensator(U, Y, H, batch=B, init=init, generator=[torch.Generator().manual_seed(i) for i in range(B)],
                          **kw)


def dynamo_traces() -> tuple[int, int]:
    """How many first and second traces dynamo has made in this process (a second trace is a
    restart of its analysis): a compile that traced once adds (1, 0)."""
    from torch._dynamo.utils import compilation_time_metrics

    return tuple(len(compilation_time_metrics.get(f"compile_attempt_{i}", [])) for i in (0, 1))


def assert_scan_matches_eager(eager, scanned) -> None:
    """A compiled run (the scan, its package) against the eager one: angles and errors within
    1e-12 rad, the other signals within 1e-9 of their scale (tauc is M yhat / Ts^2: 4e4 times the
    rounding of yhat), the same guard counts and divergence steps, the metrics within 1e-9."""
    assert scanned.compiled and not eager.compiled
    for name in ("theta", "e"):  # rad
        assert (eager.signals[name] - scanned.signals[name]).abs().max() < 1e-12, name
    for name in ("tau0", "tauc", "y_hat", "r", "alpha"):
        ref = eager.signals[name]
        assert (ref - scanned.signals[name]).abs().max() <= 1e-9 * max(1.0, ref.abs().max().item()), name
    assert torch.equal(eager.signals["guard_count"], scanned.signals["guard_count"])
    assert torch.equal(eager.diverged_step, scanned.diverged_step)
    for a, b in zip(eager.metrics, scanned.metrics):
        assert (a["mse"] is None) == (b["mse"] is None)
        if a["mse"] is not None:
            assert b["mse"] == pytest.approx(a["mse"], rel=1e-9)
