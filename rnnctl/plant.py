"""The discrete-time plant of paper Eq. 10-11, batched.

Shape legend: B batch (rollouts), n = 6 joints.

Euler's rule (Eq. 10) turns Eq. 1 into a two-step recursion in the joint angles::

    thd(k)     = (theta(k) - theta(k-1)) / Ts                                        (10)
    theta(k+1) = 2 theta(k) - theta(k-1)
                 + Ts^2 M(theta(k))^-1 [tau(k) - C thd(k) - G(theta(k)) - tau_ext(k)]  (11)

with ``tau_ext = D + F`` the disturbance and fault torques active at step k (N m). The plant's
*true* robot may differ from the controller's nominal one (a mass fault): pass its constant
terms per rollout. M is symmetric positive definite, so the step solves with its Cholesky
factor instead of inverting it.
"""
from __future__ import annotations

import torch
from torch import Tensor

from . import ops
from .biped import BipedModel, dynamics_terms


def backward_velocity(theta: Tensor, theta_prev: Tensor, dt: float) -> Tensor:
    """thd(k) = (theta(k) - theta(k-1)) / Ts, Eq. 10 (rad/s)."""
    return (theta - theta_prev) / dt


def solve_spd(M: Tensor, rhs: Tensor) -> Tensor:
    """x = M^-1 rhs for symmetric positive definite M (B, 6, 6), rhs (B, 6), by Cholesky.

    A rollout whose M is not positive definite (only possible with non-finite angles) gets
    NaN in its row alone, so the rollout's divergence check catches it. (LAPACK eager, an
    unrolled factorization under torch.compile: rnnctl.ops.)
    """
    return ops.solve_spd(M, rhs)


def plant_step(
    c: Tensor,
    h: Tensor,
    theta: Tensor,
    theta_prev: Tensor,
    tau: Tensor,
    dt: float,
    tau_ext: Tensor | None = None,
) -> Tensor:
    """One step of Eq. 11: theta(k+1) (B, 6) from theta(k), theta(k-1) (B, 6).

    Args:
        c: (6, 6) or (B, 6, 6) the true robot's inertia constants (``BipedModel.c``).
        h: (6,) or (B, 6) the true robot's gravity constants (``BipedModel.h``).
        tau: (B, 6) applied joint torque tau0 + tauc, N m.
        dt: the sampling period Ts, s.
        tau_ext: (B, 6) disturbance plus fault torque D + F at step k, N m (None: zero).
    """
    thd = backward_velocity(theta, theta_prev, dt)
    M, Cthd, G = dynamics_terms(c, h, theta, thd)
    rhs = tau - Cthd - G
    if tau_ext is not None:
        rhs = rhs - tau_ext
    return advance(theta, theta_prev, M, rhs, dt)


def advance(theta: Tensor, theta_prev: Tensor, M: Tensor, rhs: Tensor, dt: float) -> Tensor:
    """theta(k+1) = 2 theta(k) - theta(k-1) + Ts^2 M^-1 rhs, the update of Eq. 11.

    rhs: (B, 6) the net generalized torque tau - C thd - G - D - F, N m.
    """
    return 2.0 * theta - theta_prev + (dt * dt) * solve_spd(M, rhs)


class BipedPlant:
    """Eq. 11 for one (possibly per-rollout batched) true robot.

    >>> plant = BipedPlant(BipedModel.paper(), dt=0.005)
    >>> theta_next = plant.step(theta, theta_prev, tau)          # all (B, 6)

    Use :func:`plant_step` directly to switch the true robot per rollout and per step (the
    closed loop does so for mass faults).
    """

    def __init__(self, model: BipedModel, dt: float):
        if not (isinstance(dt, (int, float)) and dt > 0 and dt == dt and dt != float("inf")):
            raise ValueError(f"dt (the sampling period Ts) must be a positive finite number of seconds, got {dt!r}")
        self.model = model
        self.dt = float(dt)

    def step(self, theta: Tensor, theta_prev: Tensor, tau: Tensor, tau_ext: Tensor | None = None) -> Tensor:
        """theta(k+1) (B, 6); inputs of shape (6,) give an unbatched result."""
        for name, x in (("theta", theta), ("theta_prev", theta_prev), ("tau", tau)):
            _check(name, x)
        if tau_ext is not None:
            _check("tau_ext", tau_ext)
        return plant_step(self.model.c, self.model.h, theta, theta_prev, tau, self.dt, tau_ext)


def _check(name: str, x: Tensor) -> None:
    if not isinstance(x, Tensor) or x.ndim not in (1, 2) or x.shape[-1] != 6:
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ValueError(f"{name} must be a tensor of shape (B, 6) or (6,), got {shape}")
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} contains non-finite values")
