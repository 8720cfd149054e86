"""Physics checks of the biped model and the discrete plant (float64)."""
import math

import pytest
import torch
from torch.func import hessian, jacrev, jvp

from rnnctl.robots.biped import BipedModel
from rnnctl.control.plant import Plant, plant_step

THETA0 = torch.tensor([0.37, -1.0, 0.75, -0.15, 0.56, 3.85], dtype=torch.float64)

# docs/model.md §2 test vectors, given to 6 decimals.
C_REF = torch.tensor([
    [7.537358, 6.61892, 0.159005, -3.548622, -1.695694, -0.44198],
    [6.61892, 6.59016, 0.170156, -3.797486, -1.814613, -0.472976],
    [0.159005, 0.170156, 0.03891, 0.0, 0.0, 0.0],
    [-3.548622, -3.797486, 0.0, 3.304542, 1.814613, 0.472976],
    [-1.695694, -1.814613, 0.0, 1.814613, 1.427524, 0.44198],
    [-0.44198, -0.472976, 0.0, 0.472976, 0.44198, 0.18872],
], dtype=torch.float64)
H_REF = torch.tensor([198.888921, 168.65352, 4.05153, -90.420732, -43.207164, -11.26188], dtype=torch.float64)


@pytest.fixture
def model():
    return BipedModel.paper()


def random_states(B, seed=0):
    g = torch.Generator().manual_seed(seed)
    theta = THETA0 + 0.8 * torch.randn(B, 6, generator=g)
    thd = 2.0 * torch.randn(B, 6, generator=g)
    return theta, thd


def test_constants_match_model_md(model):
    # The reference is rounded to 6 decimals, hence 5e-7.
    assert (model.c - C_REF).abs().max() < 5e-7
    assert (model.h - H_REF).abs().max() < 5e-7
    # The appendix's c46 = m6 l5 b is a typo; the right entry is m6 l4 b (docs/model.md §2).
    assert model.c[3, 5].item() == pytest.approx(8.2 * 0.412 * 0.140, abs=1e-15)


def test_mass_matrix_spd_over_random_states(model):
    theta, _ = random_states(512)
    M = model.mass_matrix(theta)
    assert M.shape == (512, 6, 6)
    assert (M - M.transpose(-1, -2)).abs().max() == 0.0
    assert torch.linalg.eigvalsh(M).min() > 1e-4


def test_mdot_minus_2c_is_skew(model):
    theta, thd = random_states(64, seed=1)
    # Mdot = dM/dtheta . thd, exactly by forward-mode AD.
    _, Mdot = jvp(model.mass_matrix, (theta,), (thd,))
    diff = theta[:, :, None] - theta[:, None, :]
    Cmat = model.c * torch.sin(diff) * thd[:, None, :]  # C_ij = c_ij sin(th_i - th_j) thd_j
    N = Mdot - 2 * Cmat
    assert (N + N.transpose(-1, -2)).abs().max() < 1e-12
    # And C thd is the coriolis vector.
    assert (Cmat @ thd[..., None]).squeeze(-1).sub(model.coriolis(theta, thd)).abs().max() < 1e-12


def _com_positions_by_chain(theta, p):
    """Centre-of-mass positions walked joint by joint along the tree (independent of L)."""
    l, a = p["length"], p["com"]

    def e(t):
        return torch.stack((torch.sin(t), torch.cos(t)))

    knee = l[0] * e(theta[0])
    hip = knee + l[1] * e(theta[1])
    knee4 = hip - l[3] * e(theta[3])
    ankle5 = knee4 - l[4] * e(theta[4])
    return torch.stack([
        a[0] * e(theta[0]),
        knee + a[1] * e(theta[1]),
        hip + a[2] * e(theta[2]),
        hip - (l[3] - a[3]) * e(theta[3]),
        knee4 - (l[4] - a[4]) * e(theta[4]),
        ankle5 - a[5] * e(theta[5]),
    ])  # (6, 2)


def test_euler_lagrange_by_autograd(model):
    p = {"length": model.length, "com": model.com}
    m, inertia, g = model.mass, model.inertia, model.g

    def lagrangian(q, qd):
        pos, vel = jvp(lambda qq: _com_positions_by_chain(qq, p), (q,), (qd,))
        T = 0.5 * (m * (vel ** 2).sum(-1)).sum() + 0.5 * (inertia * qd ** 2).sum()
        V = g * (m * pos[:, 1]).sum()
        return T - V

    theta, thd = random_states(8, seed=2)
    for q, qd in zip(theta, thd):
        M_ad = hessian(lagrangian, argnums=1)(q, qd)
        dL_dq = jacrev(lagrangian, argnums=0)(q, qd)
        d2L_dqd_dq = jacrev(jacrev(lagrangian, argnums=1), argnums=0)(q, qd)
        # Euler-Lagrange: M qdd + (d2L/dqd dq) qd - dL/dq = tau, so C qd + G = (d2L/dqd dq) qd - dL/dq.
        rest = d2L_dqd_dq @ qd - dL_dq
        G_ad = -jacrev(lagrangian, argnums=0)(q, torch.zeros(6))  # at rest: G = dV/dq
        assert (M_ad - model.mass_matrix(q)).abs().max() < 1e-12
        assert (G_ad - model.gravity(q)).abs().max() < 1e-11
        assert (rest - G_ad - model.coriolis(q, qd)).abs().max() < 1e-11


