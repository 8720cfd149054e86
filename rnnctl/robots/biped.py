"""Rigid-body dynamics of the 7-link planar biped in single support (paper Eq. 1, Appendix).

Shape legend: B batch (rollouts), n = 6 joints / generalized coordinates.

Conventions (``docs/model.md`` §1): x forward, z up; every ``theta_i`` is the *absolute*
angle of link i from the upward vertical, positive from z towards x, and
``e(theta) = (sin theta, cos theta)``. The stance foot (link 7) is fixed flat on the ground,
its ankle at the origin. Links 1-3 (stance calf, stance thigh, trunk) point up from their
proximal joint, links 4-6 (swing thigh, swing calf, swing foot) point down.

The centre of mass of link k is ``p_k = sum_j L[k, j] e(theta_j)`` with the constant
lever-arm matrix ``L`` (6x6). Then, exactly (docs/model.md §2)::

    c_ij = sum_k m_k L[k,i] L[k,j] + delta_ij I_i          (constant, kg m^2)
    h_i  = g sum_k m_k L[k,i]                             (N m)
    M(theta)_ij           = c_ij cos(theta_i - theta_j)
    (C(theta, thd) thd)_i = sum_j c_ij sin(theta_i - theta_j) thd_j^2
    G(theta)_i            = -h_i sin(theta_i)

Both ``c`` and ``h`` are linear in the per-link masses and inertias, so a mass fault
"link k gets s times heavier" (m_k and I_k times s) is ``c(s) = sum_k s_k C_k``,
``h(s) = sum_k s_k h_k`` with per-link terms computed once (:meth:`BipedModel.link_terms`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .. import ops
from .base import RobotModel

N_JOINTS = 6
GRAVITY = 9.81  # m/s^2

# Table 1 of the paper, indexed by link 1..6 (link 7, the stance foot, is fixed and enters
# no equation). Columns: length l (m), mass m (kg), centre of mass a (m, from the link's
# *lower* joint; for the swing foot the distance b from its ankle), inertia I about the com
# (kg m^2).
_TABLE1 = {
    # link:      l      m      a      I
    1: (0.385, 7.700, 0.223, 0.010),  # stance calf
    2: (0.412, 13.20, 0.210, 0.067),  # stance thigh
    3: (0.204, 5.900, 0.070, 0.010),  # trunk (coxa)
    4: (0.412, 13.20, 0.210, 0.067),  # swing thigh
    5: (0.385, 7.700, 0.223, 0.010),  # swing calf
    6: (0.290, 8.200, 0.140, 0.028),  # swing foot
}
LINK_NAMES = ("stance calf", "stance thigh", "trunk", "swing thigh", "swing calf", "swing foot")
THETA0_PAPER = (0.37, -1.0, 0.75, -0.15, 0.56, 3.85)  # rad, the start posture of paper Sec. 5


def _check_scale(scale: Tensor, theta: Tensor) -> Tensor:
    """link_scale (6,) (one robot) or (B, 6) (one per rollout) in theta's dtype and device."""
    scale = torch.as_tensor(scale, dtype=theta.dtype, device=theta.device)
    if scale.ndim not in (1, 2) or scale.shape[-1] != N_JOINTS:
        raise ValueError(f"link_scale must have shape (B, 6) or (6,) (one factor per link), got {tuple(scale.shape)}")
    return scale


