"""RNNCompensator on a plant other than the biped: a unit-inertia pendulum joint under
computed-torque PD, with a friction the controller does not know.

    python examples/pendulum.py

The error filter of Eq. 15 gives the training signal r(k) = d(k) - yhat(k) for any such loop.
"""
import math

import torch

from rnnctl import RNNCompensator, filtered_error


def track(compensate: bool, steps: int = 2000) -> float:
    """MSE (rad^2) of the second half of the run."""
    dt, kp, kd = 0.01, 0.05, 0.3  # s; discrete PD gains inside the Jury region

    def q_ref(t):
        return 0.5 * math.sin(t)  # rad

    f64 = torch.float64
    # A generator of its own: the weights (and so the numbers printed) do not depend on
    # whatever drew from torch's global RNG before.
    net = RNNCompensator(n_u=1, n_y=1, n_hidden=20, batch=1, beta=0.5, dtype=f64,
                         generator=torch.Generator().manual_seed(0))
    q = q_prev = torch.zeros(1, 1, dtype=f64)
    e = e_prev = torch.zeros(1, 1, dtype=f64)
    total = 0.0
    for k in range(steps):
        t = k * dt
        yhat = net(q) if compensate else torch.zeros(1, 1, dtype=f64)  # rad per step
        incr = q_ref(t + dt) - 2 * q_ref(t) + q_ref(t - dt) + kp * e + kd * (e - e_prev) + yhat
        friction = 0.3 * torch.tanh(20 * (q - q_prev) / dt)  # N m, unknown to the controller
        q_next = 2 * q - q_prev + incr - dt**2 * friction  # Eq. 11 with M = 1 and tau of Eq. 13-14
        e_next = q_ref(t + dt) - q_next
        r = filtered_error(e_next, e, e_prev, kp, kd)  # Eq. 15: r = d - yhat
        if compensate:
            net.adapt(r)  # Eq. 22 with the conic-sector rate of Eq. 23
        q_prev, q, e_prev, e = q, q_next, e, e_next
        if k >= steps // 2:
            total += float(e.square().sum())
    return total / (steps - steps // 2)


if __name__ == "__main__":
    pd, rnn = track(False), track(True)
    print(f"pendulum, MSE over the second half: PD {pd:.3e} rad^2, PD+RNN {rnn:.3e} rad^2 ({pd / rnn:.0f}x smaller)")
