"""Discrete computed-torque PD control and the RNN's error filter (paper Eq. 12-16).

Shape legend: B batch (rollouts), n joints.

With ``e = theta_d - theta`` (rad) and dimensionless discrete gains KP, KD::

    tau0(k) = Mn Ts^-2 [theta_d(k+1) - 2 theta_d(k) + theta_d(k-1)
                        + KP e(k) + KD (e(k) - e(k-1))] + Cn thd(k) + Gn         (13)
    tauc(k) = Mn Ts^-2 yhat(k)                                                   (14)
    r(k)    = e(k+1) + (KP + KD - 2) e(k) + (1 - KD) e(k-1)                      (15)

(Eq. 13's second ``K_P`` is read as ``K_D``, docs/model.md §3.) Mn, Cn, Gn come from the *nominal*
model (any :class:`~rnnctl.robots.base.RobotModel`); thd(k) is the backward difference of Eq. 10. With the nominal model exact,
``r(k) = d(k) - yhat(k)`` with ``d(k) = Ts^2 M^-1 (D + F)``.

The error dynamics ``z^2 + (KP + KD - 2) z + (1 - KD)`` (Eq. 16) are stable iff (Jury)
``KP > 0``, ``0 < KD < 2`` and ``KP + 2 KD < 4``.
"""
from __future__ import annotations

import copy
import math

import torch
from torch import Tensor

from .. import ops
from ..robots.base import RobotModel
from .plant import backward_velocity

JURY_REGION = "KP > 0, 0 < KD < 2 and KP + 2 KD < 4"


def in_jury_region(kp, kd) -> Tensor:
    """Elementwise: do (KP, KD) make Eq. 16 stable? (the one place the inequality is written)"""
    kp_t, kd_t = torch.as_tensor(kp, dtype=torch.float64), torch.as_tensor(kd, dtype=torch.float64)
    return (kp_t > 0) & (kd_t > 0) & (kd_t < 2) & (kp_t + 2 * kd_t < 4)


def check_jury(kp, kd) -> None:
    """Raise ValueError unless every (KP, KD) pair lies in the Jury stability region."""
    kp_t, kd_t = torch.as_tensor(kp, dtype=torch.float64), torch.as_tensor(kd, dtype=torch.float64)
    if not bool(in_jury_region(kp_t, kd_t).all()):
        raise ValueError(
            f"PD gains KP={kp_t.tolist()}, KD={kd_t.tolist()} make the discrete error dynamics "
            f"z^2 + (KP + KD - 2) z + (1 - KD) unstable; choose gains with {JURY_REGION}"
        )


def gains_from_frequency(omega_n: float, zeta: float, dt: float) -> tuple[float, float]:
    """Discrete (KP, KD) whose error dynamics have the continuous poles of (omega_n, zeta).

    The poles ``s = -zeta omega_n +- omega_n sqrt(zeta^2 - 1)`` (rad/s) map to ``z = exp(s Ts)``;
    matching ``z^2 + (KP + KD - 2) z + (1 - KD)`` to ``(z - z1)(z - z2)`` gives::

        KD = 1 - z1 z2 = 1 - exp(-2 zeta omega_n Ts)
        KP = 2 - KD - (z1 + z2),   z1 + z2 = 2 exp(-zeta omega_n Ts) cos(omega_d Ts)  (zeta < 1)
                                             2 exp(-zeta omega_n Ts) cosh(...)       (zeta >= 1)
    """
    if not (omega_n > 0 and zeta > 0 and dt > 0):
        raise ValueError(f"omega_n (rad/s), zeta and dt (s) must be positive, got {omega_n}, {zeta}, {dt}")
    a = math.exp(-zeta * omega_n * dt)
    w = omega_n * math.sqrt(abs(1 - zeta * zeta)) * dt
    pole_sum = 2 * a * (math.cos(w) if zeta < 1 else math.cosh(w))
    kd = 1 - a * a
    kp = 2 - kd - pole_sum
    check_jury(kp, kd)
    return kp, kd


def filtered_error(e_next: Tensor, e: Tensor, e_prev: Tensor, kp, kd) -> Tensor:
    """r(k) = e(k+1) + (KP + KD - 2) e(k) + (1 - KD) e(k-1), Eq. 15 (rad per step).

    The RNN's training signal in any loop closed by the PD law of Eq. 13: with the nominal
    model exact, r(k) = d(k) - yhat(k). e_*: (..., n) errors in rad; kp, kd: floats or
    tensors that broadcast against them (a (B,) gain needs ``[:, None]``).
    """
    return e_next + (kp + kd - 2) * e + (1 - kd) * e_prev


def _gain_tensor(name: str, g, fk, n: int) -> Tensor:
    t = torch.as_tensor(g, **fk)
    if t.ndim > 2 or (t.ndim == 2 and t.shape[-1] != n):
        raise ValueError(f"{name} must be a float, a (B,) tensor (one gain per rollout) or a (B, {n}) / (1, {n}) "
                         f"tensor (per rollout and joint), got shape {tuple(t.shape)}")
    return t


