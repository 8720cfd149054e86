"""Evidence over seeds: failure labels, group statistics, both readings of Eq. 23, the bounded
bracket, and Theorem 2 counted over teachers instead of pinned to one (float64)."""
import math

import numpy as np
import pytest
import torch

from rnnctl.control.compensator import RNNCompensator
from rnnctl.sim.faults import FaultSet, Friction, MassFault, NonlinearFault
from rnnctl.sim.metrics import group_summary, label_failures
from rnnctl.sim.rollout import simulate
from rnnctl.sim.trajectory import GaitTrajectory
from tests.common import DT, biped_and_pd

CASE2 = [{"type": "friction"}, {"type": "mass", "onset": 0.3}]


def gens(seeds):
    return [torch.Generator().manual_seed(s) for s in seeds]


def _rows(res, controllers, faults):
    return [{"label": f"{c} {b}", "controller": c, "beta": None, "law": None, "rate_scale": None, "faults": f,
             **m} for b, (c, f, m) in enumerate(zip(controllers, faults, res.metrics))]


# --------------------------------------------------------------------------- failure labels
def test_failure_labels_on_constructed_rollouts():
    """Five rollouts under the same faults: PD; PD+RNN with a (nearly) frozen output layer that
    adds a constant offset on link 4, small (worse than PD, within the tolerance) and large
    (past it); one started so far off that it diverges; a healthy PD+RNN. Then the tolerance
    is lowered below PD's own worst error."""
    model, ctl = biped_and_pd()
    B = 5
    net = RNNCompensator(6, 6, 50, batch=B, beta=0.5, law="fixed", lr=1e-9, generator=gens(range(B)))
    net.V[1, 3] = -1e-3 / 50  # yhat_4 = sum_j V_4j h_j, h in (0, 1): about -5e-4 rad per step
    net.V[4, 3] = 1e-2 / 50
    net.V[2] = 50.0 * (2 * torch.rand(6, 50, generator=torch.Generator().manual_seed(0)) - 1)
    fs = FaultSet([Friction(), MassFault(onset=0.3)], B)
    res = simulate(model, ctl, GaitTrajectory(), 200, B, fs, net,
                   use_rnn=torch.tensor([False, True, True, True, True]), record=())
    rows = _rows(res, ["pd"] + ["pd_rnn"] * 4, [CASE2] * B)
    pd_max = rows[0]["max_abs_error"]
    assert 0 < pd_max < 0.3 and rows[1]["mse"] > rows[0]["mse"] and rows[1]["max_abs_error"] < 0.3
    assert rows[4]["max_abs_error"] > 0.3 and not rows[4]["diverged"] and rows[2]["diverged"]
    label_failures(rows, failure_tol=0.3)
    assert [r["failure"] for r in rows] == [None, "worse_than_pd", "diverged", None, "tracking"]
    assert [r["failed"] for r in rows] == [False, True, True, False, True]
    # Below PD's worst error, PD fails on tracking too; "diverged" still wins over "tracking".
    label_failures(rows, failure_tol=pd_max / 2)
    assert rows[0]["failure"] == "tracking" and rows[2]["failure"] == "diverged"
    # A PD twin only counts when it faces the same faults.
    other = [dict(r) for r in rows]
    other[0]["faults"] = [{"type": "friction"}]
    label_failures(other, failure_tol=0.3)
    assert other[1]["failure"] is None


def test_max_abs_error_is_the_largest_recorded_error():
    model, ctl = biped_and_pd()
    res = simulate(model, ctl, GaitTrajectory(), 150, 1, FaultSet.paper_case(1, 1), record=("e",))
    e_last = GaitTrajectory().table(150, DT)[151] - res.final_state.theta
    e = torch.cat((res.signals["e"][1:, 0], e_last))  # e(1)..e(150), the samples the metrics take
    assert res.metrics[0]["max_abs_error"] == e.abs().max().item()