def lever_arms(length: Tensor, com: Tensor) -> Tensor:
    """Lever-arm matrix ``L`` with ``p_k = sum_j L[k, j] e(theta_j)``.

    length, com: (..., 6) link lengths l_i and com distances a_i (a_6 = b). Returns (..., 6, 6).
    """
    l1, l2, l4, l5 = length[..., 0], length[..., 1], length[..., 3], length[..., 4]
    a1, a2, a3, a4, a5, b = com.unbind(-1)
    z = torch.zeros_like(l1)
    rows = [
        [a1, z, z, z, z, z],  # stance calf com: a1 up from the ankle
        [l1, a2, z, z, z, z],  # stance thigh com: a2 up from the knee
        [l1, l2, a3, z, z, z],  # trunk com: a3 up from the hip
        [l1, l2, z, -(l4 - a4), z, z],  # swing thigh com: l4 - a4 down from the hip
        [l1, l2, z, -l4, -(l5 - a5), z],  # swing calf com: l5 - a5 down from the swing knee
        [l1, l2, z, -l4, -l5, -b],  # swing foot com: b down from the swing ankle
    ]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


@dataclass(frozen=True)
class BipedModel(RobotModel):
    """The paper's biped as a :class:`~rnnctl.robots.base.RobotModel`, in closed form.

    Its coordinates are the six absolute link angles theta (rad); joint i drives link i, and
    links and joints are numbered 1..6 as in the paper.

    Link parameters, optionally batched per rollout.

    Attributes (each of shape (6,) or (B, 6), indexed by link 1..6):
        length:  l_i, m
        mass:    m_i, kg
        com:     a_i, m from the link's lower joint (swing foot: b from its ankle)
        inertia: I_i, kg m^2 about the centre of mass
        g:       gravitational acceleration, m/s^2 (a Python float)

    Construct with :meth:`paper` for Table 1; derive faulted robots with :meth:`with_mass_scale`.
    All dynamics methods accept ``theta`` of shape (B, 6) or (6,) and broadcast against a
    parameter batch; they are vectorized over the batch and work in any dtype and on any device.
    """

    # Attributes a trace never reads (_memoized is bypassed while tracing): a package of the
    # compiled scan is not keyed by them (rnnctl.sim.package.describe).
    __untraced__ = ("_memo",)

    length: Tensor
    mass: Tensor
    com: Tensor
    inertia: Tensor
    g: float = GRAVITY

    n = N_JOINTS
    joint_names = tuple(f"theta{i}" for i in range(1, N_JOINTS + 1))
    link_names = LINK_NAMES
    name = "biped"

    def __post_init__(self) -> None:
        shapes = {}
        for name in ("length", "mass", "com", "inertia"):
            v = getattr(self, name)
            if not isinstance(v, Tensor):
                raise ValueError(f"BipedModel.{name} must be a torch.Tensor, got {type(v).__name__}")
            if v.ndim not in (1, 2) or v.shape[-1] != N_JOINTS:
                raise ValueError(f"BipedModel.{name} must have shape (6,) or (B, 6), got {tuple(v.shape)}")
            if not torch.isfinite(v).all():
                raise ValueError(f"BipedModel.{name} contains non-finite values")
            shapes[name] = tuple(v.shape)
        for name in ("length", "mass", "inertia"):
            v = getattr(self, name)
            if (v <= 0).any():
                raise ValueError(f"BipedModel.{name} must be positive for every link, got min {v.min().item():g}")
        if (self.com < 0).any() or (self.com > self.length).any():
            raise ValueError("BipedModel.com must lie within each link: 0 <= a_i <= l_i")
        if not (self.g >= 0):
            raise ValueError(f"BipedModel.g must be >= 0 m/s^2, got {self.g}")
        try:
            torch.broadcast_shapes(*shapes.values())
        except RuntimeError:
            raise ValueError(f"BipedModel parameter batch shapes do not agree: {shapes}") from None
        # Constant terms (docs/model.md §2), computed once: per-link contributions, then their sums.
        C_k, h_k = self._link_terms()
        object.__setattr__(self, "_C_k", C_k)
        object.__setattr__(self, "_h_k", h_k)
        object.__setattr__(self, "c", C_k.sum(-3))
        object.__setattr__(self, "h", h_k.sum(-2))
        object.__setattr__(self, "_memo", {})  # see _memoized

    # ----------------------------------------------------------------- construction
    @classmethod
    def paper(cls, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> "BipedModel":
        """The Table 1 robot (unbatched parameters, shape (6,))."""
        cols = list(zip(*(_TABLE1[i] for i in range(1, N_JOINTS + 1))))
        l, m, a, inertia = (torch.tensor(c, dtype=dtype, device=device) for c in cols)
        return cls(length=l, mass=m, com=a, inertia=inertia)

    def with_mass_scale(self, scale: Tensor | float) -> "BipedModel":
        """A new model with ``m_i`` and ``I_i`` multiplied by ``scale`` (6,) or (B, 6).

        A uniformly denser link (docs/model.md §2): the paper's fault "link i gets 50% heavier" is
        ``scale[i-1] = 1.5``.
        """
        scale = torch.as_tensor(scale, dtype=self.mass.dtype, device=self.mass.device)
        if scale.ndim == 0:
            scale = scale.expand(N_JOINTS)
        if scale.ndim not in (1, 2) or scale.shape[-1] != N_JOINTS:
            raise ValueError(f"mass scale must have shape (6,) or (B, 6), got {tuple(scale.shape)}")
        if not torch.isfinite(scale).all() or (scale <= 0).any():
            raise ValueError("mass scale must be finite and positive for every link")
        return BipedModel(self.length, self.mass * scale, self.com, self.inertia * scale, self.g)

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> "BipedModel":
        def cv(x: Tensor) -> Tensor:
            return x.to(dtype=dtype or x.dtype, device=device or x.device)

        return BipedModel(cv(self.length), cv(self.mass), cv(self.com), cv(self.inertia), self.g)

    @property
    def dtype(self) -> torch.dtype:
        return self.mass.dtype

    @property
    def device(self) -> torch.device:
        return self.mass.device

    def _link_terms(self) -> tuple[Tensor, Tensor]:
        L = lever_arms(self.length, self.com)  # (..., k, j)
        eye = torch.eye(N_JOINTS, dtype=L.dtype, device=L.device)
        # C_k[i, j] = m_k L[k, i] L[k, j] + I_k delta_ik delta_jk                    (..., k, 6, 6)
        C_k = self.mass[..., :, None, None] * (L[..., :, :, None] * L[..., :, None, :])  # exactly symmetric
        C_k = C_k + self.inertia[..., :, None, None] * (eye[:, :, None] * eye[:, None, :])
        # h_k[i] = g m_k L[k, i]                                                     (..., k, 6)
        h_k = self.g * self.mass[..., :, None] * L
        return C_k, h_k

    def link_terms(self) -> tuple[Tensor, Tensor]:
        """Per-link contributions ``C_k`` (..., 6, 6, 6) and ``h_k`` (..., 6, 6), index k first.

        ``c = C_k.sum(-3)`` and ``h = h_k.sum(-2)``; a mass scale s gives
        ``c(s) = einsum('...k,...kij->...ij', s, C_k)``.
        """
        return self._C_k, self._h_k

    # ------------------------------------------------------------------- dynamics
    def _memoized(self, key: str, x: Tensor, fn):
        """fn(x), reused while x is the same, unmodified tensor: the loop asks for the nominal
        and the true robot's terms at one state, and for a mass fault's constants every step
        of a phase. Not while torch.compile traces (it dedupes by itself)."""
        if ops.tracing():
            return fn(x)
        hit = self._memo.get(key)
        if hit is not None and hit[0] is x and hit[1] == x._version:
            return hit[2]
        out = fn(x)
        self._memo[key] = (x, x._version, out)
        return out

    def constants(self, link_scale: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """c (..., 6, 6) and h (..., 6) with link k's mass and inertia times link_scale[..., k]
        ((B, 6); None: the model's own): ``c(s) = sum_k s_k C_k``, ``h(s) = sum_k s_k h_k``."""
        if link_scale is None:
            return self.c, self.h
        if link_scale.ndim == 1:  # one robot
            return torch.einsum("k,...kij->...ij", link_scale, self._C_k), torch.einsum("k,...ki->...i", link_scale, self._h_k)
        if ops.tracing():  # as broadcasts and sums, which inductor fuses (it keeps a traced einsum a library call)
            return (link_scale[:, :, None, None] * self._C_k).sum(-3), (link_scale[:, :, None] * self._h_k).sum(-2)
        return self._memoized("scale", link_scale, lambda s: (torch.einsum("bk,...kij->bij", s, self._C_k),
                                                                torch.einsum("bk,...ki->bi", s, self._h_k)))

    def _split_terms(self, theta, theta_dot, link_scale, check: bool = True):
        if check:  # not in the loop's step: a check reads the tensor back (a host sync)
            self.check_state("theta", theta)
            self.check_state("theta_dot", theta_dot)
        if link_scale is not None:
            link_scale = _check_scale(link_scale, theta)
        c, h = self.constants(link_scale)
        trig = self._memoized("trig", theta, angle_terms)
        return dynamics_terms(c, h, theta, theta_dot, trig)

    def terms(self, q: Tensor, qd: Tensor, link_scale: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """M(theta) (B, 6, 6) and the bias C(theta, thd) thd + G(theta) (B, 6), N m."""
        M, Cthd, G = self._split_terms(q, qd, link_scale)
        return M, Cthd + G

    def loop_terms(self, q: Tensor, qd: Tensor, link_scale: Tensor | None = None) -> tuple[Tensor, tuple[Tensor, ...]]:
        """M and the bias in two parts, C thd then G: the closed loop's order of operations.
        Unchecked (the loop's own tensors; a check would read them back every step)."""
        M, Cthd, G = self._split_terms(q, qd, link_scale, check=False)
        return M, (Cthd, G)

    def mass_matrix(self, theta: Tensor) -> Tensor:
        """M(theta) (B, 6, 6) from theta (B, 6); (6, 6) for theta (6,)."""
        self.check_state("theta", theta)
        return mass_matrix(self.c, theta)

    def coriolis(self, theta: Tensor, theta_dot: Tensor) -> Tensor:
        """The vector C(theta, thd) thd (B, 6), N m."""
        self.check_state("theta", theta)
        self.check_state("theta_dot", theta_dot)
        return coriolis(self.c, theta, theta_dot)

    def gravity(self, theta: Tensor, link_scale: Tensor | None = None) -> Tensor:
        """G(theta) (B, 6), N m."""
        self.check_state("theta", theta)
        h = self.constants(None if link_scale is None else _check_scale(link_scale, theta))[1]
        return gravity(h, theta)

    def home(self) -> Tensor:
        """theta(0) of the paper (Sec. 5), rad."""
        return torch.tensor(THETA0_PAPER, dtype=self.dtype, device=self.device)

    def draw_points(self, q: Tensor) -> Tensor:
        """:meth:`joint_positions` (B, 8, 2)."""
        return self.joint_positions(q)

    def draw_chains(self) -> list[list[int]]:
        # stance toe-ankle-knee-hip-trunk top; hip-swing knee-ankle-foot tip
        return [[7, 0, 1, 2, 3], [2, 4, 5, 6]]

    def energy(self, theta: Tensor, theta_dot: Tensor) -> Tensor:
        """Kinetic plus potential energy (B,), J: thd^T M thd / 2 + sum_i h_i cos(theta_i)."""
        self.check_state("theta", theta)
        self.check_state("theta_dot", theta_dot)
        M = mass_matrix(self.c, theta)
        kinetic = 0.5 * torch.einsum("...i,...ij,...j->...", theta_dot, M, theta_dot)
        potential = (self.h * torch.cos(theta)).sum(-1)
        return kinetic + potential

    def com_positions(self, theta: Tensor) -> Tensor:
        """Centres of mass of links 1..6 in the x-z plane, (B, 6, 2), m."""
        self.check_state("theta", theta)
        L = lever_arms(self.length, self.com)
        e = torch.stack((torch.sin(theta), torch.cos(theta)), dim=-1)  # (B, 6, 2)
        return L @ e

    def joint_positions(self, theta: Tensor) -> Tensor:
        """Points for drawing the robot, (B, 8, 2) in the x-z plane, m.

        Order: stance ankle (origin), stance knee, hip, trunk top, swing knee, swing ankle,
        swing foot tip (``l6`` from the ankle along the foot), and the stance toe (the stance
        foot is drawn flat on the ground, ``l6`` long, forward from the ankle).
        """
        self.check_state("theta", theta)
        l = self.length
        e = torch.stack((torch.sin(theta), torch.cos(theta)), dim=-1)  # (B, 6, 2)
        ln = l[..., :, None]
        ankle = torch.zeros_like(e[..., 0, :])
        knee = ankle + ln[..., 0, :] * e[..., 0, :]
        hip = knee + ln[..., 1, :] * e[..., 1, :]
        top = hip + ln[..., 2, :] * e[..., 2, :]
        knee4 = hip - ln[..., 3, :] * e[..., 3, :]
        ankle5 = knee4 - ln[..., 4, :] * e[..., 4, :]
        tip = ankle5 - ln[..., 5, :] * e[..., 5, :]
        toe = torch.stack((ln[..., 5, 0].expand_as(ankle[..., 0]), torch.zeros_like(ankle[..., 0])), dim=-1)
        return torch.stack((ankle, knee, hip, top, knee4, ankle5, tip, toe), dim=-2)


# ----------------------------------------------------------------- functional core
# These take the constant terms c (..., 6, 6) and h (..., 6) directly, so that the plant can
# switch per rollout between nominal and faulted robots without rebuilding a model.
# cos(theta_i - theta_j) and sin(theta_i - theta_j) are expanded into products of the six
# sines and cosines: 12 transcendentals instead of 72, and M comes out exactly symmetric.


def mass_matrix(c: Tensor, theta: Tensor) -> Tensor:
    """M_ij = c_ij cos(theta_i - theta_j). c: (..., 6, 6), theta: (B, 6) -> (B, 6, 6)."""
    return c * angle_terms(theta)[0]


def coriolis(c: Tensor, theta: Tensor, theta_dot: Tensor) -> Tensor:
    """(C thd)_i = sum_j c_ij sin(theta_i - theta_j) thd_j^2, (B, 6)."""
    return dynamics_terms(c, torch.zeros_like(theta), theta, theta_dot)[1]


def gravity(h: Tensor, theta: Tensor) -> Tensor:
    """G_i = -h_i sin(theta_i), (B, 6)."""
    return -h * torch.sin(theta)


def angle_terms(theta: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """cos(theta_i - theta_j), sin(theta_i - theta_j) (B, 6, 6) and sin(theta_i) (B, 6).

    Computed once per state and shared by every model evaluated at it (nominal and true).
    """
    s, co = ops.sin_cos(theta)  # (traced: computed once, not in every loop that reads them)
    cos_d = co[..., :, None] * co[..., None, :] + s[..., :, None] * s[..., None, :]
    sin_d = s[..., :, None] * co[..., None, :] - co[..., :, None] * s[..., None, :]
    return cos_d, sin_d, s


def dynamics_terms(c: Tensor, h: Tensor, theta: Tensor, theta_dot: Tensor,
                   trig: tuple[Tensor, Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """M (B, 6, 6), C thd (B, 6) and G (B, 6) from one evaluation of the sines and cosines.

    trig: optional ``angle_terms(theta)``, to share them between models at the same state.
    """
    cos_d, sin_d, s = angle_terms(theta) if trig is None else trig
    M = c * cos_d
    Cthd = ops.matvec(c * sin_d, theta_dot * theta_dot)
    return M, Cthd, -h * s
