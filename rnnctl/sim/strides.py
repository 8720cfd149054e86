"""An exact shortcut for inductor's stride analysis, a large part of a cold compile.

When inductor's C++ backend vectorizes a loop it asks, for every load and store of every fused
node, how the memory index moves as the vectorized variable steps by one
(``torch._inductor.sizevars.stride_at_vec_range``). Its answer runs ``sympy.simplify`` on the
index and on the difference, a general simplifier that takes tens of milliseconds an index;
the closed loop's step asks for hundreds of indices (the Panda's for thousands), so this
analysis was over a third of the biped's cold compile (docs/speed.md, "Cold compiles").

Most of those indices are integer polynomials in the loop variables (sums of products of
symbols and integers, no floor division, modulus or comparison). For such an index f the
stride is f(x + 1) - f(x), which ``sympy.expand`` writes out exactly; where that is an integer
it is what inductor's ``sympy.simplify`` returns too (the two expressions are the same
polynomial, and a constant polynomial simplifies to its constant). :func:`install` puts a
function in front of inductor's that answers those indices so and hands every other index
(a FloorDiv, a ModularIndexing, a stride that is not constant) to inductor's own, unchanged.

Checked by tests/test_strides.py (the shortcut's answers against inductor's, on given indices
and on every index of a compile, and that the shortcut answered some); a cold compile of the
biped's and of the Panda's replayed step wrote the same C++ source, byte for byte, with and
without it (docs/speed.md). Where this torch's inductor has no such function (another
version), :func:`install` leaves inductor alone.
"""
from __future__ import annotations

import functools
import threading

_lock = threading.Lock()
_installed = False
# calls answered here, and handed on to inductor's own (for the tests and docs/speed.md)
counts = {"shortcut": 0, "inductor": 0}
# True: also ask inductor's own function for every index answered here, and raise
# AssertionError where the two differ (tests/test_strides.py; slow, for checking only)
check = False


def _integer_polynomial(expr) -> bool:
    """Whether expr is built only from integers, symbols, sums, products and powers with
    non-negative integer exponents."""
    import sympy

    stack = [expr]
    while stack:
        e = stack.pop()
        if e.is_Integer or e.is_Symbol:
            continue
        if e.is_Add or e.is_Mul:
            stack.extend(e.args)
        elif e.is_Pow and e.exp.is_Integer and e.exp >= 0:
            stack.append(e.base)
        else:
            return False
    return isinstance(expr, sympy.Expr)


def polynomial_stride(index, var):
    """index(var + 1) - index(var) as an integer where index is an integer polynomial whose
    difference in var is a constant; None otherwise (ask inductor)."""
    import sympy

    if not _integer_polynomial(index):
        return None
    if not index.has(var):
        return sympy.S.Zero
    diff = sympy.expand(index.xreplace({var: var + 1}) - index)
    return diff if diff.is_Integer else None


def install() -> bool:
    """Put the shortcut in front of inductor's ``stride_at_vec_range`` (once a process, where
    it is there: torch 2.4-2.13). Returns whether it is in place."""
    global _installed
    with _lock:
        if _installed:
            return True
        try:
            from torch._inductor import sizevars
            from torch._inductor.codegen import cpp
        except Exception:
            return False
        original = getattr(sizevars, "stride_at_vec_range", None)
        if original is None or getattr(cpp, "stride_at_vec_range", None) is not original:
            return False  # (another inductor: leave it as it is)

        @functools.lru_cache(maxsize=None)
        def stride_at_vec_range(index, var, vec_length=None):
            stride = polynomial_stride(index, var)
            if stride is None:
                counts["inductor"] += 1
                return original(index, var, vec_length)
            counts["shortcut"] += 1
            if check:
                theirs = original(index, var, vec_length)
                assert theirs == stride, f"stride of {index} in {var}: {stride} here, {theirs} by inductor"
            return stride

        stride_at_vec_range.inductor_original = original
        sizevars.stride_at_vec_range = stride_at_vec_range
        cpp.stride_at_vec_range = stride_at_vec_range
        _installed = True
        return True