class ComputedTorquePD:
    """Eq. 13-14 on the nominal model, with gains shared by the batch or per rollout and joint.

    Args:
        model: the nominal robot the controller believes in (faults do not change it).
        dt: sampling period Ts, s.
        kp, kd: dimensionless discrete gains, each a float (shared), a (B,) tensor (one per
            rollout) or a (B, n) / (1, n) tensor (per rollout and joint; (1, n): per joint,
            shared by the batch). A 1-D tensor is always per rollout: per-joint gains are
            (1, n). Rejected outside the Jury region; :meth:`check_batch` checks the shapes
            against a batch.
    """

    def __init__(self, model: RobotModel, dt: float, kp: float | Tensor, kd: float | Tensor):
        if not isinstance(model, RobotModel):
            raise ValueError(f"model must be a RobotModel (rnnctl.BipedModel, rnnctl.load_mjcf(...), or a subclass "
                             f"of rnnctl.RobotModel), got {type(model).__name__}")
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt (the sampling period Ts) must be a positive number of seconds, got {dt!r}")
        fk = {"dtype": model.dtype, "device": model.device}
        self.kp, self.kd = _gain_tensor("kp", kp, fk, model.n), _gain_tensor("kd", kd, fk, model.n)
        check_jury(self.kp.cpu(), self.kd.cpu())
        self.model, self.dt = model, float(dt)

    def check_batch(self, batch: int) -> None:
        """Raise ValueError unless the gains fit a batch of ``batch`` rollouts."""
        n = self.model.n
        for name, g in (("kp", self.kp), ("kd", self.kd)):
            if g.ndim == 1 and g.shape[0] != batch:
                raise ValueError(f"{name} has shape {tuple(g.shape)}: a 1-D gain is one per rollout and needs "
                                 f"shape ({batch},); for per-joint gains pass shape (1, {n}) or ({batch}, {n})")
            if g.ndim == 2 and g.shape[0] not in (1, batch):
                raise ValueError(f"{name} has shape {tuple(g.shape)}; per-joint gains need (1, {n}) or ({batch}, {n})")

    def select(self, index: Tensor) -> "ComputedTorquePD":
        """The controller of the rollouts ``index`` (integer indices, repeats allowed) of a
        batch it fits: per-rollout gains ((B,) or (B, n) with B > 1) are indexed, shared ones kept."""
        new = copy.copy(self)
        for name in ("kp", "kd"):
            g = getattr(self, name)
            if g.ndim == 1 or (g.ndim == 2 and g.shape[0] > 1):
                setattr(new, name, g[index.to(g.device)])
        return new

    @classmethod
    def from_frequency(cls, model: RobotModel, dt: float, omega_n: float, zeta: float = 1.0) -> "ComputedTorquePD":
        """Gains from a closed-loop natural frequency (rad/s) and damping (see gains_from_frequency)."""
        return cls(model, dt, *gains_from_frequency(omega_n, zeta, dt))

    def _gain(self, g: Tensor) -> Tensor:
        return g.unsqueeze(-1) if g.ndim == 1 else g  # (B,) -> (B, 1) to broadcast over joints

    def torques(
        self,
        theta: Tensor,
        theta_prev: Tensor,
        theta_d_next: Tensor,
        theta_d: Tensor,
        theta_d_prev: Tensor,
        e: Tensor,
        e_prev: Tensor,
        y_hat: Tensor | None = None,
        terms: tuple[Tensor, tuple[Tensor, ...]] | None = None,
    ) -> tuple[Tensor, Tensor]:
        """tau0(k) and tauc(k) (B, n), N m, Eq. 13-14.

        theta, theta_prev: measured theta(k), theta(k-1) (B, n), rad.
        theta_d_next, theta_d, theta_d_prev: theta_d(k+1), theta_d(k), theta_d(k-1) (n,) or (B, n).
        e, e_prev: e(k), e(k-1) (B, n), rad.
        y_hat: (B, n) the RNN output in joint-increment units (rad per step); None: tauc = 0.
        terms: optional nominal (Mn, bias parts) at (theta, thd) (:meth:`nominal_terms`).
        """
        kp, kd = self._gain(self.kp), self._gain(self.kd)
        if terms is None:
            terms = self.nominal_terms(theta, theta_prev)
        Mn, bias_parts = terms
        incr = theta_d_next - 2 * theta_d + theta_d_prev + kp * e + kd * (e - e_prev)  # rad per step
        if y_hat is not None:
            incr = torch.stack((incr, y_hat.expand_as(incr)), dim=-1)  # one product with Mn for both
            both = ops.matmul(Mn, incr) / (self.dt * self.dt)
            tau0, tauc = both[..., 0], both[..., 1]
        else:
            tau0 = ops.matvec(Mn, incr) / (self.dt * self.dt)
            tauc = None
        for part in bias_parts:  # + Cn thd + Gn (or the whole bias): the order the model gives
            tau0 = tau0 + part
        return tau0, (torch.zeros_like(tau0) if tauc is None else tauc)

    def nominal_terms(self, theta: Tensor, theta_prev: Tensor) -> tuple[Tensor, tuple[Tensor, ...]]:
        """Mn and the nominal bias Cn thd + Gn (as the model's parts, RobotModel.loop_terms) at
        the measured state (thd by Eq. 10)."""
        thd = backward_velocity(theta, theta_prev, self.dt)
        return self.model.loop_terms(theta, thd)

    def filtered_error(self, e_next: Tensor, e: Tensor, e_prev: Tensor) -> Tensor:
        """r(k) of Eq. 15 with this controller's gains (see :func:`filtered_error`)."""
        return filtered_error(e_next, e, e_prev, self._gain(self.kp), self._gain(self.kd))
