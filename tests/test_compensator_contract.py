"""The compensator's contract with a caller (rnnctl.control.compensator): what forward and adapt
return and keep, buffers not parameters, clear errors, subsets of the batch."""
import pytest
import torch
from torch import nn

from tests.common import seeded_net


def test_forward_returns_a_tensor_the_caller_owns():
    a, b = seeded_net(), seeded_net()
    u = torch.randn(1, 2, generator=torch.Generator().manual_seed(0))
    ya, yb = a(u), b(u)
    ya.clamp_(min=1e9)  # the caller scribbles on its result ...
    assert torch.equal(a.y_last, yb) and torch.equal(a(u), b(u))  # ... the network's history is intact


def test_histories_are_detached_and_no_graph_grows():
    m = seeded_net()
    u = torch.zeros(1, 2, requires_grad=True)
    for _ in range(30):
        y = m(u)
        m.adapt(0.01 * torch.ones(1, 3))
    assert not m.u_last.requires_grad and not m.y_last.requires_grad and not m.y_last2.requires_grad

    def nodes(t):
        seen, todo = set(), [t.grad_fn]
        while todo:
            f = todo.pop()
            if f is None or f in seen:
                continue
            seen.add(f)
            todo += [g for g, _ in f.next_functions]
        return len(seen)

    n5 = nodes(y)
    for _ in range(50):
        y = m(u)
        m.adapt(0.01 * torch.ones(1, 3))
    assert nodes(y) == n5  # one step's graph, however long the run


def test_a_graph_through_yhat_survives_adapt():
    """Learning something upstream of u through yhat: backward after adapt must work and give
    the gradient of the step that built the graph."""
    m = seeded_net(B=2)
    w = torch.tensor([0.3, -0.2], requires_grad=True)  # an upstream parameter
    u = torch.ones(2, 2) * w
    y = m(u)
    V0, W0, x0 = m.V.clone(), m.W.clone(), m.x_last.clone()
    m.adapt(0.1 * torch.ones(2, 3))
    assert not torch.equal(m.V, V0)
    y.sum().backward()  # raised "modified by an inplace operation" when adapt wrote V in place

    def f(w):
        x = torch.cat((torch.ones(2, 2) * w, x0[:, 2:]), -1)
        return torch.einsum("byh,bh->by", V0, torch.sigmoid(m.lam * torch.einsum("bhx,bx->bh", W0, x))).sum()

    g = torch.func.grad(f)(w.detach())  # the same step's network, rebuilt from its saved weights
    assert torch.allclose(w.grad, g, rtol=1e-12, atol=1e-14)


def test_weights_are_buffers_not_parameters():
    class Parent(nn.Module):
        def __init__(self):
            super().__init__()
            self.head = nn.Linear(3, 3, dtype=torch.float64)
            self.comp = seeded_net()

    p = Parent()
    assert {n for n, _ in p.named_parameters()} == {"head.weight", "head.bias"}
    assert {"comp.V", "comp.W"} <= set(p.state_dict())
    p.requires_grad_(True)
    p.comp(torch.zeros(1, 2))
    p.comp.adapt(torch.ones(1, 3))  # broke when V was a Parameter that requires_grad_ switched on
    assert not p.comp.V.requires_grad


def test_adapt_needs_a_forward_first():
    m = seeded_net()
    with pytest.raises(RuntimeError, match="forward first"):
        m.adapt(torch.ones(1, 3))
    m(torch.zeros(1, 2))
    m.adapt(torch.ones(1, 3))
    with pytest.raises(RuntimeError, match="forward first"):
        m.adapt(torch.ones(1, 3))
    m(torch.zeros(1, 2))
    state = m.state_dict()  # between a forward and its adapt
    other = seeded_net()
    other.load_state_dict(state)
    other.adapt(torch.ones(1, 3))  # the pending forward travels with the state
    m.reset()
    with pytest.raises(RuntimeError, match="forward first"):
        m.adapt(torch.ones(1, 3))


def test_wrong_dtype_or_device_is_a_clear_error():
    m = seeded_net()
    with pytest.raises(ValueError, match=r"u is torch.float32 on cpu; this network is torch.float64 on cpu"):
        m(torch.zeros(1, 2, dtype=torch.float32))
    m(torch.zeros(1, 2))
    with pytest.raises(ValueError, match="r is torch.float32"):
        m.adapt(torch.zeros(1, 3, dtype=torch.float32))
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="cuda"):
            m(torch.zeros(1, 2, device="cuda"))


def test_unbatched_use_and_the_sensitivity_copy():
    a, b = seeded_net(), seeded_net()
    u = torch.tensor([0.2, -0.4])
    y = a(u)
    assert y.shape == (3,) and torch.equal(y, b(u[None])[0])
    assert a.adapt(torch.ones(3)).shape == () and a.grad_V(torch.ones(3)).shape == (3, 7)
    b.adapt(torch.ones(1, 3))
    P = a.sensitivity()
    assert torch.equal(P, a.dy_dV) and P.data_ptr() != a.dy_dV.data_ptr()
    for _ in range(3):
        a(u)
        a.adapt(torch.ones(3))
    assert not torch.equal(P, a.dy_dV)  # the copy stays as it was
    with pytest.raises(ValueError, match=r"\(batch, 2\) = \(2, 2\), got \(2,\)"):
        seeded_net(B=2)(u)


def test_select_keeps_a_subset_of_the_batch_exactly():
    B, T = 5, 12
    g = torch.Generator().manual_seed(1)
    us, rs = torch.randn(T, B, 2, generator=g), 0.1 * torch.randn(T, B, 3, generator=g)
    full = seeded_net(B=B, beta=torch.linspace(0.2, 0.9, B))
    for k in range(6):
        full(us[k])
        full.adapt(rs[k])
    keep = [3, 0]
    sub = full.select(keep)
    sub_mask = full.select(torch.tensor([True, False, False, True, False]))
    assert sub.batch == 2 and sub_mask.batch == 2 and torch.equal(sub.beta, full.beta[keep])
    # Batched kernels round differently at another batch size: 1e-12, as batch-equals-singles.
    for k in range(6, T):
        y_full = full(us[k])
        assert torch.allclose(sub(us[k, keep]), y_full[keep], rtol=0, atol=1e-12)
        assert torch.allclose(sub.adapt(rs[k, keep]), full.adapt(rs[k])[keep], rtol=1e-12, atol=0)
    assert torch.allclose(sub.V, full.V[keep], rtol=0, atol=1e-12)
    assert torch.equal(sub.guard_count, full.guard_count[keep])
    assert full.batch == B  # the original is untouched
    with pytest.raises(ValueError, match="index"):
        full.select([])
