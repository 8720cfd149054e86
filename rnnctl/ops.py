"""Small batched linear algebra in two forms: library calls when eager, fusable loops when compiled.

The closed loop multiplies many tiny matrices (6 x 6, 6 x 50, 6 x 300) per rollout. Eager,
one batched BLAS or LAPACK call per product is the fastest thing torch has. Under
``torch.compile`` those calls stay opaque external kernels that inductor cannot fuse with the
elementwise work around them. So while tracing, each function here is written instead as
broadcasts and sums (and the 6 x 6 Cholesky factorization unrolled), which inductor fuses:
at B = 1 the whole step becomes one C++ kernel. Measured with the compiled step (float64, one
thread): 136 us a step against 188 with the library calls at B = 1, and 17.4 ms against 25.4
at B = 1024. The two forms compute the same sums (the order of the additions may differ by a
few ulps); tests/test_compiled.py checks the compiled loop against the eager one.
"""
from __future__ import annotations

import contextlib

import torch
from torch import Tensor


# matvec with at most this many columns is traced as a sum of columns times scalars, so that
# inductor's C++ kernel vectorizes over the rows; summed over the (contiguous) columns, every
# row of every rollout ends in a horizontal vector reduction, which made the network's forward
# (the 50 x 24 product W x) the costliest loop of the compiled scan (perf, B = 32). Not 64: that
# also unrolls V h (50 columns), which lengthened the scan's cold compile without a gain that
# showed through the noise. Unrolled, each column A[..., i] is read along the rows, contiguous
# only where A is laid out by columns: the scan passes such a copy of the network's fixed W
# (rnnctl.sim.scan.COLUMN_COPIES), since from W's own layout inductor gathered every column.
UNROLL_MAX = 32


_traced_forms = False  # traced_forms() is on


def tracing() -> bool:
    """Whether torch.compile is tracing the caller (choose the fusable form), or the caller
    asked for the traced forms eagerly (:func:`traced_forms`)."""
    return _traced_forms or torch.compiler.is_compiling()


@contextlib.contextmanager
def traced_forms():
    """Run the traced forms eagerly, so that an eager run computes what a compiled program of
    the same code computes, to rounding (rnnctl.sim.package checks its programs so). Not
    thread-safe: for one eager run at a time."""
    global _traced_forms
    before, _traced_forms = _traced_forms, True
    try:
        yield
    finally:
        _traced_forms = before


STORED = True  # stored() on (a switch for A/B measurements)


def stored(x: Tensor) -> Tensor:
    """x itself; while tracing, a view of it that inductor can only make of a stored buffer, so
    that x is computed once and read where it is used, not computed again inside every loop
    that uses it (inductor inlines a pointwise value into its consumers' loops: a per-rollout
    scalar used by a (B, 300) update is otherwise recomputed for each vector of 8)."""
    if STORED and tracing():
        return torch.as_strided(x, x.shape, x.stride())
    return x


def matmul(A: Tensor, B: Tensor) -> Tensor:
    """A @ B for (..., m, k) and (..., k, n) (batched BLAS eager)."""
    if tracing():
        return (A.unsqueeze(-1) * B.unsqueeze(-3)).sum(-2)
    return torch.bmm(A, B) if A.ndim == 3 and B.ndim == 3 else A @ B


def matvec(A: Tensor, x: Tensor) -> Tensor:
    """A x for A (..., m, k) and x (..., k): (..., m)."""
    if tracing():
        if 0 < A.shape[-1] <= UNROLL_MAX:  # (no columns: the sum below, zeros)
            acc = A[..., 0] * x[..., 0:1]
            for i in range(1, A.shape[-1]):
                acc = acc + A[..., i] * x[..., i:i + 1]
            return acc
        return (A * x.unsqueeze(-2)).sum(-1)
    if A.ndim == 3 and x.ndim == 2:
        return torch.bmm(A, x.unsqueeze(-1)).squeeze(-1)
    return (A @ x.unsqueeze(-1)).squeeze(-1)


