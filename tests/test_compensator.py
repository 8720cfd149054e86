"""The RNN compensator: RTRL sensitivity and training law against autograd (float64)."""
import math

import pytest
import torch
from torch.autograd.functional import jacobian
from torch.func import functional_call

from rnnctl.control.compensator import RNNCompensator

SIZES = [  # (n_u, n_y, n_hidden, batch)
    (6, 6, 50, 1),
    (6, 6, 50, 3),
    (2, 3, 7, 1),
    (2, 3, 7, 6),
]


def gens(B, seed=0):
    return [torch.Generator().manual_seed(seed + b) for b in range(B)]


def inputs(T, B, n_u, seed=0):
    g = torch.Generator().manual_seed(1000 + seed)
    return torch.randn(T, B, n_u, generator=g)


def unroll(V, W, us, lam):
    """Independent reference: the network of Eq. 6-7 unrolled over us (T, B, U) -> (T, B, Y)."""
    B, Y = V.shape[0], V.shape[1]
    y1 = y2 = us.new_zeros(B, Y)
    ul = torch.zeros_like(us[0])
    out = []
    for u in us:
        x = torch.cat((u, ul, y1, y2), -1)
        y = torch.einsum("byh,bh->by", V, torch.sigmoid(lam * torch.einsum("bhx,bx->bh", W, x)))
        out.append(y)
        ul, y2, y1 = u, y1, y
    return torch.stack(out)


def block_diag_jac(jac):
    """(T, B, Y, B, Y, H) -> (T, B, Y, Y, H): each network's own block."""
    B = jac.shape[1]
    return torch.stack([jac[:, b, :, b] for b in range(B)], dim=1)


@pytest.mark.parametrize("n_u, n_y, n_hidden, B", SIZES)
def test_sensitivity_matches_autograd_over_unrolled_sequence(n_u, n_y, n_hidden, B):
    T, lam = 32, 1.3
    m = RNNCompensator(n_u, n_y, n_hidden, batch=B, lam=lam, init="paper", generator=gens(B))
    us = inputs(T, B, n_u)
    P = []
    for u in us:
        m(u)
        P.append(m.dy_dV.clone())
    P = torch.stack(P)
    V0, W0 = m.V.detach().clone(), m.W.detach().clone()
    ref = block_diag_jac(jacobian(lambda V: unroll(V, W0, us, lam), V0))
    err = (P - ref).abs().max().item()
    assert err < 1e-10, f"max |dy_dV - autograd| = {err:.3e}"
    # The recurrence is actually exercised: the recurrent part is far from zero.
    assert (P[-1] - P[0]).abs().max() > 1e-2


@pytest.mark.parametrize("n_u, n_y, n_hidden, B", SIZES)
def test_grad_v_matches_autograd(n_u, n_y, n_hidden, B):
    T, lam = 30, 1.0
    m = RNNCompensator(n_u, n_y, n_hidden, batch=B, lam=lam, init="paper", generator=gens(B, 7))
    us = inputs(T, B, n_u, seed=3)
    for u in us:
        y = m(u)
    d = torch.randn(B, n_y, generator=torch.Generator().manual_seed(9))
    r = d - y
    V = m.V.detach().clone().requires_grad_(True)
    f = 0.5 * (d - unroll(V, m.W.detach(), us, lam)[-1]).square().sum()
    (gref,) = torch.autograd.grad(f, V)
    err = (m.grad_V(r) - gref).abs().max().item()
    assert err < 1e-10, f"max |grad_V - autograd| = {err:.3e}"


