"""The rigid-body model's M(q) and bias written by hand, for the replay's compiled iteration
and the compiled scan (rnnctl.sim.scan.HAND_RIGID, HAND_SCAN, on by default; issue 18,
docs/speed.md).

What: rnnctl.robots.rigid_body.RigidBodyModel's ``loop_terms`` (CRBA's M, RNEA's bias), computed
by ``rigid.cpp`` with the robot's tree and parameters built in as constants.

Why: traced as broadcasts and sums (so that inductor fuses them and the replay takes the step),
the Panda's two calls of these terms per step (the controller's nominal robot, the plant's true
one) were about half of the step's graph, and its cold compile was twice the 30 s target.

How: as rnnctl.sim.nest, an op, ``rnnctl::rigid_terms``, that writes M and the bias into
buffers the traced step allocates, and whose CPU implementation calls ``kernel`` of a library
built for the robot, dtype and batch (:func:`library`; on a background thread while the step
is traced, :func:`prefetch`), noted while a tape records (rnnctl.sim.handwritten). The compiled
scan calls the same kernel through ``rnnctl::rigid_terms_call`` (C++, calls.cpp: inductor's C++
loop calls it every step), given the kernel's id (:func:`kernel_id`). The loop reaches
them through :class:`HandWritten`, which :func:`hand_written_loops` puts in place of a loop's
robots for the replay's iteration and the compiled scan (rnnctl.sim.scan; it also gives the
plant rnnctl.sim.solve's solve); eagerly, and in the packages and the compiled step, the model
computes its own terms. The sums are taken in another order than the model's own (ulps):
tests/test_rigid.py checks the kernel against the model to 1e-13.
"""
from __future__ import annotations

import copy
import ctypes
import hashlib
import threading
from pathlib import Path

import torch
from torch import Tensor

from .. import ops
from ..robots.base import RobotModel
from ..robots.rigid_body import HINGE, RigidBodyModel
from . import handwritten
from . import solve as spd
from .handwritten import DTYPES, supported
from .pool import cache_dir

SOURCE = Path(__file__).with_name("rigid.cpp")
OP = "rnnctl::rigid_terms"  # (rnnctl.sim.replay.HAND_WRITTEN_OPS names it as the graph does)

_build_lock = threading.Lock()
_libs: dict[tuple, tuple[str, ctypes.CDLL]] = {}
_sources: dict[str, tuple[str, int, int]] = {}  # a robot's key -> (its constants as C++, n, L) (robot_key)


def _array(name: str, ctype: str, values, dims: tuple[int, ...]) -> str:
    """A C++ constant array of ``values`` (nested lists) with exact literals."""
    def lit(v) -> str:
        return float(v).hex() if ctype == "T" else str(int(v))

    def flat(v):
        return [x for y in v for x in flat(y)] if isinstance(v, (list, tuple)) else [v]

    body = ", ".join(lit(v) for v in flat(values))
    shape = "".join(f"[{d}]" for d in dims)
    return f"constexpr {ctype} {name}{shape} = {{{body}}};"


def robot_source(model: RigidBodyModel) -> str:
    """The robot's tree and parameters as C++ constants, in the model's dtype (the values the
    model computes with: its rotations R_rel, its axes' [a]x and their squares)."""
    tree, L, n = model._tree, model.n_links, model.n
    c = lambda t: t.detach().cpu().tolist()  # noqa: E731
    damping = c(model.damping) if model.include_damping else [0.0] * n
    lines = [
        f"constexpr int NL = {L}, NJ = {n};",
        "#define RNNCTL_DAMPED " + ("1" if model.include_damping else "0"),
        _array("PARENT", "int", list(model.parent), (L,)),
        _array("JOINT", "int", list(model.joint), (L,)),
        _array("OWNER", "int", tree["owner"], (n,)),
        _array("HINGE", "int", [t == HINGE for t in model.joint_type], (n,)),
        _array("DOF_ANC", "int", c(tree["dof_anc"]), (n, n)),
        _array("RREL", "T", c(tree["R_rel"]), (L, 9)),
        _array("POS", "T", c(model.pos), (L, 3)),
        _array("AXIS", "T", c(model.axis), (n, 3)),
        _array("ANCHOR", "T", c(model.anchor), (n, 3)),
        _array("K", "T", c(tree["axis_K"]), (n, 9)),
        _array("KK", "T", c(tree["axis_KK"]), (n, 9)),
        _array("QPOS0", "T", c(model.qpos0), (n,)),
        _array("MASS", "T", c(model.mass), (L,)),
        _array("COM", "T", c(model.com), (L, 3)),
        _array("INERTIA", "T", c(model.inertia), (L, 9)),
        _array("ARMATURE", "T", c(model.armature), (n,)),
        _array("DAMPING", "T", damping, (n,)),
        _array("GRAVITY", "T", c(model.gravity_vec), (3,)),
    ]
    return f"// {model.name}, {model.dtype}\n" + "\n".join(lines) + "\n"


