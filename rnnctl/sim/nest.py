"""The sensitivity recursion's costliest loop nests, written by hand, for the replay's compiled
iteration and the compiled scan (rnnctl.sim.scan.HAND_NEST, HAND_SCAN, on by default; issue 18,
docs/speed.md).

What: the recurrent columns A = [A1 | A2] = V diag(H'(W x)) W[:, 2U:], Q(k) = A1 P(k-1) +
A2 P(k-2), P(k) = Q(k) + delta h, S = sum_i Q[:, i, :] and the three terms of the conic rate
(||Q||^2, s, ||S||^2; Eq. 20-23), as rnnctl.control.compensator's ``_recurrent_columns`` and
``_sensitivity_fused`` trace them, computed by ``nest.cpp`` instead of inductor's loops.

Why: that nest was most of the replayed step's time (docs/speed.md), and inductor computes one
output vector at a time, loading the same 2Y vectors of P(k-1) and P(k-2) again for each of Q's
Y rows. The hand-written loop loads them once for all rows, which stay in registers, with fused
multiply-adds (benchmarks/q_nest_probe.cpp sized the gain on the loop alone).

How: an op, ``rnnctl::sensitivity_nest``, that writes into buffers its caller allocates,
so that inductor's Python wrapper calls it between its own kernels with buffers of the step
(``torch.ops.rnnctl.sensitivity_nest.default(buf..., ...)``). Its CPU implementation calls
``kernel`` of a library built from nest.cpp for the dtype, sizes and slope (:func:`library`;
under a second, kept in rnnctl's cache); while rnnctl.sim.replay.Tape records an iteration,
each call is noted (rnnctl.sim.handwritten.recording), and the replay calls the same ``kernel``
from its loop, exactly as it calls inductor's kernels. The compiled scan calls the same kernel
through its C++ op ``rnnctl::sensitivity_nest_call`` (rnnctl.sim.handwritten.CALL_OPS), given
the kernel's id (:func:`kernel_id`), and its AOTInductor packages through that op's C shim
(rnnctl.sim.handwritten.AOTI_SHIMS); the eager loop traces inductor's form. So the replay still equals its own compiled iteration bit for bit, and both equal the
eager loop to the tests' tolerances (the sums are taken in another order: ulps).
"""
from __future__ import annotations

import ctypes
import threading
from pathlib import Path

import torch
from torch import Tensor

from . import handwritten
from .handwritten import DTYPES, supported  # noqa: F401  (rnnctl.sim.scan asks nest.supported)
from .pool import cache_dir

SOURCE = Path(__file__).with_name("nest.cpp")
OP = "rnnctl::sensitivity_nest"  # (rnnctl.sim.replay.HAND_WRITTEN names it as the wrapper calls it)
# The kernel's arguments (V, W, h, P1, P2 read; P, terms, S written), as the replay's tape notes
# inductor's kernels' types: only "const" matters (a written buffer must be the step's own).
ARG_TYPES = ["const T*"] * 5 + ["T*"] * 3

_build_lock = threading.Lock()
_libs: dict[tuple, tuple[str, ctypes.CDLL]] = {}


def library(dtype: torch.dtype, batch: int, n_y: int, n_hidden: int, n_u: int, lam: float) -> tuple[str, ctypes.CDLL]:
    """(path, library) of nest.cpp built for ``dtype``, the sizes and the sigmoid's slope
    ``lam`` (once per source, torch version, ISA and configuration; under a second of the C++
    compiler)."""
    key = (dtype, batch, n_y, n_hidden, n_u, float(lam), cache_dir())  # (as rnnctl.sim.rigid.library)
    with _build_lock:
        if key not in _libs:
            _libs[key] = handwritten.build("nest", SOURCE.read_bytes(), _defines(*key[:6]), len(ARG_TYPES))
        return _libs[key]


def kernel_id(dtype: torch.dtype, batch: int, n_y: int, n_hidden: int, n_u: int, lam: float) -> int:
    """The id of :func:`library`'s kernel for the _call op (rnnctl.sim.handwritten.kernel_id)."""
    return handwritten.kernel_id("nest", SOURCE.read_bytes(), _defines(dtype, batch, n_y, n_hidden, n_u, lam))


def numels(batch: int, n_y: int, n_hidden: int, n_u: int) -> tuple[int, ...]:
    """The element counts of the kernel's tensors (V, W, h, P1, P2, P, terms, S)."""
    B, Y, H, U = batch, n_y, n_hidden, n_u
    return B * Y * H, B * H * (2 * U + 2 * Y), B * H, B * Y * Y * H, B * Y * Y * H, B * Y * Y * H, B * 3, B * Y * H