def test_gradcheck_one_step_from_a_warm_state():
    """forward is differentiable in u, V and W at any state (the histories, stored detached,
    are constants of the step; the recurrence through V is the RTRL test above)."""
    B, n_u, n_y, H = 2, 2, 3, 5
    m = RNNCompensator(n_u, n_y, H, batch=B, init="paper", generator=gens(B))
    for u in inputs(3, B, n_u):
        m(u)
        m.adapt(0.1 * torch.ones(B, n_y))
    warm = {k: v.clone() for k, v in m.state_dict().items()}
    u = inputs(1, B, n_u, seed=3)[0].requires_grad_(True)
    V = m.V.detach().clone().requires_grad_(True)
    W = m.W.detach().clone().requires_grad_(True)

    def f(u, V, W):
        m.load_state_dict(warm)
        return functional_call(m, {"V": V, "W": W}, (u,))

    assert torch.autograd.gradcheck(f, (u, V, W), eps=1e-6, atol=1e-8)


def test_check_autograd_switch_runs_while_training():
    m = RNNCompensator(3, 2, 6, batch=4, init="paper", generator=gens(4), check_autograd=True)
    g = torch.Generator().manual_seed(0)
    for _ in range(15):
        m(torch.randn(4, 3, generator=g))
        m.adapt(0.1 * torch.randn(4, 2, generator=g))  # raises if recursion and autograd disagree


def eq23_reference(m, us):
    """alpha of Eq. 23 built term by term from A = V diag(H') W and J_i from autograd."""
    lam, U, Y, H = m.lam, m.n_u, m.n_y, m.n_hidden
    V, W = m.V.detach(), m.W.detach()
    ys = unroll(V, W, us, lam)
    jac = block_diag_jac(jacobian(lambda VV: unroll(VV, W, us, lam), V))  # (T, B, Y, Y, H)
    alphas = []
    for b in range(V.shape[0]):
        y1, y2 = ys[-2, b], ys[-3, b]
        x = torch.cat((us[-1, b], us[-2, b], y1, y2))
        h = torch.sigmoid(lam * W[b] @ x)
        A = V[b] @ torch.diag(lam * h * (1 - h)) @ W[b]  # (Y, X)
        J = torch.zeros(Y, 2 * U + 2 * Y, H)  # J_i = dx/dV_i
        J[:, 2 * U:2 * U + Y, :] = jac[-2, b].permute(1, 0, 2)
        J[:, 2 * U + Y:, :] = jac[-3, b].permute(1, 0, 2)
        den = h @ h + sum((A @ J[i]).square().sum() for i in range(Y))
        s = sum(A[n] @ J[n] @ h for n in range(Y))
        S = A @ J.sum(0)
        alphas.append(torch.stack((2 * (1 + S.square().sum() / s) / den, 2 / den)))
    return torch.stack(alphas).unbind(-1)  # Eq. 23 and the normalized rate, each (B,)


@pytest.mark.parametrize("n_u, n_y, n_hidden, B", [(2, 3, 7, 2), (2, 3, 7, 6), (6, 6, 50, 2)])
def test_conic_rate_equals_eq23(n_u, n_y, n_hidden, B):
    m = RNNCompensator(n_u, n_y, n_hidden, batch=B, lam=0.7, init="paper", generator=gens(B, 4), guard_tol=0.0)
    us = inputs(12, B, n_u, seed=5)
    for u in us:
        m(u)
    eq23, normalized = eq23_reference(m, us)
    # guard_tol = 0: only a non-positive rate falls back.
    ref = torch.where(eq23 > 0, eq23, normalized)
    got = m.conic_rate()
    print("Eq. 23 rates", eq23.tolist())
    assert ((got - ref).abs() / ref.abs()).max() < 1e-10, (got, ref)
    assert ((eq23 > 0) & ((eq23 - normalized).abs() > 1e-6 * normalized)).any(), "correction never exercised"