# ------------------------------------------------------------------------- group statistics
def test_group_statistics_match_numpy_quantiles():
    rng = np.random.default_rng(0)
    mse = rng.lognormal(-12, 1.5, 32)
    first = rng.lognormal(-15, 1.0, 32)
    faults = [{"type": "friction", "coulomb": 0.5}]
    rows = []
    for i in range(32):
        div = i in (3, 17)
        rows.append({"label": f"pd_rnn seed={i}", "controller": "pd_rnn", "beta": 0.8, "law": "conic",
                     "rate_scale": 2.0, "faults": faults, "diverged": div, "failed": div or i == 5,
                     "failure": "diverged" if div else ("tracking" if i == 5 else None),
                     "mse": None if div else float(mse[i]), "mse_first20": None if div else float(first[i]),
                     "segments": [{"t0": 0.0, "mse": None if div else float(mse[i])}]})
    rows.append({"label": "pd", "controller": "pd", "beta": None, "law": None, "rate_scale": None, "faults": faults,
                 "diverged": False, "failed": False, "failure": None, "mse": 1e-3, "mse_first20": 1e-6,
                 "segments": [{"t0": 0.0, "mse": 1e-3}]})
    rows.append(dict(rows[-1], faults=[{"type": "friction", "coulomb": 0.7}], mse=2e-3))  # another fault setting
    g = group_summary(rows)
    assert [(x["controller"], x["n"]) for x in g] == [("pd_rnn", 32), ("pd", 1), ("pd", 1)]
    ok = np.array([m for i, m in enumerate(mse) if i not in (3, 17)])
    okf = np.array([m for i, m in enumerate(first) if i not in (3, 17)])
    r = g[0]
    assert r["mse_median"] == pytest.approx(np.quantile(ok, 0.5), rel=1e-12)
    assert r["mse_p10"] == pytest.approx(np.quantile(ok, 0.1), rel=1e-12)
    assert r["mse_p90"] == pytest.approx(np.quantile(ok, 0.9), rel=1e-12)
    assert r["mse_worst"] == ok.max() and r["mse_first20_median"] == pytest.approx(np.median(okf), rel=1e-12)
    assert r["cvar90_mse"] == pytest.approx(np.sort(ok)[-3:].mean(), rel=1e-12)  # ceil(0.1 * 30) = 3 worst
    assert (r["n_diverged"], r["n_failed"], r["failure_rate"]) == (2, 3, 3 / 32)
    assert r["failures"] == {"diverged": 2, "tracking": 1, "worse_than_pd": 0}
    assert r["label"] == "pd_rnn" and r["beta"] == 0.8 and r["law"] == "conic" and r["rate_scale"] == 2.0
    assert g[1]["beta"] is None and g[1]["law"] is None and g[1]["rate_scale"] is None
    assert g[2]["mse_median"] == 2e-3


# ---------------------------------------------------------------- both readings of Eq. 23
def _hand_state(m, h, Q):
    """Write P = delta h + Q and h into the network by hand (as the guard test does)."""
    m.h_last.copy_(h)
    P = Q.clone()
    for n in range(Q.shape[1]):
        P[:, n, n, :] += h
    m.dy_dV.copy_(P)
    m.refresh_rate_terms()


def _literal_printed_rate(m):
    """Eq. 23 exactly as the code computed it before rate_scale existed (constant 2)."""
    h = m.h_last
    hh = torch.bmm(h.unsqueeze(1), h.unsqueeze(-1)).view(-1)
    qq, s, SS = m.q_terms[:, 0], m.q_terms[:, 1], m.q_terms[:, 2]
    den = hh + qq
    exact = qq == 0
    small = (s.abs() <= m.guard_tol * qq.sqrt() * hh.sqrt()) & ~exact
    use = ~(exact | small)
    corr = torch.where(use, SS / torch.where(use, s, torch.ones_like(s)), torch.zeros_like(s))
    rate = 2 * (1 + corr) / den
    bad = small | ~torch.isfinite(rate) | (rate <= 0)
    return torch.where(bad, 2 / den, rate)