def einsum(equation: str, a: Tensor, b: Tensor) -> Tensor:
    """torch.einsum of two operands (eager); traced, the same contraction as one broadcast
    product and a sum, which inductor fuses (it keeps a traced einsum a library product).

    The traced form takes explicit subscripts (no ``...``), each letter once an operand."""
    if not tracing():
        return torch.einsum(equation, a, b)
    eq = equation.replace(" ", "")
    ins, arrow, out = eq.partition("->")
    subs = ins.split(",")
    if not arrow or len(subs) != 2 or "." in eq or any(len(set(s)) != len(s) for s in (*subs, out)) or \
            any(len(s) != t.ndim for s, t in zip(subs, (a, b))) or not set(out) <= set(subs[0] + subs[1]):
        raise ValueError(f"ops.einsum's traced form takes 'ab,bc->ac'-like subscripts of two operands, each "
                         f"letter once an operand and no '...', matching their dimensions; got {equation!r} for "
                         f"shapes {tuple(a.shape)} and {tuple(b.shape)}")
    summed = [c for c in dict.fromkeys(subs[0] + subs[1]) if c not in out]
    order = list(out) + summed

    def aligned(t: Tensor, letters: str) -> Tensor:
        t = t.permute([letters.index(c) for c in order if c in letters])
        return t.reshape([t.shape[sorted(letters, key=order.index).index(c)] if c in letters else 1 for c in order])

    prod = aligned(a, subs[0]) * aligned(b, subs[1])
    return prod.sum(list(range(len(out), len(order)))) if summed else prod


def dot(a: Tensor, b: Tensor) -> Tensor:
    """sum_i a_i b_i over the last axis, (B, n) -> (B,) (a batched product eager)."""
    if tracing():
        return (a * b).sum(-1)
    return torch.bmm(a.unsqueeze(1), b.unsqueeze(-1)).view(-1)


def sin_cos(x: Tensor) -> tuple[Tensor, Tensor]:
    """sin(x), cos(x), the same values in both forms.

    Traced, inductor computes a pointwise value again in every loop nest that reads it unless
    it holds an op it counts as costly (on the CPU: exp, log, sigmoid, tanh; not sin or cos), and
    nests that run one rollout at a time make each of those a libm call (38 in the biped's
    replayed step; docs/speed.md). Times exp(0 * x), which is exactly 1 (and NaN where x is not
    finite, as the sine is), they are computed once, as a vector buffer.
    """
    s, c = torch.sin(x), torch.cos(x)
    if tracing():
        one = torch.exp(x * 0)
        s, c = s * one, c * one
    return s, c


def solve_spd(M: Tensor, rhs: Tensor) -> Tensor:
    """x = M^-1 rhs for symmetric positive definite M (B, n, n), rhs (B, n).

    A rollout whose M is not positive definite (only possible with non-finite angles) gets
    NaN (or inf) in its row alone, so the rollout's divergence check catches it.
    """
    if tracing():
        return _cholesky_solve_unrolled(M, rhs)
    L, info = torch.linalg.cholesky_ex(M)
    x = torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)
    # Branch-free (no host sync): a failed factorization turns its row into NaN.
    return torch.where((info != 0).unsqueeze(-1), torch.nan, x)


def _cholesky_solve_unrolled(M: Tensor, rhs: Tensor) -> Tensor:
    """M = L L^T by the Cholesky-Banachiewicz recurrence, then L y = rhs and L^T x = y, entry
    by entry: n(n+1)/2 + 2n elementwise expressions over the batch. A non-positive pivot
    gives sqrt(< 0) = NaN or a division by zero, so the row becomes non-finite."""
    n = M.shape[-1]
    L: list[list[Tensor | None]] = [[None] * n for _ in range(n)]
    for j in range(n):
        acc = M[..., j, j]
        for k in range(j):
            acc = acc - L[j][k] * L[j][k]
        L[j][j] = torch.sqrt(acc)
        for i in range(j + 1, n):
            acc = M[..., i, j]
            for k in range(j):
                acc = acc - L[i][k] * L[j][k]
            L[i][j] = acc / L[j][j]
    y: list[Tensor] = []
    for i in range(n):
        acc = rhs[..., i]
        for k in range(i):
            acc = acc - L[i][k] * y[k]
        y.append(acc / L[i][i])
    x: list[Tensor | None] = [None] * n
    for i in reversed(range(n)):
        acc = y[i]
        for k in range(i + 1, n):
            acc = acc - L[k][i] * x[k]
        x[i] = acc / L[i][i]
    return torch.stack(x, dim=-1)
