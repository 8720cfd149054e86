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
    """rigid_terms_call, spd_solve_call and sensitivity_nest_call, given the id (kernel_id)
    under which their configuration's library is registered, write what rigid_terms,
    spd_solve and sensitivity_nest write, bit for bit, and each call is counted."""
    B = 5
    model = make_robot("panda", dtype=dtype)
    n, L = model.n, model.n_links
    key = rigid.robot_key(model)
    g = torch.Generator().manual_seed(0)
    q, qd = torch.randn(B, n, dtype=dtype, generator=g), torch.randn(B, n, dtype=dtype, generator=g)
    scale = 0.5 + torch.rand(B, L, dtype=dtype, generator=g)
    nan = float("nan")
    outs = [(torch.full((B, n, n), nan, dtype=dtype), torch.full((B, n), nan, dtype=dtype)) for _ in range(2)]
    torch.ops.rnnctl.rigid_terms(q, qd, scale, *outs[0], key)
    kernel = rigid.kernel_id(key, dtype, B)
    handwritten.register_kernel(rigid.library(key, dtype, B)[0], kernel, (B * n, B * n, B * L, B * n * n, B * n))
    before = _counted("rnnctl::rigid_terms_call")
    torch.ops.rnnctl.rigid_terms_call(q, qd, scale, *outs[1], kernel)
    assert _counted("rnnctl::rigid_terms_call") == before + 1
    assert all(torch.equal(a, b) for a, b in zip(*outs)) and not outs[1][0].isnan().any()

    M, rhs = _spd(B, 7, dtype)
    kernel = solve.kernel_id(dtype, B, 7)
    handwritten.register_kernel(solve.library(dtype, B, 7)[0], kernel, (B * 49, B * 7, B * 7))
    before = _counted("rnnctl::spd_solve_call")
    assert torch.equal(solve.solve(M, rhs, kernel), solve.solve(M, rhs))
    assert _counted("rnnctl::spd_solve_call") == before + 1

    Y, H, U, lam = 7, 50, 7, 0.7
    ins = _random(B, Y, H, U, dtype)
    got, want = _outputs(B, Y, H, dtype), _outputs(B, Y, H, dtype)
    torch.ops.rnnctl.sensitivity_nest(*ins, *want, lam)
    kernel = nest.kernel_id(dtype, B, Y, H, U, lam)
    handwritten.register_kernel(nest.library(dtype, B, Y, H, U, lam)[0], kernel, nest.numels(B, Y, H, U))
    assert list(nest.numels(B, Y, H, U)) == [t.numel() for t in (*ins, *got)]
    before = _counted("rnnctl::sensitivity_nest_call")
    torch.ops.rnnctl.sensitivity_nest_call(*ins, *got, kernel)
    assert _counted("rnnctl::sensitivity_nest_call") == before + 1
    assert all(torch.equal(a, b) for a, b in zip(got, want))


@needs_compiler
def test_a_call_op_refuses_what_its_kernel_was_not_built_for():
    """Kernel ids differ by configuration. A tensor of another element count than the kernel
    was registered with, another dtype, not contiguous, not float, a kernel id nobody
    registered, a kernel of another op's arity, a library that is not there, an id registered
    again with other counts: each a RuntimeError saying which, before the kernel touches
    memory (the buffers stay as they were)."""
    B, n = 3, 6
    M, rhs = _spd(B, n, torch.float64)
    path, _ = solve.library(torch.float64, B, n)
    kernel = solve.kernel_id(torch.float64, B, n)
    assert kernel != solve.kernel_id(torch.float64, B, n + 1) and kernel != solve.kernel_id(torch.float32, B, n)
    handwritten.register_kernel(path, kernel, (B * n * n, B * n, B * n))
    handwritten.register_kernel(path, kernel, (B * n * n, B * n, B * n))  # (again, the same: no error)
    x = torch.full((B, n), 7.0, dtype=torch.float64)
    op = torch.ops.rnnctl.spd_solve_call
    with pytest.raises(RuntimeError, match="argument 2 must be a contiguous CPU tensor of 18 elements"):
        op(M, rhs, x[:2], kernel)
    with pytest.raises(RuntimeError, match="argument 1 must be .* of float64, not 18 of float32"):
        op(M, rhs.float(), x, kernel)
    with pytest.raises(RuntimeError, match=r"argument 0 .*\(contiguous: no\)"):
        op(M.transpose(1, 2), rhs, x, kernel)
    with pytest.raises(RuntimeError, match="float32 or float64 tensors, not a dtype other than float32/64"):
        op(M.half(), rhs.half(), x.half(), kernel)
    with pytest.raises(RuntimeError, match="no kernel 12345 registered"):
        op(M, rhs, x, 12345)
    with pytest.raises(RuntimeError, match="takes 3 tensors, not 5"):
        torch.ops.rnnctl.rigid_terms_call(M, rhs, x, M, x, kernel)
    assert bool((x == 7.0).all())
    with pytest.raises(RuntimeError, match="cannot load the kernel library /nowhere/rnnctl_solve.so"):
        handwritten.register_kernel("/nowhere/rnnctl_solve.so", 54321, (1, 1, 1))
    with pytest.raises(RuntimeError, match="was registered with other sizes"):
        handwritten.register_kernel(path, kernel, (1, 1, 1))