def test_rate_scale_2_is_the_printed_law_bit_for_bit():
    B, T = 5, 30
    g = torch.Generator().manual_seed(3)
    us, rs = torch.randn(T, B, 2, generator=g), 0.1 * torch.randn(T, B, 3, generator=g)
    a = RNNCompensator(2, 3, 7, batch=B, init="paper", generator=gens(range(B)))
    b = RNNCompensator(2, 3, 7, batch=B, init="paper", generator=gens(range(B)), rate_scale=2.0)
    for u, r in zip(us, rs):
        a(u), b(u)
        assert torch.equal(a.conic_rate(), _literal_printed_rate(a))
        assert torch.equal(a.adapt(r), b.adapt(r))
    assert torch.equal(a.V, b.V)


def test_rate_scale_c_with_beta_equals_printed_with_beta_c_over_2_in_the_loop():
    model, ctl = biped_and_pd()
    B, steps = 3, 50
    beta = torch.tensor([0.4, 0.8, 1.0])
    fs = [Friction(), NonlinearFault(onset=0.05, magnitude=30.0)]
    for c in (1.0, 0.5):
        a = simulate(model, ctl, GaitTrajectory(), steps, B, FaultSet(fs, B),
                     RNNCompensator(6, 6, 50, batch=B, beta=beta, rate_scale=c, generator=gens(range(B))),
                     record=("theta",))
        b = simulate(model, ctl, GaitTrajectory(), steps, B, FaultSet(fs, B),
                     RNNCompensator(6, 6, 50, batch=B, beta=beta * c / 2, generator=gens(range(B))),
                     record=("theta",))
        assert (a.signals["theta"] - b.signals["theta"]).abs().max() < 1e-10, c
        assert (a.signals["theta"][-1] != a.signals["theta"][0]).any()


def test_bracket_max_caps_the_bracket_and_nlms_takes_the_scale():
    B, Y, H = 2, 3, 5
    h = torch.rand(B, H, generator=torch.Generator().manual_seed(0)) + 0.1
    Q = torch.zeros(B, Y, Y, H)
    Q[:, 0, 0] = 0.2 * h  # s > 0 and a bracket well above 1
    Q[:, 1, 0] = 0.3
    den = h.square().sum(-1) + Q.square().sum((1, 2, 3))
    s = torch.einsum("bnnj,bj->b", Q, h)
    bracket = 1 + Q.sum(2).square().sum((1, 2)) / s
    assert (bracket > 1.3).all()
    for kw, want in ((dict(), 2 * bracket / den), (dict(bracket_max=1.3), 2 * 1.3 / den),
                     (dict(bracket_max=1.3, rate_scale=1.0), 1.3 / den), (dict(law="nlms", rate_scale=0.5), 0.5 / den)):
        m = RNNCompensator(2, Y, H, batch=B, **kw)
        _hand_state(m, h, Q)
        assert torch.allclose(m.adapt(torch.ones(B, Y)), want, rtol=1e-14, atol=0), kw
    m = RNNCompensator(2, Y, H, batch=B)
    _hand_state(m, h, Q)
    assert torch.allclose(m.bracket(), bracket, rtol=1e-14)


@pytest.mark.parametrize("kw, match", [(dict(rate_scale=0.0), "rate_scale"), (dict(rate_scale=2.5), "rate_scale"),
                                       (dict(bracket_max=0.9), "bracket_max"), (dict(bracket_max=math.inf),
                                                                                "bracket_max")])
def test_bad_rate_scale_and_bracket_max(kw, match):
    with pytest.raises(ValueError, match=match):
        RNNCompensator(2, 3, **kw)


# ------------------------------------------------------------- Theorem 2, counted over teachers
TEACHERS, BETAS, N = (1, 2, 3, 4, 5, 6), (0.2, 0.5, 0.8), 2000


def _teachers_and_students(**student_kw):
    """One batch: teacher t x beta b, students sharing the teacher's W, starting from V = 0."""
    pairs = [(t, b) for t in TEACHERS for b in BETAS]
    B = len(pairs)
    teacher = RNNCompensator(2, 3, 7, batch=B, init="paper", generator=gens([t for t, _ in pairs]))
    teacher.V = 0.5 * teacher.V
    student = RNNCompensator(2, 3, 7, batch=B, beta=torch.tensor([b for _, b in pairs]), generator=gens([0] * B),
                             **student_kw)
    student.W = teacher.W.clone()
    return pairs, teacher, student


