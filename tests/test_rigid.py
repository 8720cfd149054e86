"""The hand-written rigid-body terms (rnnctl.sim.rigid, rigid.cpp) against RigidBodyModel's own
CRBA and RNEA (batched torch, float64), on random states of the shipped MJCF robots."""
import pytest
import torch

from rnnctl import ops
from rnnctl.robots import BipedModel, make_robot
from rnnctl.sim import compiled, rigid

needs_compiler = pytest.mark.skipif(compiled.compiler_problem() is not None, reason="no C++ compiler")


def _kernel(model, q, qd, scale):
    B, n = q.shape
    if scale is None:
        scale = torch.ones(B, model.n_links, dtype=q.dtype)
    nan = float("nan")
    M, bias = torch.full((B, n, n), nan, dtype=q.dtype), torch.full((B, n), nan, dtype=q.dtype)
    torch.ops.rnnctl.rigid_terms(q, qd, scale, M, bias, rigid.robot_key(model))
    return M, bias


def _state(model, B, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = 2 * torch.rand(B, model.n, dtype=dtype, generator=g) - 1
    qd = 3 * torch.randn(B, model.n, dtype=dtype, generator=g)
    scale = 0.5 + 2 * torch.rand(B, model.n_links, dtype=dtype, generator=g)
    return q, qd, scale


@needs_compiler
@pytest.mark.parametrize("name,B,damping", [("panda", 1, True), ("panda", 5, True), ("panda", 16, True),
                                            ("iiwa14", 5, False), ("two_link", 5, False), ("biped_mjcf", 5, False)])
def test_the_kernel_equals_the_model(name, B, damping):
    """M and the bias equal RigidBodyModel.terms to 1e-13 of their largest entry in float64
    (the sums are taken in another order: ulps), with and without link scales (and the Panda
    with joint damping too); float32 to 2e-6 (the float32 kernel against the float64 model).
    B: one lane of a vector, a remainder of a vector (4 lanes in float64, 8 in float32),
    whole vectors. (A library is built per robot, dtype and batch: a second or two each.)"""
    base = make_robot(name)
    for model in (base, base.with_damping()) if damping else (base,):
        for dtype, tol in ((torch.float64, 1e-13), (torch.float32, 2e-6)):
            m = model.to(dtype=dtype)
            q, qd, scale = _state(m, B, dtype)
            for s in (None, scale):
                got = _kernel(m, q, qd, s)
                want = model.terms(q.double(), qd.double(), None if s is None else s.double())
                for g, w in zip(got, want):
                    assert (g.double() - w).abs().max() <= tol * w.abs().max(), (name, dtype, B, s is None)
                assert torch.equal(got[0], got[0].transpose(-1, -2))  # M symmetric exactly


@needs_compiler
def test_hand_written_terms_call_the_kernel_only_where_traced():
    """HandWritten: its loop_terms are the model's own eagerly (bit for bit, the same call),
    and the kernel's in the traced forms (what the replay's iteration compiles)."""
    model = make_robot("panda")
    hand = rigid.HandWritten(model)
    q, qd, scale = _state(model, 4, torch.float64)
    M0, (b0,) = model.loop_terms(q, qd, scale)
    M1, (b1,) = hand.loop_terms(q, qd, scale)
    assert torch.equal(M0, M1) and torch.equal(b0, b1)
    with ops.traced_forms():
        M2, (b2,) = hand.loop_terms(q, qd, scale)
    Mk, bk = _kernel(model, q, qd, scale)
    assert torch.equal(M2, Mk) and torch.equal(b2, bk)
    assert (M2 - M0).abs().max() <= 1e-13 * M0.abs().max()
    assert hand.n == model.n and hand.link_names == model.link_names and hand.dtype == model.dtype


def test_the_replays_loop_gets_hand_written_robots():
    """hand_written_loop wraps the loop's robots (the true one, the controller's), one wrapper
    for one model, in a copy of the loop: the rigid-body model's terms and every robot's
    solve, the biped's closed form keeping its own terms; with both off, the loop itself."""
    from rnnctl import ComputedTorquePD, gains_from_frequency
    from rnnctl.sim.loop import ClosedLoop

    for model in (make_robot("panda"), BipedModel.paper()):
        ctl = ComputedTorquePD(model, 0.005, *gains_from_frequency(20.0, 1.0, 0.005))
        loop = ClosedLoop(model, ctl, torch.zeros(12, model.n), batch=2)
        assert rigid.hand_written_loop(loop, terms=False, solve=False) is loop
        hand = rigid.hand_written_loop(loop)
        assert hand is not loop and loop.base is model and loop.controller.model is model
        assert isinstance(hand.base, rigid.HandWritten) and hand.controller.model is hand.base
        assert hand.base.model is model and hand.controller is not loop.controller and hand.base.hand_solve
        assert (hand.base.key is not None) == (not isinstance(model, BipedModel))
        assert rigid.hand_written_loop(loop, terms=False).base.key is None
        chunks = rigid.hand_written_loops([loop.select([0]), loop.select([1])])  # (a batch's chunks)
        assert chunks[0].base is chunks[1].base and chunks[0].base.model is model
    _join_builds()


def _join_builds():
    """Wait for the libraries hand_written_loop started building (prefetch threads), so that
    no build of this test lands in another's count."""
    import threading

    for t in threading.enumerate():
        if t.name in ("rnnctl-rigid-build", "rnnctl-solve-build"):
            t.join()


@needs_compiler
def test_the_op_names_what_is_wrong():
    model = make_robot("two_link")
    q, qd, scale = _state(model, 3, torch.float64)
    key = rigid.robot_key(model)
    M, bias = torch.empty(3, model.n, model.n, dtype=torch.float64), torch.empty(3, model.n, dtype=torch.float64)
    with pytest.raises(ValueError, match="no robot 'nobody'"):
        torch.ops.rnnctl.rigid_terms(q, qd, scale, M, bias, "nobody")
    with pytest.raises(ValueError, match="bias must be"):
        torch.ops.rnnctl.rigid_terms(q, qd, scale, M, bias[:2], key)
    with pytest.raises(ValueError, match="scale must be"):  # (not contiguous)
        torch.ops.rnnctl.rigid_terms(q, qd, scale[:, :1].expand(3, 2), M, bias, key)
    with pytest.raises(ValueError, match=r"scale must be .* shape \(3, 2\)"):  # (one factor a link)
        torch.ops.rnnctl.rigid_terms(q, qd, scale[:, :1].contiguous(), M, bias, key)
    with pytest.raises(ValueError, match="qd must be"):
        torch.ops.rnnctl.rigid_terms(q, qd.float(), scale, M, bias, key)


@needs_compiler
def test_each_robot_is_built_once_and_its_parameters_are_its_key(monkeypatch, tmp_path):
    """A robot's key is its parameters' digest (a heavier link: another key, another
    library); one build per robot, dtype and batch, which a later process's first call
    (rigid._libs cleared) loads without building."""
    from rnnctl.sim import pool

    monkeypatch.setenv("RNNCTL_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(rigid, "_libs", {})
    built = []
    real = pool.build_library
    monkeypatch.setattr(pool, "build_library", lambda *a, **k: (built.append(a[1]), real(*a, **k)))
    model = make_robot("two_link")
    heavier = model.with_mass_scale(torch.tensor([1.0, 1.5], dtype=torch.float64))
    k1, k2 = rigid.robot_key(model), rigid.robot_key(heavier)
    assert k1 != k2 and k1 == rigid.robot_key(make_robot("two_link"))
    p1, _ = rigid.library(k1, torch.float64, 3)
    assert rigid.library(k1, torch.float64, 3)[0] == p1 and len(built) == 1
    assert len({p1, rigid.library(k1, torch.float64, 4)[0], rigid.library(k2, torch.float64, 3)[0],
                rigid.library(k1, torch.float32, 3)[0]}) == 4 and len(built) == 4
    rigid._libs.clear()
    assert rigid.library(k1, torch.float64, 3)[0] == p1 and len(built) == 4
    q, qd, _ = _state(model, 3, torch.float64)
    Mh, _ = _kernel(heavier, q, qd, None)
    assert (Mh - heavier.terms(q, qd)[0]).abs().max() <= 1e-13 * Mh.abs().max()
    assert (Mh - model.terms(q, qd)[0]).abs().max() > 1e-3 * Mh.abs().max()  # (the heavier robot's own)