@needs_compiler
def test_the_c_shims_a_package_calls_run_the_kernel_and_refuse_as_the_ops():
    """The ops' C shim forms (calls.cpp's aoti_torch_cpu_<op>, declared to inductor by
    handwritten.AOTI_SHIMS, as an AOTInductor package calls them: borrowed tensor handles, the
    kernel id, a nullptr for a result): named as inductor names a custom op's shim, found by the
    dynamic linker once calls_global has run, writing what the dispatcher's op writes bit for
    bit, counted as its calls; a mismatch returns an error code and leaves its words for
    last_call_error (the buffer untouched), and the next good call clears them."""
    import ctypes

    from torch._inductor.codegen.cpp_wrapper_cpu import CppWrapperCpu

    for op, decl in handwritten.AOTI_SHIMS.items():
        name = CppWrapperCpu.get_c_shim_func_name(op, "cpu")
        assert decl.startswith(f"AOTITorchError {name}(") and decl.endswith(", AtenTensorHandle* unused)"), decl
    handwritten.calls_global()
    fn = ctypes.CDLL(None).aoti_torch_cpu_spd_solve_call  # (the process's global symbols: as a package's .so)
    fn.restype, fn.argtypes = ctypes.c_int32, [ctypes.c_void_p] * 3 + [ctypes.c_int64, ctypes.c_void_p]
    B, n = 4, 6
    M, rhs = _spd(B, n, torch.float64)
    kernel = solve.kernel_id(torch.float64, B, n)
    handwritten.register_kernel(solve.library(torch.float64, B, n)[0], kernel, (B * n * n, B * n, B * n))

    def shim(*tensors) -> int:
        capsules = torch._C._aoti.unsafe_alloc_void_ptrs_from_tensors(list(tensors))
        from rnnctl.sim.package import _capsule_pointer, _new_capsule

        handles = [_capsule_pointer(c, None) for c in capsules]
        try:
            return fn(*handles, kernel, None)
        finally:  # (the handles freed: taken back as tensors)
            torch._C._aoti.alloc_tensors_by_stealing_from_void_ptrs([_new_capsule(h, None, None) for h in handles])

    x = torch.full((B, n), 7.0, dtype=torch.float64)
    assert shim(M, rhs, x[:3].contiguous()) != 0
    assert "argument 2 must be a contiguous CPU tensor of 24 elements of float64, not 18" in handwritten.last_call_error()
    assert bool((x == 7.0).all())
    assert shim(M, rhs.float(), x) != 0 and "argument 1 must be" in handwritten.last_call_error()
    before = _counted("rnnctl::spd_solve_call")
    assert shim(M, rhs, x) == 0 and handwritten.last_call_error() == ""
    assert _counted("rnnctl::spd_solve_call") == before + 1
    assert torch.equal(x, solve.solve(M, rhs, kernel)) and torch.equal(x, solve.solve(M, rhs))