def _inputs(k, B):
    t = 0.05 * k
    return torch.tensor([[math.sin(t) + 0.5 * math.sin(2.3 * t), math.cos(0.7 * t)]]).expand(B, 2)


def count_divergences(**student_kw) -> int:
    """How many of the 18 (teacher, beta) pairs diverge (sum of r^2 past 1e6, or non-finite)."""
    pairs, teacher, student = _teachers_and_students(**student_kw)
    B = len(pairs)
    total = torch.zeros(B)
    alive = torch.ones(B, dtype=torch.bool)
    for k in range(N):
        u = _inputs(k, B)
        r = teacher(u) - student(u)
        student.adapt(r, active=alive)
        total = total + torch.where(alive, r.square().sum(-1), torch.zeros(B))
        alive = alive & torch.isfinite(total) & (total < 1e6)
    return int((~alive).sum())


@pytest.mark.slow
def test_theorem2_outcomes_counted_over_teachers_and_betas():
    """18 teacher-student pairs (6 teachers x beta in {0.2, 0.5, 0.8}), 2000 steps each. At the
    time of writing: literal Eq. 23 without a guard 9/18 diverge, with the guard 4/18, with
    the bracket capped at 1 0/18, plain NLMS 0/18. Margins: NLMS and the capped bracket stay
    at 0 (Theorem 2's claim holds for them); the guarded law diverges at least twice (the
    bracket is unbounded, so the claim fails for it); dropping the guard never helps."""
    counts = {name: count_divergences(**kw) for name, kw in (
        ("unguarded", dict(guard=False)), ("guarded", dict()), ("bracket_max=1", dict(bracket_max=1.0)),
        ("nlms", dict(law="nlms")))}
    print("Theorem 2 divergences out of 18:", counts)
    assert counts["nlms"] == 0 and counts["bracket_max=1"] == 0, counts
    assert counts["guarded"] >= 2, counts
    assert counts["unguarded"] >= counts["guarded"], counts


def test_eq28_to_eq29_is_an_identity_only_without_recurrence():
    """Eq. 28 summed over i has the cross term 2 beta alpha <V~, sum_n r_n P[n]> ; Eq. 29 writes it
    as 2 beta alpha r^T e_v times the bracket. Their ratio to 2 beta alpha r^T e_v is exactly 1
    when J = 0 (truncate=True) and then equals the bracket; with the recurrence the exact ratio
    depends on the weight error V~ while the bracket does not, and they differ."""
    def ratios(**kw):
        pairs, teacher, student = _teachers_and_students(**kw)
        B = len(pairs)
        learn = torch.tensor([b <= 0.5 for _, b in pairs])  # these pairs do not diverge (test above)
        v_star = teacher.V.clone()
        exact, brk = [], []
        for k in range(300):
            u = _inputs(k, B)
            r = teacher(u) - student(u)
            Vt = student.V - v_star  # V~(k)
            e_v = torch.einsum("byh,bh->by", Vt, student.h_last)
            cross = (Vt * -student.grad_V(r)).sum((1, 2))  # <V~, sum_n r_n P[n, :, :]>
            base = (r * e_v).sum(-1)
            exact.append(cross / base)
            brk.append(student.bracket())
            student.adapt(r, active=learn)
        return torch.stack(exact[50:])[:, learn], torch.stack(brk[50:])[:, learn]

    ex, br = ratios(truncate=True)
    assert (ex - 1).abs().max() < 1e-10 and (br == 1).all()
    ex, br = ratios()
    gap = (ex - br).abs()
    print(f"exact ratio {ex.min():.3f}..{ex.max():.3f}, bracket {br.min():.3f}..{br.max():.3f}, "
          f"median gap {gap.median():.3f}")
    assert gap.median() > 1e-2, gap.median()  # not an identity: far above rounding (~1e-12)
