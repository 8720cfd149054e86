"""The discrete-time plant of paper Eq. 10-11 on any robot, batched.

Shape legend: B batch (rollouts), n joints.

Euler's rule (Eq. 10) turns Eq. 1 into a two-step recursion in the joint positions::

    thd(k)     = (theta(k) - theta(k-1)) / Ts                                        (10)
    theta(k+1) = 2 theta(k) - theta(k-1)
                 + Ts^2 M(theta(k))^-1 [tau(k) - C thd(k) - G(theta(k)) - tau_ext(k)]  (11)

with ``tau_ext = D + F`` the disturbance and fault torques active at step k (N m). M and the
bias ``C thd + G`` come from a :class:`~rnnctl.robots.base.RobotModel`; the *true* robot may
differ from the controller's nominal one (a mass fault: ``link_scale``). M is symmetric
positive definite, so the step solves with its Cholesky factor instead of inverting it.
"""
from __future__ import annotations

from torch import Tensor

from .. import ops
from ..robots.base import RobotModel


def backward_velocity(theta: Tensor, theta_prev: Tensor, dt: float) -> Tensor:
    """thd(k) = (theta(k) - theta(k-1)) / Ts, Eq. 10 (rad/s)."""
    return (theta - theta_prev) / dt


def solve_spd(M: Tensor, rhs: Tensor) -> Tensor:
    """x = M^-1 rhs for symmetric positive definite M (B, n, n), rhs (B, n), by Cholesky.

    A rollout whose M is not positive definite (only possible with non-finite angles) gets
    NaN in its row alone, so the rollout's divergence check catches it. (LAPACK eager, an
    unrolled factorization under torch.compile: rnnctl.ops.)
    """
    return ops.solve_spd(M, rhs)


def plant_step(
    model: RobotModel,
    theta: Tensor,
    theta_prev: Tensor,
    tau: Tensor,
    dt: float,
    tau_ext: Tensor | None = None,
    *,
    link_scale: Tensor | None = None,
    terms: tuple[Tensor, tuple[Tensor, ...]] | None = None,
) -> Tensor:
    """One step of Eq. 11: theta(k+1) (B, n) from theta(k), theta(k-1) (B, n).

    Args:
        model: the true robot.
        tau: (B, n) applied joint torque tau0 + tauc, N m.
        dt: the sampling period Ts, s.
        tau_ext: (B, n) disturbance plus fault torque D + F at step k, N m (None: zero).
        link_scale: (B, L) factors on the true robot's link masses and inertias (None: 1).
        terms: ``model.loop_terms(theta, thd, link_scale)`` if the caller has them already
            (the closed loop does: a fault torque needs the true M first).
    """
    if terms is None:
        terms = model.loop_terms(theta, backward_velocity(theta, theta_prev, dt), link_scale)
    M, bias_parts = terms
    rhs = tau
    for part in bias_parts:  # C thd, G (or the whole bias): the order the model gives
        rhs = rhs - part
    if tau_ext is not None:
        rhs = rhs - tau_ext
    return advance(theta, theta_prev, M, rhs, dt, solve=model.solve)


def advance(theta: Tensor, theta_prev: Tensor, M: Tensor, rhs: Tensor, dt: float, solve=solve_spd) -> Tensor:
    """theta(k+1) = 2 theta(k) - theta(k-1) + Ts^2 M^-1 rhs, the update of Eq. 11.

    rhs: (B, n) the net generalized torque tau - C thd - G - D - F, N m; solve: how M^-1 rhs
    is computed (plant_step passes the robot's ``RobotModel.solve``).
    """
    return 2.0 * theta - theta_prev + (dt * dt) * solve(M, rhs)


class Plant:
    """Eq. 11 for one (possibly per-rollout scaled) true robot.

    >>> plant = Plant(BipedModel.paper(), dt=0.005)
    >>> theta_next = plant.step(theta, theta_prev, tau)          # all (B, n)

    The closed loop calls :func:`plant_step` itself, with the true robot's terms and the link
    scales of the faults acting at each step.
    """

    def __init__(self, model: RobotModel, dt: float):
        if not (isinstance(dt, (int, float)) and dt > 0 and dt == dt and dt != float("inf")):
            raise ValueError(f"dt (the sampling period Ts) must be a positive finite number of seconds, got {dt!r}")
        self.model = model
        self.dt = float(dt)

    def step(self, theta: Tensor, theta_prev: Tensor, tau: Tensor, tau_ext: Tensor | None = None,
             link_scale: Tensor | None = None) -> Tensor:
        """theta(k+1) (B, n); inputs of shape (n,) give an unbatched result."""
        for name, x in (("theta", theta), ("theta_prev", theta_prev), ("tau", tau)):
            self.model.check_state(name, x)
        if tau_ext is not None:
            self.model.check_state("tau_ext", tau_ext)
        return plant_step(self.model, theta, theta_prev, tau, self.dt, tau_ext, link_scale=link_scale)


BipedPlant = Plant  # the name of rnnctl <= 0.1 (the plant was the biped's alone)
