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


def _random(B, Y, H, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, Y, 2 * Y, dtype=dtype, generator=g)
    P1, P2 = (torch.randn(B, Y, Y * H, dtype=dtype, generator=g) for _ in range(2))
    h = torch.rand(B, H, dtype=dtype, generator=g)
    return A, P1, P2, h


def _reference(A, P1, P2, h):
    """P(k), terms and S by batched matrix products (LAPACK-free, float64 or float32)."""
    B, Y, H = A.shape[0], A.shape[1], h.shape[-1]
    Q = torch.bmm(A[:, :, :Y], P1) + torch.bmm(A[:, :, Y:], P2)
    Q4 = Q.view(B, Y, Y, H)
    S = Q4.sum(2)
    s = (torch.diagonal(Q4, dim1=1, dim2=2).sum(-1) * h).sum(-1)
    terms = torch.stack((Q.square().sum((1, 2)), s, S.square().sum((1, 2))), -1)
    P = Q4 + torch.eye(Y, dtype=A.dtype)[None, :, :, None] * h[:, None, None, :]
    return P.reshape(B, Y, Y * H), terms, S


@needs_compiler
@pytest.mark.parametrize("B,Y,H", [(3, 6, 50), (2, 7, 50), (1, 2, 5), (5, 3, 13)])
def test_the_kernel_equals_the_matrix_products(B, Y, H):
    """The biped's and the Panda's sizes and two whose columns leave remainders (Y H not a
    multiple of a block, H not of a vector): the same numbers to rounding (1e-14 of the
    largest, float64; the sums are taken in another order), and float32 to 1e-6."""
    for dtype, tol in ((torch.float64, 1e-14), (torch.float32, 1e-6)):
        A, P1, P2, h = _random(B, Y, H, dtype)
        P = torch.full((B, Y, Y * H), float("nan"), dtype=dtype)
        terms, S = torch.full((B, 3), float("nan"), dtype=dtype), torch.full((B, Y, H), float("nan"), dtype=dtype)
        torch.ops.rnnctl.sensitivity_nest(A, P1, P2, h, P, terms, S)
        for got, want in zip((P, terms, S), _reference(A.double(), P1.double(), P2.double(), h.double())):
            assert (got.double() - want).abs().max() <= tol * want.abs().max(), (dtype, B, Y, H)


@needs_compiler
def test_the_traced_recursion_through_the_kernel_equals_inductors_form():
    """nest.sensitivity on a network mid-run (its P(k-1), P(k-2) and S_hist after a few steps)
    against RNNCompensator._sensitivity_fused in the traced forms: P(k), q_terms and S_hist to
    1e-13 of the largest (float64)."""
    net = seeded_net(3, 6, 6, 50, init="zero_output", beta=0.3).double()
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
    """A non-contiguous, a misshapen and a float16 argument: ValueError naming it and the fix;
    the outputs untouched."""
    A, P1, P2, h = _random(2, 6, 50, torch.float64)
    P, terms, S = torch.zeros(2, 6, 300, dtype=torch.float64), torch.zeros(2, 3, dtype=torch.float64), \
        torch.zeros(2, 6, 50, dtype=torch.float64)
    with pytest.raises(ValueError, match="P1 must be a contiguous"):
        torch.ops.rnnctl.sensitivity_nest(A, P1.transpose(1, 2).contiguous().transpose(1, 2), P2, h, P, terms, S)
    with pytest.raises(ValueError, match=r"h must be .* of shape \(2, 50\)"):
        torch.ops.rnnctl.sensitivity_nest(A, P1, P2, h[:, :40].contiguous(), P, terms, S)
    with pytest.raises(ValueError, match="float32 or float64"):
        torch.ops.rnnctl.sensitivity_nest(*(t.half() for t in (A, P1, P2, h, P, terms, S)))
    assert not P.any() and not terms.any() and not S.any()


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
    p64, _ = nest.library(torch.float64, 2, 6, 50)
    p32, _ = nest.library(torch.float32, 2, 6, 50)
    assert p64 != p32 and len(built) == 2 and all(str(b).startswith(str(tmp_path)) for b in built)
    nest._libs.clear()
    assert nest.library(torch.float64, 2, 6, 50)[0] == p64 and len(built) == 2
