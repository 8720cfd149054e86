"""Rigid-body dynamics of fixed-base kinematic trees of hinge and slide joints, batched in torch.

Shape legend: B batch (states), n joints (one degree of freedom each), L links (the bodies
that move), 6 spatial vectors (angular part first).

Everything is written in the world frame, with spatial (Plucker) vectors about the world
origin, so no coordinate transform is needed between bodies (docs/model.md §6):

* joint i, on link b(i), has the motion vector ``S_i = (a_i, p_i x a_i)`` for a hinge of
  world axis a_i through the world point p_i, and ``S_i = (0, a_i)`` for a slide;
* link b has the spatial inertia about the origin, with com c, mass m and rotational
  inertia I_c about its com (world axes), ``I_b = [[I_c - m [c]x [c]x, m [c]x], [-m [c]x, m 1]]``;
* velocities ``V_b = sum_{i in anc(b)} S_i qd_i``, and, at qdd = 0, accelerations
  ``A_b = A_0 + sum_{i in anc(b)} V_b(i) x S_i qd_i`` with ``A_0 = (0, -g)`` (gravity as a
  base acceleration), where anc(b) are the joints on the path from the root to link b;
* recursive Newton-Euler (RNEA): ``f_b = I_b A_b + V_b x* I_b V_b``, the bias
  ``C(q, qd) qd + G(q)`` is ``S_i . sum_{d in sub(b(i))} f_d``;
* composite rigid bodies (CRBA): ``M_ij = S_i . (sum_{d in sub(b(j))} I_d) S_j`` for joint i
  on the path to joint j, and symmetric; plus each joint's armature on the diagonal.

The sums over ancestors and subtrees are products with constant 0/1 matrices of the tree, so
only the forward kinematics (a rotation per link along the tree) runs as a Python loop over
links. The conventions are MuJoCo's (checked against ``mj_fullM`` and ``qfrc_bias``): a hinge
turns by ``q - qpos0`` about its axis through its position, both in the child body's frame;
quaternions are (w, x, y, z); a body's inertia is ``R(iquat) diag(inertia) R(iquat)^T`` at
``ipos``. Joint damping, when the model includes it, adds ``damping * qd`` to the bias;
frictionloss, limits and contacts are not part of these dynamics.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from .. import ops
from .base import RobotModel, as_batch

HINGE, SLIDE = "hinge", "slide"


def quat_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) in (w, x, y, z) order."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def skew(v: Tensor) -> Tensor:
    """[v]x (..., 3, 3), with [v]x w = v x w."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)], -2)


def axis_angle(axis: Tensor, angle: Tensor) -> Tensor:
    """Rotation (B, 3, 3) by angle (B,) rad about the unit axis (3,) (Rodrigues)."""
    K = skew(axis)  # (3, 3)
    return _rodrigues(K, K @ K, torch.eye(3, dtype=axis.dtype, device=axis.device), angle)


def _rodrigues(K: Tensor, KK: Tensor, eye: Tensor, angle: Tensor) -> Tensor:
    """axis_angle from the axis's [a]x = K, K K and the identity, given (a model's constants,
    so that a traced step does not build them again for every joint)."""
    s, c = torch.sin(angle)[:, None, None], torch.cos(angle)[:, None, None]
    return eye + s * K + (1 - c) * KK


def _rotate(R: Tensor, v: Tensor) -> Tensor:
    """R v for rotations R (..., 3, 3) and one vector v (3,): ``R @ v`` eager, a fusable
    broadcast and sum traced (rnnctl.ops)."""
    return (R * v).sum(-1) if ops.tracing() else R @ v


def _cross_motion(V: Tensor, X: Tensor) -> Tensor:
    """V x X for spatial motion vectors (..., 6): (w x x_a, w x x_l + v x x_a)."""
    w, v = V[..., :3], V[..., 3:]
    xa, xl = X[..., :3], X[..., 3:]
    return torch.cat((torch.linalg.cross(w, xa), torch.linalg.cross(w, xl) + torch.linalg.cross(v, xa)), -1)


def _cross_force(V: Tensor, F: Tensor) -> Tensor:
    """V x* F for a motion V and a force F = (n, f) (..., 6): (w x n + v x f, w x f)."""
    w, v = V[..., :3], V[..., 3:]
    n, f = F[..., :3], F[..., 3:]
    return torch.cat((torch.linalg.cross(w, n) + torch.linalg.cross(v, f), torch.linalg.cross(w, f)), -1)


