"""What many tests build the same way: the sampling period and the default gains, the paper's
biped with its PD controller, and seeded compensators (one generator per rollout)."""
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