def _defines(dtype, batch, n_y, n_hidden, n_u, lam) -> tuple[str, ...]:
    return (f"RNNCTL_T={DTYPES[dtype]}", f"RNNCTL_B={batch}", f"RNNCTL_Y={n_y}", f"RNNCTL_H={n_hidden}",
            f"RNNCTL_U={n_u}", f"RNNCTL_LAM={float(lam).hex()}")


def prefetch(dtype: torch.dtype, batch: int, n_y: int, n_hidden: int, n_u: int, lam: float) -> None:
    """Build :func:`library` on a background thread (while dynamo traces the step that calls it)."""
    handwritten.in_background("rnnctl-nest-build", library, dtype, batch, n_y, n_hidden, n_u, lam)


def _check(V: Tensor, W: Tensor, h: Tensor, P1: Tensor, P2: Tensor, P: Tensor, terms: Tensor,
           S: Tensor) -> tuple[int, int, int, int]:
    """(B, Y, H, U) of the op's arguments; ValueError naming what is off."""
    if V.dim() != 3 or W.dim() != 3:
        raise ValueError(f"{OP}: V and W must be 3-d (B, Y, H) and (B, H, 2U + 2Y), not {tuple(V.shape)} and "
                         f"{tuple(W.shape)}")
    B, Y, H = V.shape
    U = max(0, (W.shape[-1] - 2 * Y) // 2)  # (W's width sets n_u; a wrong one is named below)
    want = {"V": (V, (B, Y, H)), "W": (W, (B, H, 2 * U + 2 * Y)), "h": (h, (B, H)), "P1": (P1, (B, Y, Y * H)),
            "P2": (P2, (B, Y, Y * H)), "P": (P, (B, Y, Y * H)), "terms": (terms, (B, 3)), "S": (S, (B, Y, H))}
    handwritten.check_buffers(OP, want, "V")
    return B, Y, H, U


def sensitivity_nest(V: Tensor, W: Tensor, h: Tensor, P1: Tensor, P2: Tensor, P: Tensor, terms: Tensor, S: Tensor,
                     lam: float) -> None:
    """Writes P(k) (B, Y, Y H), terms (B, 3) = (||Q||^2, s, ||S||^2) and S (B, Y, H) from V
    (B, Y, H), W (B, H, 2U + 2Y), h (B, H), P(k-1) and P(k-2) (B, Y, Y H) and the sigmoid's
    slope lam: nest.cpp's kernel (built with lam: a tape records the tensors alone)."""
    B, Y, H, U = _check(V, W, h, P1, P2, P, terms, S)
    if not lam > 0:
        raise ValueError(f"{OP}: lam (the sigmoid's slope) must be > 0, got {lam!r}")
    path, lib = library(V.dtype, B, Y, H, U, lam)
    args = (V, W, h, P1, P2, P, terms, S)
    handwritten.noted(OP, ARG_TYPES, path, args)
    lib.kernel(*(t.data_ptr() for t in args))


handwritten.define(OP, "(Tensor V, Tensor W, Tensor h, Tensor P1, Tensor P2, Tensor(a!) P, Tensor(b!) terms, "
                       "Tensor(c!) S, float lam) -> ()", sensitivity_nest)


def sensitivity(view, h: Tensor) -> Tensor:
    """``_sensitivity_fused`` of rnnctl.control.compensator (P(k); q_terms and S_hist set on
    ``view``) through the op. For the scan's view of the network (rnnctl.sim.scan), traced."""
    B, Y, H = view.batch, view.n_y, view.n_hidden
    P = torch.empty((B, Y, Y * H), dtype=h.dtype, device=h.device)
    terms = torch.empty((B, 3), dtype=h.dtype, device=h.device)
    S = torch.empty((B, Y, H), dtype=h.dtype, device=h.device)
    args = (view.V.contiguous(), view.W.contiguous(), h.contiguous(), view.dy_dV.reshape(B, Y, Y * H).contiguous(),
            view.dy_dV_prev.reshape(B, Y, Y * H).contiguous(), P, terms, S)
    if getattr(view, "nest_kernel", None) is not None:  # (the compiled scan: rnnctl.sim.handwritten.CALL_OPS)
        torch.ops.rnnctl.sensitivity_nest_call(*args, view.nest_kernel)
    else:
        torch.ops.rnnctl.sensitivity_nest(*args, view.lam)
    view.q_terms = terms
    view.S_hist = torch.cat((S + h.unsqueeze(1), view.S_hist[:, :Y]), dim=1)
    return P.view(B, Y, Y, H)
