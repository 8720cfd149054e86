"""rnnctl.sim.strides: the shortcut for inductor's stride analysis answers as inductor does."""
import pytest
import sympy
import torch

from rnnctl.sim import strides
from rnnctl.sim.compiled import compiler_problem


def _inductor_original():
    from torch._inductor import sizevars

    f = sizevars.stride_at_vec_range
    return getattr(f, "inductor_original", f)


def _symbols(*names):
    return [sympy.Symbol(n, integer=True, nonnegative=True) for n in names]


def test_polynomial_strides_are_inductors_and_the_rest_is_left_to_it():
    from torch.utils._sympy.functions import FloorDiv, ModularIndexing

    x0, x1, x2, ks0 = _symbols("x0", "x1", "x2", "ks0")
    original = _inductor_original()
    polynomials = [
        300 * x1 + 1800 * x0 + x2,  # P[b, m, j] in the sensitivity's product
        4 + 16 * x1 + 96 * x0,
        x0 * x0 + 3 * x0 * x1 + 7,  # a stride that depends on x0: not constant in x0
        ks0 * x1 + x2,  # a size symbol (dynamic shapes)
        sympy.Integer(5),
        2 * (x2 + 3 * x1) * (x0 + 1),
    ]
    answered = 0
    for index in polynomials:
        for var in (x0, x1, x2):
            for vec in (None, 8, 16):
                mine = strides.polynomial_stride(index, var)
                if mine is None:  # not a constant: inductor's own answer stands
                    assert index.has(var)
                    continue
                answered += 1
                assert mine == original(index, var, vec), (index, var, vec)
    assert answered == 36  # of the 54 asked: 18 are not constant (x0 x0 in x0, ks0 in x1, ...)
    for index in (FloorDiv(x2, 50) * 300 + x1, ModularIndexing(x2, 1, 50) + 50 * x0, sympy.Min(x1, 3) + x2):
        assert strides.polynomial_stride(index, x2) is None


@pytest.mark.slow
def test_a_compile_asks_the_shortcut_and_agrees_with_inductor(monkeypatch):
    """Every index a real compile asks (a view with floor division and modulus, plain
    pointwise and reductions) is checked against inductor's own answer (strides.check), and
    the compile must have asked the shortcut and handed some to inductor."""
    problem = compiler_problem()
    if problem is not None:
        pytest.skip(problem)
    assert strides.install()
    from torch._inductor import config

    monkeypatch.setattr(strides, "check", True)
    before = dict(strides.counts)

    def f(P, A, h):  # shaped like the sensitivity's loops: (B, Y, Y, H) viewed as (B, Y, Y H)
        B, Y, _, H = P.shape
        Q = (A.unsqueeze(-1) * P.view(B, 1, Y, Y * H)).sum(-2)
        mixed = P.transpose(1, 3).reshape(B, H * Y * Y)[:, 7:-5].reshape(B, -1, 4)  # floor divisions, moduli
        return (Q.view(B, Y, Y, H) * h[:, None, None, :]).sum(2).square().sum((1, 2)), Q + 1, mixed * 2

    g = torch.Generator().manual_seed(0)
    P, A, h = (torch.randn(*s, generator=g, dtype=torch.float64) for s in ((3, 6, 6, 50), (3, 6, 6), (3, 50)))
    torch._dynamo.reset()
    with config.patch({"fx_graph_cache": False}):
        got = torch.compile(f, fullgraph=True, dynamic=False)(P, A, h)
    want = f(P, A, h)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    assert strides.counts["shortcut"] > before["shortcut"]
    assert strides.counts["inductor"] > before["inductor"]
