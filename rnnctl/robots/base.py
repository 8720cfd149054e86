"""What the controller, the plant and the faults ask of a robot: the :class:`RobotModel` protocol.

Shape legend: B batch (rollouts), n joints (generalized coordinates), L links (rigid bodies that
move), P drawing points.

A robot's joint-space dynamics are, in its own coordinates q (rad for hinges, m for slides)::

    M(q) qdd + C(q, qd) qd + G(q) = tau                                        (Eq. 1)

and all of rnnctl (the plant of Eq. 11, the computed torque of Eq. 13, the faults, the loop)
asks a robot only for ``M`` and the bias ``C(q, qd) qd + G(q)`` at a batch of states, through
:meth:`RobotModel.terms`. ``link_scale`` (B, L) multiplies each link's mass and rotational
inertia (a uniformly denser link); the dynamics are linear in them, so this is exact, and it is
the mass fault for any robot.

Two implementations ship: :class:`~rnnctl.robots.biped.BipedModel` (the paper's biped in closed
form) and :class:`~rnnctl.robots.rigid_body.RigidBodyModel` (any fixed-base tree of hinge and
slide joints, from an MJCF or URDF file). A user's own model subclasses :class:`RobotModel` and
implements ``terms``; everything else has a default.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Sequence

import torch
from torch import Tensor

from .. import ops


class RobotModel(ABC):
    """The protocol every robot implements (an abstract base class; subclass it).

    Attributes a subclass sets:
        n: number of joints (generalized coordinates).
        joint_names: n names; link_names: L names (the links that ``link_scale`` and the
            mass fault address, in order).
        name: a short name for messages and figures.

    Coordinates are the model's own (the biped's absolute link angles, an MJCF model's joint
    angles ``q - qpos0`` about each joint's axis); every vector and matrix below is in them.
    """

    n: int
    joint_names: tuple[str, ...]
    link_names: tuple[str, ...]
    name: str = "robot"

    # ------------------------------------------------------------------ required
    @abstractmethod
    def terms(self, q: Tensor, qd: Tensor, link_scale: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """M(q) (B, n, n) and the bias C(q, qd) qd + G(q) (B, n), N m (N for slides).

        q, qd: (B, n) or (n,) joint positions and velocities; link_scale: None or (B, L) or
        (L,) factors on each link's mass and inertia (the true robot under a mass fault).
        """

    @property
    @abstractmethod
    def dtype(self) -> torch.dtype: ...

    @property
    @abstractmethod
    def device(self) -> torch.device: ...

    @abstractmethod
    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> "RobotModel":
        """The same robot with its parameters in another dtype or on another device."""

    # ------------------------------------------------------------------ defaults
    @property
    def n_links(self) -> int:
        return len(self.link_names)

    def gravity(self, q: Tensor, link_scale: Tensor | None = None) -> Tensor:
        """G(q) (B, n): the bias at rest."""
        return self.terms(q, torch.zeros_like(q), link_scale)[1]

    def loop_terms(self, q: Tensor, qd: Tensor, link_scale: Tensor | None = None) -> tuple[Tensor, tuple[Tensor, ...]]:
        """M and the bias as a tuple of parts that add up to it, in the order the closed loop
        adds them (Eq. 13) and subtracts them (Eq. 11). Default: one part, the bias. A model
        with a closed form may split it (the biped: C qd, then G) to keep its own order of
        floating-point operations. The loop calls this every step with its own tensors, so
        an implementation should skip input checks that read tensors back (``.all()``,
        ``.item()``): they cost a host sync per step and stop torch.compile."""
        M, bias = self.terms(q, qd, link_scale)
        return M, (bias,)

    def solve(self, M: Tensor, rhs: Tensor) -> Tensor:
        """x = M^-1 rhs for this robot's M (B, n, n) and rhs (B, n): how the plant of Eq. 11
        inverts it. Default: Cholesky (rnnctl.ops.solve_spd; NaN in a rollout's row where its
        M is not positive definite). A model with a structured M may do better."""
        return ops.solve_spd(M, rhs)

    def home(self) -> Tensor | None:
        """A rest posture (n,) for default trajectories, or None."""
        return None

    def joint_range(self) -> Tensor | None:
        """(n, 2) lower and upper joint limits in the model's coordinates, or None (unlimited)."""
        return None

    def can_draw(self) -> bool:
        """Whether :meth:`draw_points` is implemented (the posture filmstrip needs it)."""
        return type(self).draw_points is not RobotModel.draw_points

    def draw_points(self, q: Tensor) -> Tensor:
        """Points for drawing the robot in the x-z plane (B, P, 2), m; see :meth:`draw_chains`."""
        raise NotImplementedError(f"{type(self).__name__} cannot draw itself")

    def draw_chains(self) -> list[list[int]]:
        """Polylines through :meth:`draw_points` (indices), drawn as the robot's links."""
        return []

    # ------------------------------------------------------------------ checks
    def check_state(self, name: str, x: Tensor) -> None:
        """ValueError unless x is a finite (B, n) or (n,) tensor."""
        n = self.n
        if not isinstance(x, Tensor):
            raise ValueError(f"{name} must be a torch.Tensor of shape (B, {n}) or ({n},), got {type(x).__name__}")
        if x.ndim not in (1, 2) or x.shape[-1] != n:
            raise ValueError(f"{name} must have shape (B, {n}) or ({n},) for {self.name} ({n} joints), "
                             f"got {tuple(x.shape)}")
        if not torch.isfinite(x).all():
            raise ValueError(f"{name} contains non-finite values (NaN or inf); pass finite joint states")

    def index_of(self, kind: str, items: Sequence[int | str]) -> list[int]:
        """0-based indices of joints or links (kind "joint" or "link"); see :func:`resolve_indices`."""
        return resolve_indices(kind, items, self.joint_names if kind == "joint" else self.link_names, self.name)


def resolve_indices(kind: str, items: Sequence[int | str], names: Sequence[str], robot: str) -> list[int]:
    """0-based indices of the joints or links named in items: a 1-based number (the paper's
    numbering), a negative number (from the end: -1 is the last) or a name. ValueError naming
    what exists."""
    count = len(names)
    out = []
    for it in items:
        if isinstance(it, str):
            if it not in names:
                raise ValueError(f"{robot} has no {kind} named {it!r}; its {kind}s are {list(names)}")
            out.append(list(names).index(it))
        elif isinstance(it, int) and not isinstance(it, bool) and 1 <= it <= count:
            out.append(it - 1)
        elif isinstance(it, int) and not isinstance(it, bool) and -count <= it <= -1:
            out.append(count + it)
        else:
            raise ValueError(f"{kind} {it!r} does not exist on {robot}: number its {kind}s 1..{count} (-1 for the "
                             f"last) or name them: {list(names)}")
    if not out:
        raise ValueError(f"name at least one {kind} of {robot}")
    return out


def as_batch(x: Tensor) -> tuple[Tensor, bool]:
    """(B, n) view of x and whether x was unbatched (n,)."""
    return (x.unsqueeze(0), True) if x.ndim == 1 else (x, False)