def test_energy_matches_lagrangian_terms(model):
    theta, thd = random_states(5, seed=3)
    M = model.mass_matrix(theta)
    z = model.com_positions(theta)[..., 1]
    expected = 0.5 * torch.einsum("bi,bij,bj->b", thd, M, thd) + model.g * (model.mass * z).sum(-1)
    assert (model.energy(theta, thd) - expected).abs().max() < 1e-12


def _energy_drift(model, dt, horizon=0.3):
    plant = Plant(model, dt)
    th_prev = THETA0.clone()
    th = THETA0.clone()
    e0 = model.energy(THETA0, torch.zeros(6))
    worst = 0.0
    for _ in range(int(round(horizon / dt))):
        th_next = plant.step(th, th_prev, torch.zeros(6))
        # Central-difference velocity at the middle point: consistent to O(dt^2).
        worst = max(worst, (model.energy(th, (th_next - th_prev) / (2 * dt)) - e0).abs().item())
        th_prev, th = th, th_next
    return worst


def test_energy_drift_shrinks_with_dt(model):
    dts = [4e-3, 2e-3, 1e-3, 5e-4, 2.5e-4]
    drifts = [_energy_drift(model, dt) for dt in dts]
    orders = [math.log2(a / b) for a, b in zip(drifts, drifts[1:])]
    print("energy drift", dict(zip(dts, drifts)), "observed orders", orders)
    # Eq. 11 uses a backward-difference velocity in C thd: a first-order scheme. Observed
    # orders climb towards 1 as dt shrinks (0.71, 0.86, 0.93, ... at the time of writing).
    assert all(d1 > d2 for d1, d2 in zip(drifts, drifts[1:]))
    assert all(o > 0.6 for o in orders), orders
    assert 0.9 < orders[-1] < 1.2, orders


@pytest.mark.parametrize("B", [1, 2, 6, 24])
def test_batch_equals_loop_of_singles(model, B):
    theta, thd = random_states(B, seed=4)
    g = torch.Generator().manual_seed(5)
    tau = 10 * torch.randn(B, 6, generator=g)
    ext = torch.randn(B, 6, generator=g)
    scale = 1 + torch.rand(B, 6, generator=g)
    true = model.with_mass_scale(scale)
    dt = 0.005
    batched = plant_step(true, theta, theta - dt * thd, tau, dt, ext)
    # The loop's form: the nominal model with the link scales of a mass fault.
    scaled = plant_step(model, theta, theta - dt * thd, tau, dt, ext, link_scale=scale)
    assert torch.allclose(scaled, batched, rtol=0, atol=1e-13), (scaled - batched).abs().max()
    Mb, Cb, Gb = true.mass_matrix(theta), true.coriolis(theta, thd), true.gravity(theta)
    for b in range(B):
        single = model.with_mass_scale(scale[b])
        assert torch.allclose(single.mass_matrix(theta[b]), Mb[b], rtol=0, atol=1e-13)
        assert torch.allclose(single.coriolis(theta[b], thd[b]), Cb[b], rtol=0, atol=1e-12)
        assert torch.allclose(single.gravity(theta[b]), Gb[b], rtol=0, atol=1e-12)
        one = Plant(single, dt).step(theta[b], theta[b] - dt * thd[b], tau[b], ext[b])
        assert torch.allclose(one, batched[b], rtol=0, atol=1e-13), (one - batched[b]).abs().max()


