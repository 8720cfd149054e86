"""The hand-written sensitivity nest (rnnctl.sim.nest, nest.cpp) against the traced recursion
of RNNCompensator (inductor's form, run eagerly) and against plain matrix products, in float64."""
import copy

import pytest
import torch

from rnnctl import ops
from rnnctl.control.compensator import RNNCompensator
from rnnctl.sim import compiled, nest
from tests.common import seeded_net

needs_compiler = pytest.mark.skipif(compiled.compiler_problem() is not None, reason="no C++ compiler")


def _random(B, Y, H, U, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    V = torch.randn(B, Y, H, dtype=dtype, generator=g) / H ** 0.5
    W = torch.randn(B, H, 2 * U + 2 * Y, dtype=dtype, generator=g)
    h = torch.rand(B, H, dtype=dtype, generator=g)
    P1, P2 = (torch.randn(B, Y, Y * H, dtype=dtype, generator=g) for _ in range(2))
    return V, W, h, P1, P2


def _reference(V, W, h, P1, P2, lam):
    """P(k), terms and S by batched matrix products (float64)."""
    B, Y, H = V.shape
    A = torch.bmm(V * (lam * h * (1 - h)).unsqueeze(1), W[:, :, W.shape[-1] - 2 * Y:])  # (B, Y, 2Y)
    Q = torch.bmm(A[:, :, :Y], P1) + torch.bmm(A[:, :, Y:], P2)
    Q4 = Q.view(B, Y, Y, H)
    S = Q4.sum(2)
    s = (torch.diagonal(Q4, dim1=1, dim2=2).sum(-1) * h).sum(-1)
    terms = torch.stack((Q.square().sum((1, 2)), s, S.square().sum((1, 2))), -1)
    P = Q4 + torch.eye(Y, dtype=V.dtype)[None, :, :, None] * h[:, None, None, :]
    return P.reshape(B, Y, Y * H), terms, S


def _outputs(B, Y, H, dtype):
    nan = float("nan")
    return (torch.full((B, Y, Y * H), nan, dtype=dtype), torch.full((B, 3), nan, dtype=dtype),
            torch.full((B, Y, H), nan, dtype=dtype))


@needs_compiler
@pytest.mark.parametrize("B,Y,H,U,lam", [(3, 6, 50, 6, 1.0), (2, 7, 50, 7, 0.7), (1, 2, 5, 2, 1.3), (5, 3, 13, 1, 2.0),
                                       (2, 1, 3, 1, 1.0)])
def test_the_kernel_equals_the_matrix_products(B, Y, H, U, lam):
    """The biped's and the Panda's sizes, and three whose columns leave remainders (Y H not a
    multiple of a block, H not of a vector, 2Y fewer than a vector's lanes, Y H fewer than
    them): the same numbers to rounding (1e-14 of the largest, float64; the sums are taken in
    another order), and float32 to 1e-6."""
    for dtype, tol in ((torch.float64, 1e-14), (torch.float32, 1e-6)):
        args = _random(B, Y, H, U, dtype)
        out = _outputs(B, Y, H, dtype)
        torch.ops.rnnctl.sensitivity_nest(*args, *out, lam)
        for got, want in zip(out, _reference(*(t.double() for t in args), lam)):
            assert (got.double() - want).abs().max() <= tol * want.abs().max(), (dtype, B, Y, H)


@needs_compiler
def test_the_traced_recursion_through_the_kernel_equals_inductors_form():
    """nest.sensitivity on a network mid-run (its P(k-1), P(k-2) and S_hist after a few steps)
    against RNNCompensator._sensitivity_fused in the traced forms: P(k), q_terms and S_hist to
    1e-13 of the largest (float64)."""
    net = seeded_net(3, 6, 6, 50, init="zero_output", beta=0.3, lam=1.3).double()  # (a slope not 1)
    g = torch.Generator().manual_seed(1)
    for _ in range(4):
        net(torch.randn(3, 6, dtype=torch.float64, generator=g))
        net.adapt(torch.randn(3, 6, dtype=torch.float64, generator=g))
    h = torch.rand(3, 50, dtype=torch.float64, generator=g)
    ours, theirs = copy.deepcopy(net), copy.deepcopy(net)
    with torch.no_grad(), ops.traced_forms():
        P = nest.sensitivity(ours, h)
        want = RNNCompensator._sensitivity_fused(theirs, h)
    for got, ref in ((P, want), (ours.q_terms, theirs.q_terms), (ours.S_hist, theirs.S_hist)):
        assert got.shape == ref.shape
        assert (got - ref).abs().max() <= 1e-13 * ref.abs().max()
    assert theirs.q_terms.abs().min() > 0  # (a state that exercises every term)


@needs_compiler
def test_the_op_refuses_arguments_it_cannot_take_before_running():
    """A non-contiguous, a misshapen and a float16 argument, and a slope of 0: ValueError
    naming it and the fix; the outputs untouched."""
    V, W, h, P1, P2 = _random(2, 6, 50, 6, torch.float64)
    out = tuple(torch.zeros_like(t) for t in _outputs(2, 6, 50, torch.float64))
    with pytest.raises(ValueError, match="P1 must be a contiguous"):
        torch.ops.rnnctl.sensitivity_nest(V, W, h, P1.transpose(1, 2).contiguous().transpose(1, 2), P2, *out, 1.0)
    with pytest.raises(ValueError, match=r"h must be .* of shape \(2, 50\)"):
        torch.ops.rnnctl.sensitivity_nest(V, W, h[:, :40].contiguous(), P1, P2, *out, 1.0)
    with pytest.raises(ValueError, match="float32 or float64"):
        torch.ops.rnnctl.sensitivity_nest(*(t.half() for t in (V, W, h, P1, P2, *out)), 1.0)
    with pytest.raises(ValueError, match="lam .* must be > 0"):
        torch.ops.rnnctl.sensitivity_nest(V, W, h, P1, P2, *out, 0.0)
    assert not any(t.any() for t in out)


@needs_compiler
def test_the_kernel_is_built_once_per_configuration(monkeypatch, tmp_path):
    """In an empty rnnctl cache: one library per dtype and sizes, kept on disk and taken again
    by a later process's first call (nest._libs cleared) without building."""
    from rnnctl.sim import pool

    monkeypatch.setenv("RNNCTL_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(nest, "_libs", {})
    built = []
    build = pool.build_library
    monkeypatch.setattr(pool, "build_library", lambda *a, **kw: (built.append(a[1]), build(*a, **kw)))
    p64, _ = nest.library(torch.float64, 2, 6, 50, 6, 1.0)
    p32, _ = nest.library(torch.float32, 2, 6, 50, 6, 1.0)
    steeper, _ = nest.library(torch.float64, 2, 6, 50, 6, 1.5)  # (the slope is built in)
    assert len({p64, p32, steeper}) == 3 and len(built) == 3 and all(str(b).startswith(str(tmp_path)) for b in built)
    nest._libs.clear()
    assert nest.library(torch.float64, 2, 6, 50, 6, 1.0)[0] == p64 and len(built) == 3