def robot_key(model: RigidBodyModel) -> str:
    """The robot's key (a digest of :func:`robot_source`), registered for the op."""
    src = robot_source(model)
    key = f"{model.name}-{hashlib.sha256(src.encode()).hexdigest()[:16]}"
    with _build_lock:
        _sources[key] = (src, model.n, model.n_links)
    return key


def library(key: str, dtype: torch.dtype, batch: int) -> tuple[str, ctypes.CDLL]:
    """(path, library) of rigid.cpp built for the robot ``key`` (:func:`robot_key`), the dtype
    and the batch (a second or two of the C++ compiler; kept in rnnctl's cache)."""
    lib_key = (key, dtype, batch, cache_dir())  # (a library in another cache may be gone: tests' caches)
    with _build_lock:
        if lib_key not in _libs:
            _libs[lib_key] = handwritten.build("rigid", _source(key, dtype, batch), n_args=len(ARG_TYPES))
        return _libs[lib_key]


def kernel_id(key: str, dtype: torch.dtype, batch: int) -> int:
    """The id of :func:`library`'s kernel for the _call op (rnnctl.sim.handwritten.kernel_id)."""
    return handwritten.kernel_id("rigid", _source(key, dtype, batch))


def _source(key: str, dtype: torch.dtype, batch: int) -> bytes:
    """rigid.cpp for the robot ``key``, the dtype and the batch: its constants ahead of its text."""
    if key not in _sources:
        raise ValueError(f"{OP}: no robot {key!r} (rnnctl.sim.rigid.robot_key registers one)")
    head = (f"#define RNNCTL_T {DTYPES[dtype]}\n#define RNNCTL_B {batch}\n"
            f"namespace {{\nusing T = RNNCTL_T;\n{_sources[key][0]}}}\n")
    return head.encode() + SOURCE.read_bytes()


def prefetch(keys, dtype: torch.dtype, batch: int) -> None:
    """Build the robots' libraries on a background thread (while dynamo traces the step that
    calls them: the build then costs a cold compile nothing on a second core)."""
    for key in dict.fromkeys(keys):
        handwritten.in_background("rnnctl-rigid-build", library, key, dtype, batch)


# The kernel's arguments (q, qd, scale read; M, bias written), as the replay's tape notes
# inductor's kernels' types: only "const" matters (a written buffer must be the step's own).
ARG_TYPES = ["const T*"] * 3 + ["T*"] * 2


def rigid_terms(q: Tensor, qd: Tensor, scale: Tensor, M: Tensor, bias: Tensor, robot: str) -> None:
    """Writes M (B, n, n) and the bias (B, n) of the robot ``robot`` (:func:`robot_key`) at q,
    qd (B, n), with link scales (B, L) (ones: the robot as it is): rigid.cpp's kernel."""
    if robot not in _sources:
        raise ValueError(f"{OP}: no robot {robot!r} (rnnctl.sim.rigid.robot_key registers one)")
    _, n, links = _sources[robot]
    B = q.shape[0] if q.dim() == 2 else -1
    want = {"q": (q, (B, n)), "qd": (qd, (B, n)), "scale": (scale, (B, links)), "M": (M, (B, n, n)),
            "bias": (bias, (B, n))}
    handwritten.check_buffers(OP, want, "q", f" for {robot} ({n} joints, {links} links)")
    path, lib = library(robot, q.dtype, B)
    args = (q, qd, scale, M, bias)
    handwritten.noted(OP, ARG_TYPES, path, args)
    lib.kernel(*(t.data_ptr() for t in args))


handwritten.define(OP, "(Tensor q, Tensor qd, Tensor scale, Tensor(a!) M, Tensor(b!) bias, str robot) -> ()",
                   rigid_terms)


