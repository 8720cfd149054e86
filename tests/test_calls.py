"""The C++ "_call" ops of the hand-written kernels (rnnctl.sim.handwritten.CALL_OPS, calls.cpp),
through which the compiled scan calls them: the same kernel as the ops the replay records, bit
for bit, and a clear error for what would make it read or write out of bounds."""
import pytest
import torch

from rnnctl.robots import make_robot
from rnnctl.sim import compiled, handwritten, nest, rigid, solve
from tests.test_nest import _outputs, _random
from tests.test_solve import _spd

needs_compiler = pytest.mark.skipif(compiled.compiler_problem() is not None, reason="no C++ compiler")


def _counted(op: str) -> int:
    return handwritten.call_counts()[op]


@needs_compiler
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_each_call_op_runs_the_kernel_its_replayed_op_runs(dtype):
    """rigid_terms_call, spd_solve_call and sensitivity_nest_call, given the library their
    configuration names (library_path, built), write what rigid_terms, spd_solve and
    sensitivity_nest write, bit for bit, and each call is counted."""
    handwritten.calls_library()
    B = 5
    model = make_robot("panda", dtype=dtype)
    key = rigid.robot_key(model)
    g = torch.Generator().manual_seed(0)
    q, qd = torch.randn(B, model.n, dtype=dtype, generator=g), torch.randn(B, model.n, dtype=dtype, generator=g)
    scale = 0.5 + torch.rand(B, model.n_links, dtype=dtype, generator=g)
    outs = [(torch.full((B, model.n, model.n), float("nan"), dtype=dtype), torch.full((B, model.n), float("nan"),
                                                                                      dtype=dtype)) for _ in range(2)]
    torch.ops.rnnctl.rigid_terms(q, qd, scale, *outs[0], key)
    rigid.library(key, dtype, B)
    before = _counted("rnnctl::rigid_terms_call")
    args = (q, qd, scale, *outs[1])
    torch.ops.rnnctl.rigid_terms_call(*args, rigid.library_path(key, dtype, B), handwritten.numels(*args))
    assert _counted("rnnctl::rigid_terms_call") == before + 1
    assert all(torch.equal(a, b) for a, b in zip(*outs)) and not outs[1][0].isnan().any()

    M, rhs = _spd(B, 7, dtype)
    solve.library(dtype, B, 7)
    before = _counted("rnnctl::spd_solve_call")
    assert torch.equal(solve.solve(M, rhs, solve.library_path(dtype, B, 7)), solve.solve(M, rhs))
    assert _counted("rnnctl::spd_solve_call") == before + 1

    Y, H, U, lam = 7, 50, 7, 0.7
    ins = _random(B, Y, H, U, dtype)
    got, want = _outputs(B, Y, H, dtype), _outputs(B, Y, H, dtype)
    torch.ops.rnnctl.sensitivity_nest(*ins, *want, lam)
    nest.library(dtype, B, Y, H, U, lam)
    before = _counted("rnnctl::sensitivity_nest_call")
    torch.ops.rnnctl.sensitivity_nest_call(*ins, *got, nest.library_path(dtype, B, Y, H, U, lam),
                                           handwritten.numels(*ins, *got))
    assert _counted("rnnctl::sensitivity_nest_call") == before + 1
    assert all(torch.equal(a, b) for a, b in zip(got, want))


@needs_compiler
def test_a_call_op_refuses_what_its_library_was_not_built_for():
    """A tensor of another element count than the op was told, another dtype, not contiguous,
    not float, a library that is not there: each a RuntimeError saying which, before the
    kernel touches memory (the buffers stay as they were)."""
    handwritten.calls_library()
    B, n = 3, 6
    M, rhs = _spd(B, n, torch.float64)
    solve.library(torch.float64, B, n)
    path = solve.library_path(torch.float64, B, n)
    x = torch.full((B, n), 7.0, dtype=torch.float64)
    sizes = handwritten.numels(M, rhs, x)
    op = torch.ops.rnnctl.spd_solve_call
    with pytest.raises(RuntimeError, match="argument 2 must be a contiguous CPU tensor of 18 elements"):
        op(M, rhs, x[:2], path, sizes)
    with pytest.raises(RuntimeError, match="argument 1 must be .* of float64, not 18 of float32"):
        op(M, rhs.float(), x, path, sizes)
    with pytest.raises(RuntimeError, match=r"argument 0 .*\(contiguous: no\)"):
        op(M.transpose(1, 2), rhs, x, path, sizes)
    with pytest.raises(RuntimeError, match="float32 or float64 tensors, not a dtype other than float32/64"):
        op(M.half(), rhs.half(), x.half(), path, sizes)
    with pytest.raises(RuntimeError, match="3 element counts expected, got 2"):
        op(M, rhs, x, path, sizes[:2])
    with pytest.raises(RuntimeError, match="cannot load the kernel library /nowhere/rnnctl_solve.so"):
        op(M, rhs, x, "/nowhere/rnnctl_solve.so", sizes)
    assert bool((x == 7.0).all())