@pytest.mark.parametrize("beta", [0.2, 0.5, 0.8])
def test_with_j_zero_the_law_is_nlms_with_step_2beta(beta):
    B = 3
    m = RNNCompensator(4, 3, 9, batch=B, beta=beta, init="paper", generator=gens(B))
    u = inputs(1, B, 4)[0]
    y = m(u)  # first step: J = 0
    h = m.h_last.clone()
    assert torch.allclose(m.conic_rate(), 2 / h.square().sum(-1), rtol=1e-14, atol=0)
    r = torch.randn(B, 3, generator=torch.Generator().manual_seed(2))
    m.adapt(r)
    y_post = torch.einsum("byh,bh->by", m.V, h)
    # a-posteriori error (1 - 2 beta) r: deadbeat at beta = 0.5
    assert (y + r - y_post - (1 - 2 * beta) * r).abs().max() < 1e-12
    assert (m.guard_count == 0).all()


def test_truncated_gradient_drops_recurrent_terms():
    B = 2
    m = RNNCompensator(2, 3, 7, batch=B, init="paper", generator=gens(B), truncate=True)
    for u in inputs(10, B, 2):
        m(u)
    expected = torch.zeros_like(m.dy_dV)
    for n in range(3):
        expected[:, n, n, :] = m.h_last
    assert torch.equal(m.dy_dV, expected)
    assert torch.allclose(m.conic_rate(), 2 / m.h_last.square().sum(-1), rtol=1e-14, atol=0)


def test_guard_engages_exactly_where_it_should():
    B, Y, H = 4, 3, 5
    m = RNNCompensator(2, Y, H, batch=B, init="paper", generator=gens(B), guard_tol=1e-3)
    h = torch.rand(B, H, generator=torch.Generator().manual_seed(0)) + 0.1
    Q = torch.zeros(B, Y, Y, H)
    # b = 0: Q = 0 -> exact NLMS, no guard event.
    # b = 1: only off-diagonal blocks -> s = 0 while Q != 0 -> guard.
    Q[1, 0, 1] = 0.3
    # b = 2: s large and positive -> the correction is used.
    Q[2, 0, 0] = 0.2 * h[2]
    Q[2, 1, 0] = 0.1
    # b = 3: s negative with 1 + ||S||^2 / s < 0 -> negative rate -> guard.
    Q[3, 0, 0] = -0.01 * h[3]
    Q[3, 1, 0] = 0.5
    m.h_last.copy_(h)
    P = Q.clone()
    for n in range(Y):
        P[:, n, n, :] += h
    m.dy_dV.copy_(P)
    m.refresh_rate_terms()
    den = h.square().sum(-1) + Q.square().sum((1, 2, 3))
    s = torch.einsum("bnnj,bj->b", Q, h)
    SS = Q.sum(2).square().sum((1, 2))
    assert s[1] == 0 and s[2] > 0 and (1 + SS[3] / s[3]) < 0
    alpha = m.adapt(torch.ones(B, Y))
    expected = 2 / den
    expected[2] = 2 * (1 + SS[2] / s[2]) / den[2]
    assert torch.allclose(alpha, expected, rtol=1e-14, atol=0)
    assert m.guard_count.tolist() == [0, 1, 0, 1]
    with pytest.raises(RuntimeError, match="forward first"):  # the same step twice
        m.adapt(torch.ones(B, Y))
    m.refresh_rate_terms()  # the hand-written state stands for a forward again
    m.adapt(torch.ones(B, Y), active=torch.tensor([True, False, True, True]))
    assert m.guard_count.tolist() == [0, 1, 0, 2]


@pytest.mark.parametrize("law", ["conic", "nlms", "fixed"])
def test_batch_equals_singles(law):
    B, T = 6, 25
    us = inputs(T, B, 2, seed=1)
    rs = inputs(T, B, 3, seed=2) * 0.1
    betas = torch.linspace(0.2, 0.9, B)
    big = RNNCompensator(2, 3, 7, batch=B, beta=betas, law=law, init="paper", generator=gens(B), lr=0.01)
    ys = []
    for u, r in zip(us, rs):
        ys.append(big(u))
        big.adapt(r)
    ys = torch.stack(ys)
    for b in range(B):
        one = RNNCompensator(2, 3, 7, batch=1, beta=float(betas[b]), law=law, init="paper",
                             generator=gens(1, b), lr=0.01)
        for k in range(T):
            y = one(us[k, b:b + 1])
            one.adapt(rs[k, b:b + 1])
            assert torch.allclose(y, ys[k, b:b + 1], rtol=0, atol=1e-12)
        assert torch.allclose(one.V, big.V[b:b + 1], rtol=0, atol=1e-12)