def test_mass_scale_changes_exactly_its_terms(model):
    scale = torch.ones(6)
    scale[1] = 1.5  # link 2 (stance thigh) 50% heavier
    f = model.with_mass_scale(scale)
    assert torch.equal(f.mass[[0, 2, 3, 4, 5]], model.mass[[0, 2, 3, 4, 5]])
    assert f.mass[1] == 1.5 * model.mass[1] and f.inertia[1] == 1.5 * model.inertia[1]
    # Link 2's com p_2 = l1 e1 + a2 e2 touches only coordinates 1 and 2.
    touched = torch.zeros(6, 6, dtype=torch.bool)
    touched[:2, :2] = True
    dc = f.c - model.c
    assert (dc[~touched] == 0).all()
    L = torch.tensor([model.length[0], model.com[1]])
    expected = 0.5 * model.mass[1] * torch.outer(L, L) + torch.diag(torch.tensor([0.0, 0.5 * model.inertia[1]]))
    assert (dc[:2, :2] - expected).abs().max() < 1e-13
    dh = f.h - model.h
    assert (dh[2:] == 0).all()
    assert (dh[:2] - 0.5 * model.g * model.mass[1] * L).abs().max() < 1e-12
    # Per-link terms reproduce a scaled robot linearly.
    C_k, h_k = model.link_terms()
    assert (torch.einsum("k,kij->ij", scale, C_k) - f.c).abs().max() < 1e-13
    assert (torch.einsum("k,ki->i", scale, h_k) - f.h).abs().max() < 1e-12
    # Per rollout, as the loop asks while a mass fault acts: the traced form (broadcasts and sums,
    # what torch.compile sees) against the einsum eager runs.
    from rnnctl import ops

    scales = 1 + 0.3 * torch.rand(4, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    c_e, h_e = model.constants(scales)
    with ops.traced_forms():
        c_t, h_t = model.constants(scales)
    assert c_t.shape == c_e.shape == (4, 6, 6) and h_t.shape == h_e.shape == (4, 6)
    assert (c_t - c_e).abs().max() < 1e-13 and (h_t - h_e).abs().max() < 1e-12
    assert (c_e[2] - model.with_mass_scale(scales[2]).c).abs().max() < 1e-13


def test_float32_and_unbatched_shapes():
    m32 = BipedModel.paper(dtype=torch.float32)
    th = THETA0.float()
    assert m32.mass_matrix(th).shape == (6, 6) and m32.mass_matrix(th).dtype == torch.float32
    assert m32.gravity(th[None].expand(3, 6)).shape == (3, 6)
    assert m32.joint_positions(th).shape == (8, 2)
    assert m32.energy(th, th).shape == ()


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda m: m.mass_matrix(torch.zeros(5)), "shape"),
        (lambda m: m.mass_matrix(torch.zeros(2, 3, 6)), "shape"),
        (lambda m: m.gravity(torch.tensor([0.0, 1, 2, 3, 4, float("nan")])), "non-finite"),
        (lambda m: m.coriolis(torch.zeros(6), torch.full((6,), float("inf"))), "non-finite"),
        (lambda m: m.with_mass_scale(torch.zeros(6)), "positive"),
        (lambda m: m.with_mass_scale(torch.ones(4)), "shape"),
        (lambda m: BipedModel(m.length, -m.mass, m.com, m.inertia), "mass must be positive"),
        (lambda m: BipedModel(0 * m.length, m.mass, 0 * m.com, m.inertia), "length must be positive"),
        (lambda m: BipedModel(m.length, m.mass, m.com, 0 * m.inertia), "inertia must be positive"),
        (lambda m: Plant(m, dt=0.0), "positive"),
        (lambda m: Plant(m, 0.005).step(torch.zeros(6), torch.zeros(6), torch.zeros(7)), "tau"),
    ],
)
def test_bad_input_raises_value_error(model, call, match):
    with pytest.raises(ValueError, match=match):
        call(model)


def test_table_1_is_the_papers_printed_table():
    """Paper Table 1 as printed (length m, mass kg, mass center m, inertia kg m^2), by link type:
    coxa (3), thigh (2, 4), calf (1, 5), foot (6, 7)."""
    printed = {"coxa": (0.204, 5.900, 0.070, 0.010), "thigh": (0.412, 13.20, 0.210, 0.067),
               "calf": (0.385, 7.700, 0.223, 0.010), "foot": (0.290, 8.200, 0.140, 0.028)}
    kind = {1: "calf", 2: "thigh", 3: "coxa", 4: "thigh", 5: "calf", 6: "foot"}
    m = BipedModel.paper()
    for link, k in kind.items():
        got = tuple(float(getattr(m, f)[link - 1]) for f in ("length", "mass", "com", "inertia"))
        assert got == printed[k], (link, got, printed[k])
    assert m.g == 9.81


def test_the_traced_angle_terms_equal_the_eager_ones_bit_for_bit():
    """Under torch.compile the sines and cosines are multiplied by exp(0 theta) (so that
    inductor computes them once, not in every loop that reads them): exactly 1, so the same
    bits, NaN where theta is not finite as the eager ones are, and -0.0 kept."""
    from rnnctl import ops
    from rnnctl.robots.biped import angle_terms

    theta = torch.randn(64, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(3)) * 4
    theta[0, :4] = torch.tensor([float("nan"), float("inf"), -float("inf"), -0.0], dtype=torch.float64)
    eager = angle_terms(theta)
    with ops.traced_forms():
        traced = angle_terms(theta)
    for a, b in zip(eager, traced):
        torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True)
        assert torch.equal(torch.signbit(a[~a.isnan()]), torch.signbit(b[~b.isnan()]))
