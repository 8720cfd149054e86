"""The hand-written solve (rnnctl.sim.solve, solve.cpp) against LAPACK and against the traced
form it mirrors (rnnctl.ops' unrolled Cholesky), in float64."""
import pytest
import torch

from rnnctl import ops
from rnnctl.robots import BipedModel
from rnnctl.sim import compiled, solve

needs_compiler = pytest.mark.skipif(compiled.compiler_problem() is not None, reason="no C++ compiler")


def _spd(B, n, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, n, n, dtype=torch.float64, generator=g)
    M = A @ A.transpose(-1, -2) + n * torch.eye(n, dtype=torch.float64)
    rhs = torch.randn(B, n, dtype=torch.float64, generator=g)
    return M.to(dtype), rhs.to(dtype)


@needs_compiler
@pytest.mark.parametrize("B,n", [(1, 6), (5, 6), (16, 7), (3, 1), (9, 2)])
def test_the_kernel_equals_lapack_and_the_traced_form(B, n):
    """x = M^-1 rhs to 1e-13 of its largest entry against LAPACK (float64) and to 1e-14 against
    the unrolled recurrence it mirrors (the same operations; fused multiply-adds round
    differently); float32 to 1e-5 against LAPACK in float64. B: a vector's lanes part filled,
    a remainder, whole vectors (4 lanes in float64, 8 in float32)."""
    for dtype, tol in ((torch.float64, 1e-13), (torch.float32, 1e-5)):
        M, rhs = _spd(B, n, dtype)
        got = solve.solve(M, rhs)
        want = torch.linalg.solve(M.double(), rhs.double())
        assert (got.double() - want).abs().max() <= tol * want.abs().max(), (dtype, B, n)
        if dtype == torch.float64:
            traced = ops._cholesky_solve_unrolled(M, rhs)
            assert (got - traced).abs().max() <= 1e-14 * traced.abs().max()


@needs_compiler
def test_a_matrix_that_is_not_positive_definite_spoils_its_rollout_alone():
    """As the traced form: a rollout whose M has a negative pivot gets a non-finite row, the
    others their solution."""
    M, rhs = _spd(6, 6, torch.float64)
    M[2] = -M[2]
    got = solve.solve(M, rhs)
    assert not bool(torch.isfinite(got[2]).any())
    ok = [0, 1, 3, 4, 5]
    assert torch.allclose(got[ok], torch.linalg.solve(M[ok], rhs[ok]), rtol=1e-12, atol=0)


@needs_compiler
def test_the_op_names_what_is_wrong():
    M, rhs = _spd(3, 6, torch.float64)
    x = torch.empty(3, 6, dtype=torch.float64)
    with pytest.raises(ValueError, match="M must be"):
        torch.ops.rnnctl.spd_solve(M[:, :5, :5].contiguous(), rhs, x)
    with pytest.raises(ValueError, match="x must be"):
        torch.ops.rnnctl.spd_solve(M, rhs, x.float())
    with pytest.raises(ValueError, match="rhs must be"):
        torch.ops.rnnctl.spd_solve(M, rhs.T.contiguous().T, x)


@needs_compiler
def test_the_replays_robot_solves_with_the_kernel_where_traced():
    """HandWritten.solve: the robot's own (LAPACK) eagerly, the kernel in the traced forms;
    a model with a solve of its own keeps it."""
    from rnnctl.sim.rigid import HandWritten

    model = BipedModel.paper()
    hand = HandWritten(model)
    M, rhs = _spd(4, 6, torch.float64)
    assert torch.equal(hand.solve(M, rhs), model.solve(M, rhs))
    with ops.traced_forms():
        assert torch.equal(hand.solve(M, rhs), solve.solve(M, rhs))

    class Own(BipedModel):
        def solve(self, M, rhs):
            return torch.zeros_like(rhs)

    own = HandWritten(Own.paper())
    assert not own.hand_solve
    with ops.traced_forms():
        assert torch.equal(own.solve(M, rhs), torch.zeros_like(rhs))
