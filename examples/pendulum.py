"""A robot of your own in closed form: a pendulum as an rnnctl.RobotModel, under the library's
loop (computed-torque PD, the RNN compensator, a friction fault the controller does not know).

    python examples/pendulum.py

A model needs only M(q) and the bias C(q, qd) qd + G(q) (``terms``); everything else (the
plant of Eq. 11, the controller, faults, seeds, metrics) comes from rnnctl.
"""
import torch

import rnnctl


class Pendulum(rnnctl.RobotModel):
    """A point mass m (kg) on a massless rod of length l (m), hanging from a hinge."""

    n, joint_names, link_names, name = 1, ("hinge",), ("bob",), "pendulum"

    def __init__(self, m=1.0, l=0.5, g=9.81, dtype=torch.float64):
        self.m, self.l, self.g, self._dtype = m, l, g, dtype

    def terms(self, q, qd, link_scale=None):
        s = torch.ones_like(q) if link_scale is None else link_scale  # (B, 1): the bob's mass factor
        M = (s * self.m * self.l**2).unsqueeze(-1)  # (B, 1, 1), kg m^2
        return M, s * self.m * self.g * self.l * torch.sin(q)  # bias = G(q) (B, 1), N m

    dtype = property(lambda self: self._dtype)
    device = property(lambda self: torch.device("cpu"))

    def to(self, dtype=None, device=None):
        return Pendulum(self.m, self.l, self.g, dtype or self._dtype)


def track(compensate: bool, steps: int = 800, seeds: int = 4) -> float:
    """Median over seeds of the MSE (rad^2) of the whole run."""
    robot, dt = Pendulum(), 0.01
    ctl = rnnctl.ComputedTorquePD.from_frequency(robot, dt, omega_n=5.0)
    traj = rnnctl.GaitTrajectory(theta0=(0.0,), amplitude=(1.0,), period=6.0)  # rad, s
    faults = rnnctl.FaultSet([rnnctl.Friction(coulomb=0.3, viscous=0.1)], seeds, robot=robot)  # N m, N m s/rad
    net = rnnctl.RNNCompensator(1, 1, 20, batch=seeds, beta=0.5, dtype=torch.float64,
                                generator=[torch.Generator().manual_seed(s) for s in range(seeds)])
    res = rnnctl.simulate(robot, ctl, traj, steps, seeds, faults, net, use_rnn=compensate, record=())
    return float(torch.tensor([m["mse"] for m in res.metrics]).median())


if __name__ == "__main__":
    pd, rnn = track(False), track(True)
    print(f"pendulum, MSE median over 4 seeds: PD {pd:.3e} rad^2, PD+RNN {rnn:.3e} rad^2 ({pd / rnn:.0f}x smaller)")