def test_state_dict_round_trip_resumes_bit_for_bit():
    B = 3
    us, rs = inputs(40, B, 2, seed=4), 0.1 * inputs(40, B, 3, seed=5)
    a = RNNCompensator(2, 3, 7, batch=B, init="paper", generator=gens(B))
    for k in range(20):
        a(us[k])
        a.adapt(rs[k])
    a(us[20])  # checkpoint between a forward and its adapt
    state = {k: v.clone() for k, v in a.state_dict().items()}
    b = RNNCompensator(2, 3, 7, batch=B, init="zero_output", generator=gens(B, 99))
    b.load_state_dict(state)
    for m in (a, b):
        m.adapt(rs[20])
    for k in range(21, 40):
        ya, yb = a(us[k]), b(us[k])
        assert torch.equal(ya, yb)
        assert torch.equal(a.adapt(rs[k]), b.adapt(rs[k]))
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_init_modes_and_reset():
    m = RNNCompensator(2, 3, 7, batch=2, init="zero_output", generator=gens(2))
    assert (m.V == 0).all() and (m.W.abs() <= 1).all() and (m.W != 0).any()
    assert (m(torch.ones(2, 2)) == 0).all()
    p = RNNCompensator(2, 3, 7, batch=2, init="paper", generator=gens(2))
    assert torch.equal(p.W, m.W) and (p.V.abs() <= 1).all() and (p.V != 0).any()
    p(torch.ones(2, 2))
    p.reset(u_prev=torch.full((2, 2), 0.5))
    assert (p.y_last == 0).all() and (p.dy_dV == 0).all() and (p.u_last == 0.5).all()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(law="adam"), "law must be one of"),
        (dict(init="xavier"), "init must be one of"),
        (dict(beta=0.0), r"beta must lie in \(0, 1\]"),
        (dict(beta=1.5), r"beta must lie in \(0, 1\]"),
        (dict(beta=torch.ones(3)), "shape"),
        (dict(lam=0.0), "lam"),
        (dict(n_hidden=0), "n_hidden"),
        (dict(train_w=True), "lr_w"),
        (dict(dtype=torch.int32), "dtype"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RNNCompensator(2, 3, **kwargs)


def test_bad_input_shape():
    m = RNNCompensator(2, 3, batch=2)
    with pytest.raises(ValueError, match=r"shape \(batch, 2\) = \(2, 2\)"):
        m(torch.zeros(3, 2))
    m(torch.zeros(2, 2))
    with pytest.raises(ValueError, match="r must have shape"):
        m.adapt(torch.zeros(2, 2))


def test_train_w_takes_a_plain_gradient_step():
    m = RNNCompensator(2, 3, 5, batch=1, init="paper", generator=gens(1), train_w=True, lr_w=0.01)
    u = torch.randn(1, 2, generator=torch.Generator().manual_seed(0))
    m(u)
    r = torch.randn(1, 3, generator=torch.Generator().manual_seed(1))
    x = m.x_last.clone()
    W = m.W.detach().clone().requires_grad_(True)
    V = m.V.detach().clone()
    y_of_w = torch.einsum("byh,bh->by", V, torch.sigmoid(m.lam * torch.einsum("bhx,bx->bh", W, x)))
    f = 0.5 * (r + torch.einsum("byh,bh->by", V, m.h_last) - y_of_w).square().sum()
    (gW,) = torch.autograd.grad(f, W)  # d/dW of 1/2 ||d - V H(W x)||^2 with d = yhat + r, x fixed
    W_expected = W.detach() - 0.01 * gW
    m.adapt(r)
    assert (m.W - W_expected).abs().max() < 1e-14


# ---------------------------------------------------------------- Theorem 2, numerically
def teacher_student(beta, N, seed=0, law="conic", v_scale=0.5):
    """Student with the teacher's W learns the teacher's V* online; returns sums and distances."""
    teacher = RNNCompensator(2, 3, 7, init="paper", generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        teacher.V.mul_(v_scale)
    student = RNNCompensator(2, 3, 7, init="zero_output", beta=beta, law=law)
    with torch.no_grad():
        student.W.copy_(teacher.W)
    v_star = teacher.V.detach().clone()
    dist0 = (student.V - v_star).norm().item()
    sum_r2, dist, worst_correction = [], [], 0.0
    total = 0.0
    for k in range(N):
        t = 0.05 * k
        u = torch.tensor([[math.sin(t) + 0.5 * math.sin(2.3 * t), math.cos(0.7 * t)]])
        r = teacher(u) - student(u)
        den = student.h_last.square().sum() + student.q_terms[:, 0].sum()
        alpha = student.adapt(r)
        worst_correction = max(worst_correction, (alpha * den / 2 - 1).item())  # Eq. 23's bracket - 1
        total += r.square().sum().item()
        sum_r2.append(total)
        dist.append((student.V - v_star).norm().item())
        if not total < 1e6:
            break
    return dict(sum_r2=sum_r2, dist0=dist0, dist=dist, worst_correction=worst_correction,
                guards=int(student.guard_count))


@pytest.mark.slow
@pytest.mark.parametrize("beta", [0.2, 0.5, 0.8])
def test_teacher_student_training_is_l2_stable(beta):
    N = 500
    run = teacher_student(beta, 4 * N)
    s_n, s_4n = run["sum_r2"][N - 1], run["sum_r2"][-1]
    # Bounded energy of r: quadrupling the horizon adds less than half of what the first N had.
    assert s_4n < 1.5 * s_n, (s_n, s_4n)
    # The weight error never grows past where it started.
    assert max(run["dist"]) <= run["dist0"] * (1 + 1e-9), (max(run["dist"]), run["dist0"])


# The guarded bracket's divergences are counted over teachers and betas in
# tests/test_evidence.py (test_theorem2_outcomes_counted_over_teachers_and_betas).


@pytest.mark.parametrize("n, start", [(6, 8), (7, 12), (4, 0), (2, 4), (1, 2)])
def test_the_traced_recurrent_columns_are_widened_and_equal_the_eager_ones(n, start, monkeypatch):
    """The traced form multiplies W's columns from ``widened_start`` on (a multiple of 16
    columns where W has them: the biped's 12 recurrent columns from column 8) and keeps the
    recurrent ones: the same A_r as the library product, to rounding."""
    from rnnctl import ops
    from rnnctl.control import compensator

    assert compensator.widened_start(2 * n, 4 * n) == start
    asked = []
    real = compensator.widened_start
    monkeypatch.setattr(compensator, "widened_start", lambda *a: asked.append(a) or real(*a))
    net = RNNCompensator(n, n, 50, batch=3, dtype=torch.float64, init="paper", generator=gens(3))
    h = torch.sigmoid(torch.randn(3, 50, dtype=torch.float64, generator=torch.Generator().manual_seed(1)))
    eager = net._recurrent_columns(h)
    assert not asked  # (eager: the library product of the recurrent columns alone)
    with ops.traced_forms():
        traced = net._recurrent_columns(h)
    assert asked == [(2 * n, 4 * n)]
    assert traced.shape == eager.shape == (3, n, 2 * n)
    torch.testing.assert_close(traced, eager, rtol=1e-14, atol=1e-14)
