"""The plant's solve x = M^-1 rhs (Eq. 11) written by hand, for the replay's compiled iteration
and the compiled scan (rnnctl.sim.scan.HAND_SOLVE, HAND_SCAN, on by default; issue 18,
docs/speed.md).

What: rnnctl.ops.solve_spd's traced form (the Cholesky factorization and the two triangular
solves, unrolled), computed by ``solve.cpp`` in the same order of operations, a vector's lanes
of rollouts at a time.

Why: unrolled, the solves were about two fifths of the biped's traced step (212 of 551 ops;
the Panda's 302 of 1,050), and so of its cold compile, and inductor ran them one rollout at a
time.

How: as rnnctl.sim.nest, an op, ``rnnctl::spd_solve``, that writes x into a buffer the traced
step allocates; its CPU implementation calls ``kernel`` of a library built per dtype, batch
and size (:func:`library`, :func:`prefetch`), noted while a tape records
(rnnctl.sim.handwritten); the compiled scan calls the same kernel through its C++ op
``rnnctl::spd_solve_call`` (:func:`solve`'s ``library``; its packages, through that op's C
shim). The plant reaches them through ``RobotModel.solve`` of the replay's and the compiled
scan's robot (rnnctl.sim.rigid.HandWritten); eagerly, and in the compiled step, the solve is
rnnctl.ops.solve_spd. tests/test_solve.py checks the kernel against LAPACK.
"""
from __future__ import annotations

import ctypes
import threading
from pathlib import Path

import torch
from torch import Tensor

from . import handwritten
from .handwritten import DTYPES
from .pool import cache_dir

SOURCE = Path(__file__).with_name("solve.cpp")
OP = "rnnctl::spd_solve"  # (rnnctl.sim.replay.HAND_WRITTEN_OPS names it as the graph does)
# The kernel's arguments (M, rhs read; x written), as the replay's tape notes inductor's
# kernels' types: only "const" matters (a written buffer must be the step's own).
ARG_TYPES = ["const T*"] * 2 + ["T*"]

_build_lock = threading.Lock()
_libs: dict[tuple, tuple[str, ctypes.CDLL]] = {}


def library(dtype: torch.dtype, batch: int, n: int) -> tuple[str, ctypes.CDLL]:
    """(path, library) of solve.cpp built for the dtype, the batch and the size n (under a
    second of the C++ compiler; kept in rnnctl's cache)."""
    key = (dtype, batch, n, cache_dir())  # (as rnnctl.sim.rigid.library)
    with _build_lock:
        if key not in _libs:
            _libs[key] = handwritten.build("solve", SOURCE.read_bytes(), _defines(dtype, batch, n), len(ARG_TYPES))
        return _libs[key]


def kernel_id(dtype: torch.dtype, batch: int, n: int) -> int:
    """The id of :func:`library`'s kernel for the _call op (rnnctl.sim.handwritten.kernel_id)."""
    return handwritten.kernel_id("solve", SOURCE.read_bytes(), _defines(dtype, batch, n))


def _defines(dtype: torch.dtype, batch: int, n: int) -> tuple[str, ...]:
    return f"RNNCTL_T={DTYPES[dtype]}", f"RNNCTL_B={batch}", f"RNNCTL_N={n}"


def prefetch(dtype: torch.dtype, batch: int, n: int) -> None:
    """Build :func:`library` on a background thread (while dynamo traces the step that calls it)."""
    handwritten.in_background("rnnctl-solve-build", library, dtype, batch, n)


def spd_solve(M: Tensor, rhs: Tensor, x: Tensor) -> None:
    """Writes x (B, n) = M^-1 rhs for M (B, n, n) (its lower triangle) and rhs (B, n):
    solve.cpp's kernel (NaN or inf in a rollout's row where its M is not positive definite)."""
    B, n = (rhs.shape[0], rhs.shape[1]) if rhs.dim() == 2 else (-1, -1)
    handwritten.check_buffers(OP, {"M": (M, (B, n, n)), "rhs": (rhs, (B, n)), "x": (x, (B, n))}, "rhs")
    path, lib = library(rhs.dtype, B, n)
    args = (M, rhs, x)
    handwritten.noted(OP, ARG_TYPES, path, args)
    lib.kernel(*(t.data_ptr() for t in args))


handwritten.define(OP, "(Tensor M, Tensor rhs, Tensor(a!) x) -> ()", spd_solve)


def solve(M: Tensor, rhs: Tensor, kernel: int | None = None) -> Tensor:
    """x = M^-1 rhs through the op (traced: a buffer of the step, written by the kernel), or
    through its C++ op rnnctl::spd_solve_call (rnnctl.sim.handwritten.CALL_OPS) calling
    ``kernel`` (:func:`kernel_id`, registered: rnnctl.sim.handwritten.register_kernel)."""
    x = torch.empty(rhs.shape, dtype=rhs.dtype, device=rhs.device)
    args = (M.contiguous(), rhs.contiguous(), x)
    if kernel is not None:
        torch.ops.rnnctl.spd_solve_call(*args, kernel)
    else:
        torch.ops.rnnctl.spd_solve(*args)
    return x