class HandWritten(RobotModel):
    """The robot as the replay's iteration and the compiled scan compute it: while traced, its
    ``loop_terms`` are the rigid-body kernel's (``terms``, a RigidBodyModel only) and its
    ``solve`` the Cholesky kernel's (``solve``, rnnctl.sim.solve), called through the ops the
    replay records (rnnctl::rigid_terms, ...) or, ``calls``, through their C++ "_call" ops
    (rnnctl.sim.handwritten.CALL_OPS: inductor's C++ loop calls them); eagerly, and for
    everything else, the model's own (:func:`hand_written_loops`)."""

    def __init__(self, model: RobotModel, terms: bool = True, solve: bool = True, calls: bool = False):
        self.model = model
        self.n, self.joint_names, self.link_names, self.name = model.n, model.joint_names, model.link_names, model.name
        self.key = robot_key(model) if terms and isinstance(model, RigidBodyModel) else None
        self.hand_solve = bool(solve) and type(model).solve is RobotModel.solve  # (a model's own solve is its own)
        self.calls = bool(calls)
        # with calls: "terms", "solve" -> (kernel id, element counts) of the _call ops (at_batch)
        self.kernels: dict[str, tuple[int, tuple[int, ...]]] = {}
        self.batch: int | None = None  # (at_batch's)

    @property
    def dtype(self) -> torch.dtype:
        return self.model.dtype

    @property
    def device(self) -> torch.device:
        return self.model.device

    def to(self, dtype=None, device=None) -> "HandWritten":
        out = HandWritten(self.model.to(dtype, device), self.key is not None, self.hand_solve, self.calls)
        if self.batch is not None:
            out.at_batch(self.batch)
        return out

    def terms(self, q: Tensor, qd: Tensor, link_scale: Tensor | None = None) -> tuple[Tensor, Tensor]:
        return self.model.terms(q, qd, link_scale)

    def _traced(self, x: Tensor) -> bool:
        return ops.tracing() and supported(x.dtype, x.device) and x.dim() == 2

    def loop_terms(self, q: Tensor, qd: Tensor, link_scale: Tensor | None = None) -> tuple[Tensor, tuple[Tensor, ...]]:
        if self.key is None or not self._traced(q):
            return self.model.loop_terms(q, qd, link_scale)
        B, n = q.shape
        if link_scale is None:  # (times 1 is exact: the robot as it is)
            scale = torch.ones((B, self.n_links), dtype=q.dtype, device=q.device)
        else:
            scale = link_scale.to(q.dtype).expand(B, self.n_links).contiguous()
        M = torch.empty((B, n, n), dtype=q.dtype, device=q.device)
        bias = torch.empty((B, n), dtype=q.dtype, device=q.device)
        args = (q.contiguous(), qd.expand(B, n).contiguous(), scale, M, bias)
        if self.calls:
            torch.ops.rnnctl.rigid_terms_call(*args, self.kernels["terms"][0])
        else:
            torch.ops.rnnctl.rigid_terms(*args, self.key)
        return M, (bias,)

    def solve(self, M: Tensor, rhs: Tensor) -> Tensor:
        if not (self.hand_solve and self._traced(rhs)):
            return self.model.solve(M, rhs)
        return spd.solve(M, rhs, self.kernels["solve"][0] if self.calls else None)

    def at_batch(self, batch: int) -> None:
        """Name the kernels of this batch for the _call ops (their ids: computed here, not while
        traced), without building them (:meth:`build`)."""
        B, n, L = batch, self.n, self.n_links
        self.batch, self.kernels = B, {}
        if self.key is not None:
            self.kernels["terms"] = (kernel_id(self.key, self.dtype, B), (B * n, B * n, B * L, B * n * n, B * n))
        if self.hand_solve:
            self.kernels["solve"] = (spd.kernel_id(self.dtype, B, n), (B * n * n, B * n, B * n))

    def build(self) -> None:
        """Build (or wait for) the libraries of :meth:`at_batch`'s kernels and register them for
        the _call ops, which find a kernel by its id: before the first call of a program that
        calls them."""
        if "terms" in self.kernels:
            handwritten.register_kernel(library(self.key, self.dtype, self.batch)[0], *self.kernels["terms"])
        if "solve" in self.kernels:
            handwritten.register_kernel(spd.library(self.dtype, self.batch, self.n)[0], *self.kernels["solve"])


def hand_written_loops(loops: list, terms: bool = True, solve: bool = True, nest: bool = False,
                       calls: bool = False) -> list:
    """Shallow copies of the ClosedLoops (a batch's chunks: rnnctl.sim.scan) whose robots (the
    true one, the controller's nominal one) are :class:`HandWritten` (``terms``: a rigid-body
    model's M and bias; ``solve``: the plant's solve), one wrapper for each model the loops
    share, their libraries building on a background thread (for the first loop's batch: a
    batch's chunks are of one size), and whose ``hand_nest`` says whether the scan's body
    computes the network's sensitivity by rnnctl.sim.nest (``nest``); ``calls``: through the
    kernels' C++ "_call" ops (``hand_calls``: the compiled scan's), not the ops the replay
    records. The loops themselves where none applies (no CPU float dtype, or all off)."""
    if not loops or not (terms or solve or nest) or not supported(loops[0].model.dtype, loops[0].model.device):
        return list(loops)
    made: dict[int, HandWritten] = {}

    def hand(model):
        if id(model) not in made:
            made[id(model)] = HandWritten(model, terms, solve, calls)
        return made[id(model)]

    out = []
    for loop in loops:
        copied = copy.copy(loop)
        copied.hand_nest, copied.hand_calls = bool(nest), bool(calls)
        if terms or solve:
            copied.base = hand(loop.base)
            copied.controller = copy.copy(loop.controller)
            copied.controller.model = hand(loop.controller.model)
        out.append(copied)
    first = loops[0]
    if calls:
        for m in made.values():
            m.at_batch(first.batch)
    prefetch([m.key for m in made.values() if m.key is not None], first.model.dtype, first.batch)
    if solve:
        spd.prefetch(first.model.dtype, first.batch, first.n)
    return out


def hand_written_loop(loop, terms: bool = True, solve: bool = True, nest: bool = False):
    """:func:`hand_written_loops` of one loop."""
    return hand_written_loops([loop], terms, solve, nest)[0]