@dataclass(frozen=True, eq=False)
class RigidBodyModel(RobotModel):
    """A fixed-base tree of L links and n one-dof joints (hinge or slide), as a RobotModel.

    Build it with :func:`rnnctl.load_mjcf` (MJCF or URDF, through MuJoCo's compiler); the
    fields are plain tensors, per link unless said (the link's frame relative to its parent's
    at the joint's zero, its joint in its own frame, its inertia about its com):

        parent: L ints, the parent link (-1: the fixed base; a link's parent comes before it)
        pos (L, 3), quat (L, 4): frame offset (m) and rotation (w, x, y, z) in the parent frame
        joint: L ints, the link's joint (-1: welded to its parent); joint_type: n of
            "hinge" / "slide"; axis (n, 3), anchor (n, 3): in the link's frame; qpos0 (n,)
        mass (L,), com (L, 3), inertia (L, 3, 3): kg, m in the link frame, kg m^2 about the com
        armature (n,), damping (n,): rotor inertia added to M's diagonal and viscous damping
            (N m s/rad); damping enters the bias only with ``include_damping``
        gravity (3,): m/s^2, world frame; range_ (n, 2) or None: joint limits; home_ (n,) or None

    Differentiable in q, qd and every tensor field; any dtype and device (``to``).
    """

    parent: tuple[int, ...]
    pos: Tensor
    quat: Tensor
    joint: tuple[int, ...]
    joint_type: tuple[str, ...]
    axis: Tensor
    anchor: Tensor
    qpos0: Tensor
    mass: Tensor
    com: Tensor
    inertia: Tensor
    armature: Tensor
    damping: Tensor
    gravity_vec: Tensor
    joint_names: tuple[str, ...]
    link_names: tuple[str, ...]
    name: str = "robot"
    range_: Tensor | None = None
    home_: Tensor | None = None
    include_damping: bool = False
    _tree: dict = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        L, n = len(self.parent), len(self.joint_type)
        if len(self.link_names) != L or len(self.joint_names) != n or len(self.joint) != L:
            raise ValueError("RigidBodyModel: parent, joint and link_names need one entry per link, joint_type and "
                             "joint_names one per joint")
        if any(p >= b for b, p in enumerate(self.parent)):
            raise ValueError("RigidBodyModel: every link's parent must come before it (topological order)")
        owner = [-1] * n  # b(i): the link of joint i
        for b, j in enumerate(self.joint):
            if j >= 0:
                if owner[j] >= 0:
                    raise ValueError(f"RigidBodyModel: joint {self.joint_names[j]!r} is on two links")
                owner[j] = b
        if min(owner, default=0) < 0:
            raise ValueError("RigidBodyModel: every joint must belong to a link")
        bad = [t for t in self.joint_type if t not in (HINGE, SLIDE)]
        if bad:
            raise ValueError(f"RigidBodyModel supports hinge and slide joints, got {bad}")
        # anc[b, d]: link b is d or on the path from the root to d.
        anc = torch.zeros(L, L, dtype=torch.float64)
        for d in range(L):
            b = d
            while b >= 0:
                anc[b, d] = 1.0
                b = self.parent[b]
        fk = {"dtype": self.mass.dtype, "device": self.mass.device}
        K = skew(self.axis).detach()  # each joint axis's [a]x (n, 3, 3)
        owner_t = torch.tensor(owner, device=self.mass.device)
        tree = {
            "owner": owner, "owner_t": owner_t,
            # joint_anc[b, i]: joint i lies on the path to link b (moves it)
            "joint_anc": anc[owner_t.cpu()].T.contiguous().to(**fk),
            "sub": anc.to(**fk),  # sub[b, d]: link d is in the subtree of link b
            # dof_anc[i, j]: joint i lies on the path to joint j (i = j included)
            "dof_anc": anc[owner_t.cpu()][:, owner_t.cpu()].to(**fk),
            "R_rel": quat_to_matrix(self.quat),
            # each joint axis's [a]x, its square and the identity, for axis_angle (constants)
            "axis_K": K, "axis_KK": K @ K, "eye3": torch.eye(3, **fk),
            "hinge": torch.tensor([t == HINGE for t in self.joint_type], device=self.mass.device)[:, None],
        }
        object.__setattr__(self, "_tree", tree)

    # ----------------------------------------------------------------- protocol
    @property
    def n(self) -> int:  # type: ignore[override]
        return len(self.joint_type)

    @property
    def dtype(self) -> torch.dtype:
        return self.mass.dtype

    @property
    def device(self) -> torch.device:
        return self.mass.device

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> "RigidBodyModel":
        def cv(x):
            return None if x is None else x.to(dtype=dtype or x.dtype, device=device or x.device)

        names = ("pos", "quat", "axis", "anchor", "qpos0", "mass", "com", "inertia", "armature", "damping",
                 "gravity_vec", "range_", "home_")
        return replace(self, **{k: cv(getattr(self, k)) for k in names})

    def with_mass_scale(self, scale: Tensor) -> "RigidBodyModel":
        """A new model with each link's mass and inertia times scale (L,) (a denser link)."""
        s = torch.as_tensor(scale, dtype=self.dtype, device=self.device)
        if s.shape != (self.n_links,) or not bool(torch.isfinite(s).all()) or bool((s <= 0).any()):
            raise ValueError(f"mass scale must be {self.n_links} positive factors (one per link: {list(self.link_names)}), "
                             f"got {s.tolist() if s.numel() <= 16 else tuple(s.shape)}")
        return replace(self, mass=self.mass * s, inertia=self.inertia * s[:, None, None])

    def with_damping(self, include: bool = True) -> "RigidBodyModel":
        """The same robot with (or without) its joint damping in the bias."""
        return replace(self, include_damping=bool(include))

    def home(self) -> Tensor | None:
        return self.home_

    def joint_range(self) -> Tensor | None:
        return self.range_

    # -------------------------------------------------------------- kinematics
    def kinematics(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """World rotations (B, L, 3, 3) and origins (B, L, 3) of the link frames at q (B, n)."""
        tree, B = self._tree, q.shape[0]
        R_rel = tree["R_rel"]
        eye = torch.eye(3, dtype=q.dtype, device=q.device).expand(B, 3, 3)
        zero = torch.zeros(B, 3, dtype=q.dtype, device=q.device)
        Rs: list[Tensor] = []
        xs: list[Tensor] = []
        for b, p in enumerate(self.parent):
            Rp, xp = (eye, zero) if p < 0 else (Rs[p], xs[p])
            R0 = ops.matmul(Rp, R_rel[b])
            x0 = xp + ops.matmul(Rp, self.pos[b].unsqueeze(-1)).squeeze(-1)
            j = self.joint[b]
            if j < 0:
                R, x = R0, x0
            elif self.joint_type[j] == HINGE:
                # Rotate about the axis through the joint's anchor (both in the link frame).
                angle = q[:, j] - self.qpos0[j]
                # traced, the axis's constants come from the tree (eager: from the axis itself,
                # so that a gradient reaches a field that requires one)
                rot = _rodrigues(tree["axis_K"][j], tree["axis_KK"][j], tree["eye3"], angle) if ops.tracing() \
                    else axis_angle(self.axis[j], angle)
                R = ops.matmul(R0, rot)
                x = x0 + (_rotate(R0, self.anchor[j]) - _rotate(R, self.anchor[j]))
            else:
                R = R0
                x = x0 + _rotate(R0, self.axis[j]) * (q[:, j] - self.qpos0[j]).unsqueeze(-1)
            Rs.append(R)
            xs.append(x)
        return torch.stack(Rs, 1), torch.stack(xs, 1)

    def _motion_and_inertia(self, q: Tensor, link_scale: Tensor | None) -> tuple[Tensor, Tensor]:
        """Joint motion vectors S (B, n, 6) and link spatial inertias about the origin (B, L, 6, 6)."""
        R, x = self.kinematics(q)
        own = self._tree["owner_t"]
        Rj, xj = R[:, own], x[:, own]  # (B, n, 3, 3), (B, n, 3): each joint's link frame
        a = ops.matmul(Rj, self.axis.unsqueeze(-1)).squeeze(-1)  # world axes (B, n, 3)
        p = xj + ops.matmul(Rj, self.anchor.unsqueeze(-1)).squeeze(-1)  # world anchors
        S = torch.where(self._tree["hinge"], torch.cat((a, torch.linalg.cross(p, a)), -1), torch.cat((torch.zeros_like(a), a), -1))
        c = x + ops.matmul(R, self.com.unsqueeze(-1)).squeeze(-1)  # world coms (B, L, 3)
        Ic = ops.matmul(ops.matmul(R, self.inertia), R.transpose(-1, -2))  # about the com, world axes
        m = self.mass.expand(q.shape[0], -1)
        if link_scale is not None:
            Ic = Ic * link_scale[..., None, None]
            m = m * link_scale
        cx = skew(c)
        mcx = m[..., None, None] * cx
        top = torch.cat((Ic - ops.matmul(mcx, cx), mcx), -1)
        eye = torch.eye(3, dtype=q.dtype, device=q.device)
        bottom = torch.cat((-mcx, m[..., None, None] * eye), -1)
        return S, torch.cat((top, bottom), -2)

    def terms(self, q: Tensor, qd: Tensor, link_scale: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """M(q) (B, n, n) by CRBA and the bias C(q, qd) qd + G(q) (+ damping qd) (B, n) by RNEA."""
        self.check_state("q", q)
        self.check_state("qd", qd)
        return self._terms(q, qd, link_scale)

    def loop_terms(self, q: Tensor, qd: Tensor, link_scale: Tensor | None = None) -> tuple[Tensor, tuple[Tensor, ...]]:
        """M and the bias as one part, unchecked (the loop's step: no host sync)."""
        M, bias = self._terms(q, qd, link_scale)
        return M, (bias,)

    def _terms(self, q: Tensor, qd: Tensor, link_scale: Tensor | None) -> tuple[Tensor, Tensor]:
        q2, single = as_batch(q)
        qd2, _ = as_batch(qd)
        B = max(q2.shape[0], qd2.shape[0])
        q2, qd2 = q2.expand(B, -1), qd2.expand(B, -1)
        scale = self._check_scale(link_scale, B, q2)
        tree = self._tree
        S, I = self._motion_and_inertia(q2, scale)
        # CRBA: composite inertias of every subtree, then M_ij = S_i . Ic_b(j) S_j on one path.
        Icomp = ops.einsum("bd,Bdxy->Bbxy", tree["sub"], I)[:, tree["owner_t"]]  # (B, n, 6, 6)
        F = ops.matmul(Icomp, S.unsqueeze(-1)).squeeze(-1)  # (B, n, 6)
        G = ops.einsum("Bix,Bjx->Bij", S, F) * tree["dof_anc"]  # upper: i on the path to j
        M = G + G.transpose(-1, -2) - torch.diag_embed(torch.diagonal(G, dim1=-2, dim2=-1))
        M = M + torch.diag_embed(self.armature.expand(B, -1))
        # RNEA at qdd = 0 with gravity as the base's acceleration.
        Sqd = S * qd2.unsqueeze(-1)
        V = ops.einsum("bi,Bix->Bbx", tree["joint_anc"], Sqd)  # (B, L, 6)
        a0 = torch.cat((torch.zeros_like(self.gravity_vec), -self.gravity_vec))
        A = a0 + ops.einsum("bi,Bix->Bbx", tree["joint_anc"], _cross_motion(V[:, tree["owner_t"]], Sqd))
        IV = ops.matmul(I, V.unsqueeze(-1)).squeeze(-1)
        f = ops.matmul(I, A.unsqueeze(-1)).squeeze(-1) + _cross_force(V, IV)  # (B, L, 6)
        Fsub = ops.einsum("bd,Bdx->Bbx", tree["sub"], f)[:, tree["owner_t"]]  # (B, n, 6)
        bias = (S * Fsub).sum(-1)
        if self.include_damping:
            bias = bias + self.damping * qd2
        if single:
            return M[0], bias[0]
        return M, bias

    def _check_scale(self, link_scale, B: int, q: Tensor) -> Tensor | None:
        if link_scale is None:
            return None
        s = torch.as_tensor(link_scale, dtype=q.dtype, device=q.device)
        if s.ndim == 1:
            s = s.unsqueeze(0)
        if s.ndim != 2 or s.shape[-1] != self.n_links or s.shape[0] not in (1, B):
            raise ValueError(f"link_scale must have shape (B, {self.n_links}) or ({self.n_links},) (one factor per "
                             f"link of {self.name}: {list(self.link_names)}), got {tuple(s.shape)}")
        return s.expand(B, -1)

    # ------------------------------------------------------------------ drawing
    def draw_points(self, q: Tensor) -> Tensor:
        """The base and every link origin, projected on the x-z plane (B, L + 1, 2), m."""
        q2, single = as_batch(q)
        _, x = self.kinematics(q2)
        pts = torch.cat((torch.zeros_like(x[:, :1]), x), 1)[..., [0, 2]]
        return pts[0] if single else pts

    def draw_chains(self) -> list[list[int]]:
        # One polyline from the base (point 0) to each leaf link (point b + 1).
        leaves = [b for b in range(len(self.parent)) if b not in self.parent]
        chains = []
        for leaf in leaves:
            path, b = [], leaf
            while b >= 0:
                path.append(b + 1)
                b = self.parent[b]
            chains.append([0] + path[::-1])
        return chains
