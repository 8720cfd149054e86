"""Tracking metrics, accumulated online so that large batches need not record signals.

Shape legend: B batch (rollouts), F fault onsets, n joints.

* MSE of the true tracking error e = theta_d - theta (rad^2), per joint and over the joints,
  over the whole run, over segments split at each rollout's fault onsets, and over the first
  20 steps (the paper's Fig. 11 figure of merit).
* Recovery time after each onset (s): from the onset to the last sample in that segment at
  which ``max_j |e_j|`` exceeds ``recovery_tol`` (rad), plus one period; 0 if it never does;
  None if it still does at the end of the segment (not recovered).
* The largest error over the run, max_k max_j |e_j(k)| (rad).
* Failure labels (:func:`label_failures`): "diverged" (non-finite or past the bounds),
  "tracking" (the largest error passed ``failure_tol``), "worse_than_pd" (a PD+RNN rollout
  whose whole-run MSE exceeds that of the PD rollout facing the same faults).
* Per group of rollouts that differ only by seed (:func:`group_summary`): median, p10, p90
  and worst of the MSE, failure counts, CVaR; over a batch (:func:`batch_summary`).

A rollout that diverged gets ``None`` for its error metrics: they would describe only the part
of the run before it blew up, and must not pass for a good result.
"""
from __future__ import annotations

import bisect
import json
import math
import re

import torch
from torch import Tensor


class TrackingMetrics:
    """Online accumulator of the metrics above.

    Args:
        onsets: (B, F) fault onset times in s (inf where a rollout has fewer onsets), sorted.
        dt: the sampling period Ts, s.
        horizon: run length, s.
        steps: number of samples that will be added (for the recovery-time buffer).
        recovery_tol: rad, threshold of max_j |e_j| for the recovery time.
        first_n: the number of initial samples of the early MSE (paper: 20).
        n: joints of the robot (the width of each error sample).

    Per sample it does two tensor operations: squared errors go into an accumulator that is
    folded into the per-segment sums only when some rollout crosses an onset (the segment of
    every rollout is constant in between), and max_j |e_j| goes into a (steps, B) buffer from
    which the recovery times are found at the end.
    """

    def __init__(self, onsets: Tensor, dt: float, horizon: float, steps: int,
                 recovery_tol: float = 0.01, first_n: int = 20, n: int = 6):
        B, F = onsets.shape
        fk = {"dtype": onsets.dtype, "device": onsets.device}
        self.onsets, self.dt, self.horizon, self.tol, self.first_n = onsets, dt, horizon, recovery_tol, first_n
        self.sum_first = torch.zeros(B, n, **fk)
        self.n_first = 0
        self.sum_seg = torch.zeros(B, F + 1, n, **fk)
        self.n_seg = torch.zeros(B, F + 1, **fk)
        self._acc = torch.zeros(B, n, **fk)  # squared errors since the last segment change
        self._n_acc = 0
        self._hot = None  # (B, F+1) one-hot of each rollout's current segment
        self._changes = sorted({float(o) for o in onsets.flatten().tolist() if math.isfinite(o)})
        self._next = 0
        self._seg_ids = torch.arange(F + 1, device=onsets.device)
        self.emax = torch.zeros(steps, B, **fk)  # max_j |e_j| per sample
        self.times: list[float] = []
        self.n = 0

    def _flush(self) -> None:
        if self._hot is not None and self._n_acc:
            self.sum_seg += self._hot[:, :, None] * self._acc[:, None, :]
            self.n_seg += self._n_acc * self._hot
        self._acc.zero_()
        self._n_acc = 0

    def _at_change(self, t: float) -> bool:
        """Whether a sample at t (s) reaches the next segment change not yet passed."""
        return self._next < len(self._changes) and t + 1e-12 >= self._changes[self._next]

    def update(self, t: float, e: Tensor) -> None:
        """Add the sample e (B, n) of the true tracking error taken at time t (s)."""
        if self._hot is None or self._at_change(t):
            self._flush()
            while self._at_change(t):
                self._next += 1
            seg = (self.onsets <= t + 1e-12).sum(-1)  # (B,) segment index of this sample
            self._hot = (seg[:, None] == self._seg_ids).to(e.dtype)
        self._acc.addcmul_(e, e)
        self._n_acc += 1
        if self.n_first < self.first_n:
            self.sum_first.addcmul_(e, e)
            self.n_first += 1
        torch.linalg.vector_norm(e, ord=math.inf, dim=-1, out=self.emax[self.n])
        self.times.append(t)
        self.n += 1

    def update_block(self, times: list[float], E: Tensor) -> None:
        """Add the K samples E (K, B, n) taken at the times (s) in ``times``, in one reduction
        per stretch between segment changes: the same sums as K calls of :meth:`update`, added
        in another order (to rounding; a compiled scan's block, rnnctl.sim.scan)."""
        K = E.shape[0]
        if K != len(times):
            raise ValueError(f"update_block: {K} samples and {len(times)} times")
        a = 0
        while a < K:
            self.update(times[a], E[a])  # the first of a stretch does the segment bookkeeping
            a += 1
            # the stretch runs to the next change time, or to the end of the block (times increase:
            # the first sample at or past the change, found by bisection)
            if self._next < len(self._changes):
                change = self._changes[self._next]
                b = bisect.bisect_left(times, True, a, K, key=lambda t: t + 1e-12 >= change)
            else:
                b = K
            if b > a:
                sq = E[a:b] * E[a:b]
                self._acc += sq.sum(0)
                self._n_acc += b - a
                take = min(self.first_n - self.n_first, b - a)
                if take > 0:
                    self.sum_first += sq[:take].sum(0)
                    self.n_first += take
                torch.amax(E[a:b].abs(), dim=-1, out=self.emax[self.n:self.n + b - a])
                self.times.extend(times[a:b])
                self.n += b - a
            a = b

    def carry(self, k: int) -> tuple[Tensor, Tensor, Tensor]:
        """The sums a compiled block adds to in its carry (rnnctl.sim.scan): (sum_first (B, n),
        sum_seg (B, F+1, n), n_seg (B, F+1)), after folding in what :meth:`update` held back.
        k: the block's first step, which must be this accumulator's sample count (sample k is
        the error at step k + 1, as the driver adds them); ValueError otherwise."""
        if k != self.n:
            raise ValueError(f"TrackingMetrics.carry: a block from step {k}, but {self.n} samples taken")
        self._flush()
        self._hot = None  # (the next update finds the segments again)
        return self.sum_first, self.sum_seg, self.n_seg

    def take_block(self, sums: tuple[Tensor, Tensor, Tensor], emax: Tensor, times: list[float]) -> None:
        """Take over a compiled block's sums (:func:`accumulate`, from :meth:`carry`'s) and its
        per-sample max_j |e_j| (K, B) at the K ``times`` (s)."""
        K = emax.shape[0]
        if K != len(times) or self.n + K > self.emax.shape[0]:
            raise ValueError(f"take_block: {K} samples, {len(times)} times, {self.emax.shape[0] - self.n} left")
        # copies: a replayed block's carries are its buffers, which a later call writes again
        self.sum_first, self.sum_seg, self.n_seg = (t.clone() for t in sums)
        self.n_first = min(self.first_n, self.n_first + K)
        self.emax[self.n:self.n + K] = emax
        self.times.extend(times)
        self.n += K
        while self._at_change(times[-1]):
            self._next += 1

    _STATE = ("sum_first", "n_first", "sum_seg", "n_seg", "_acc", "_n_acc", "_hot", "_next", "emax", "times", "n")

    def state_dict(self) -> dict:
        """Everything accumulated so far (tensors, ints and a list of floats); of the per-sample
        buffer only the samples taken so far."""
        out = {}
        for k in self._STATE:
            v = getattr(self, k)
            out[k] = (v[: self.n].clone() if k == "emax" else v.clone()) if isinstance(v, Tensor) else \
                list(v) if isinstance(v, list) else v
        return out

    def load_state_dict(self, state: dict) -> None:
        """Take over a state_dict. A longer run's accumulator may have more segments (a fault that
        starts after the end of the run the state comes from): those have had no sample yet and
        start at zero, as they would have in the longer run."""
        missing = [k for k in self._STATE if k not in state]
        if missing:
            raise ValueError(f"metrics state lacks {missing}")
        n = state["n"]
        for k in self._STATE:
            cur, new = getattr(self, k), state[k]
            if k in ("sum_seg", "n_seg", "_hot") and isinstance(new, Tensor) and isinstance(cur, Tensor) \
                    and new.ndim == cur.ndim and new.shape[0] == cur.shape[0] and new.shape[1] < cur.shape[1] \
                    and new.shape[2:] == cur.shape[2:]:
                pad = torch.zeros((new.shape[0], cur.shape[1] - new.shape[1], *new.shape[2:]), dtype=new.dtype,
                                  device=new.device)
                new = torch.cat((new, pad), 1)  # the later segments, empty so far
            want = (n, *cur.shape[1:]) if k == "emax" else getattr(cur, "shape", None)
            if isinstance(cur, Tensor) and (not isinstance(new, Tensor) or new.shape != want):
                if not (k == "_hot" and new is None):
                    raise ValueError(f"metrics state {k!r} has the wrong shape for this run")
            if k == "emax":
                if n > cur.shape[0]:
                    raise ValueError("metrics state holds more samples than this run has steps")
                cur[:n] = new.to(cur.device)
            else:
                setattr(self, k, new.clone() if isinstance(new, Tensor) else (list(new) if isinstance(new, list) else new))
        segs = self.sum_seg.shape[1]
        if self._hot is not None and self._hot.shape[1] < segs:  # (still None at init: pad what was loaded)
            self._hot = torch.cat((self._hot, self._hot.new_zeros(self._hot.shape[0], segs - self._hot.shape[1])), 1)

    def _recovery(self) -> tuple[Tensor, Tensor]:
        """Per (rollout, onset): the last time max|e| exceeded tol in the onset's segment, and
        the segment's last sample time (both -inf where there is none), each (B, F)."""
        t = torch.tensor(self.times, dtype=self.emax.dtype, device=self.emax.device)[:, None, None]  # (T, 1, 1)
        emax = self.emax[: self.n, :, None]  # (T, B, 1)
        lo = self.onsets[None]  # (1, B, F)
        hi = torch.cat((self.onsets[:, 1:], torch.full_like(self.onsets[:, :1], math.inf)), 1)[None]
        in_seg = (t + 1e-12 >= lo) & (t + 1e-12 < hi)  # the segment after onset f
        ninf = torch.tensor(-math.inf, dtype=t.dtype, device=t.device)
        last = torch.where(in_seg & (emax > self.tol), t, ninf).amax(0)
        end = torch.where(in_seg, t, ninf).amax(0)
        return last, end

    def results(self, diverged: Tensor) -> list[dict]:
        """Per-rollout metrics (JSON-friendly); error metrics are None for diverged rollouts."""
        self._flush()
        B, F = self.onsets.shape
        n_all = self.n_seg.sum(1, keepdim=True).clamp(min=1)
        mse_j = (self.sum_seg.sum(1) / n_all).cpu()
        first_j = (self.sum_first / max(self.n_first, 1)).cpu()
        seg_j = (self.sum_seg / self.n_seg.clamp(min=1)[..., None]).cpu()
        n_seg, onsets = self.n_seg.cpu(), self.onsets.cpu()
        if F:
            last, seg_end = (x.cpu() for x in self._recovery())
        worst = self.emax[: self.n].amax(0).cpu() if self.n else torch.zeros(B)
        out = []
        for b in range(B):
            bad = bool(diverged[b])
            bounds = [0.0] + [float(o) for o in onsets[b] if math.isfinite(o)] + [self.horizon]
            segs = []
            for s in range(len(bounds) - 1):
                ok = not bad and n_seg[b, s] > 0
                segs.append({
                    "t0": bounds[s], "t1": bounds[s + 1],
                    "mse": float(seg_j[b, s].mean()) if ok else None,
                    "mse_per_joint": seg_j[b, s].tolist() if ok else None,
                })
            rec = []
            for f in range(F):
                if not math.isfinite(onsets[b, f]):
                    continue  # this rollout has fewer onsets
                if bad:
                    rec.append(None)
                elif last[b, f] == -math.inf:
                    rec.append(0.0)
                elif last[b, f] >= seg_end[b, f]:
                    rec.append(None)  # still out of tolerance at the end of the segment
                else:
                    rec.append(float(last[b, f] + self.dt - onsets[b, f]))
            out.append({
                "mse": None if bad else float(mse_j[b].mean()),
                "mse_per_joint": None if bad else mse_j[b].tolist(),
                "mse_first20": None if bad else float(first_j[b].mean()),
                "max_abs_error": None if bad else float(worst[b]),
                "segments": segs,
                "recovery_time": rec,
            })
        return out


def accumulate(sums: tuple[Tensor, Tensor, Tensor], k: Tensor, t: Tensor, e: Tensor, onsets: Tensor,
               first_n: int) -> tuple[Tensor, Tensor, Tensor]:
    """TrackingMetrics' sums after the sample e (B, n), the error at step k + 1, taken at t
    (s): a function of tensors alone, so that a compiled scan adds it in its carry
    (rnnctl.sim.scan). sums: (sum_first, sum_seg, n_seg), as TrackingMetrics.carry gives them;
    k: a 0-d int64 tensor; t: a 0-d float64 tensor; onsets: (B, F) as TrackingMetrics'. The
    segment of each sample is the one :meth:`TrackingMetrics.update` puts it in: an onset is
    reached where t + 1e-12 >= onset in float64, as update finds the change times (in float32 a
    sample at t = 0.3 s would otherwise reach an onset of float32(0.3), 1.2e-8 s later); each
    sum takes the squares as update does, one sample after the other (update folds a stretch's
    sum into the segment's at its end instead)."""
    sum_first, sum_seg, n_seg = sums
    seg = (onsets.to(torch.float64) <= t + 1e-12).sum(-1)  # (B,) segment index
    hot = (seg[:, None] == torch.arange(sum_seg.shape[1], device=e.device)).to(e.dtype)
    sq = e * e
    return (torch.where(k < first_n, sum_first + sq, sum_first), sum_seg + hot[:, :, None] * sq[:, None, :],
            n_seg + hot)


def cvar(values: Tensor, level: float = 0.9) -> float:
    """Conditional value at risk: the mean of the worst (1 - level) fraction of values (at least one)."""
    v = values.flatten()
    v = v[torch.isfinite(v)]
    if v.numel() == 0:
        return math.nan
    k = max(1, math.ceil((1 - level) * v.numel()))
    return float(torch.topk(v, k).values.mean())


FAILURES = ("diverged", "tracking", "worse_than_pd")
GROUP_KEYS = ("controller", "beta", "law", "rate_scale")


def fault_key(faults: list[dict]) -> str:
    """A fault setting as a canonical string: rollouts with equal keys face the same faults."""
    return json.dumps(faults, sort_keys=True)


def group_key(row) -> tuple:
    """(controller, beta, law, rate_scale, fault setting) of a metrics row, a group entry or
    anything with those fields: equal keys differ only by seed."""
    get = row.get if isinstance(row, dict) else lambda k: getattr(row, k)
    return tuple(get(k) for k in GROUP_KEYS) + (fault_key(get("faults")),)


def label_failures(rows: list[dict], failure_tol: float) -> None:
    """Add ``failed`` (bool) and ``failure`` (None or one of FAILURES) to each row, in place.

    rows: dicts with controller, faults, diverged, mse and max_abs_error (one per rollout).
    The first label that applies wins: diverged, then tracking (max |e| > failure_tol rad),
    then worse_than_pd (MSE above that of a PD rollout with the same faults in ``rows``; with
    several such PD rollouts, as under measurement noise, above their median).
    """
    pd_mse: dict[str, list[float]] = {}
    for r in rows:
        if r["controller"] == "pd" and r["mse"] is not None:
            pd_mse.setdefault(fault_key(r["faults"]), []).append(r["mse"])
    for r in rows:
        twin = pd_mse.get(fault_key(r["faults"]))
        if r["diverged"]:
            label = "diverged"
        elif r["max_abs_error"] is not None and r["max_abs_error"] > failure_tol:
            label = "tracking"
        elif r["controller"] != "pd" and twin and r["mse"] > float(torch.tensor(twin).median()):
            label = "worse_than_pd"
        else:
            label = None
        r["failed"], r["failure"] = label is not None, label


def _quantiles(values: list[float], qs=(0.1, 0.5, 0.9)) -> list[float | None]:
    """Quantiles by linear interpolation between order statistics (numpy's default)."""
    if not values:
        return [None] * len(qs)
    v = torch.tensor(sorted(values), dtype=torch.float64)
    return [float(torch.quantile(v, q)) for q in qs]


def group_summary(rows: list[dict], level: float = 0.9, axes: tuple[str, ...] = ()) -> list[dict]:
    """One entry per group of rows with equal (controller, beta, law, rate_scale, faults) and
    equal values of the extra ``axes`` (row keys: the settings a sweep varies across jobs, see
    rnnctl.experiments.report), in order of first appearance.

    MSE statistics are over the group's rollouts that did not diverge (a diverged rollout has
    no MSE); n_diverged and n_failed count beside them, so read them together.
    """
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(group_key(r) + tuple(json.dumps(r.get(a), sort_keys=True) for a in axes), []).append(r)
    out = []
    for key, rs in groups.items():
        key = key[: len(GROUP_KEYS) + 1]
        mses = [r["mse"] for r in rs if r["mse"] is not None]
        p10, med, p90 = _quantiles(mses)
        f10, f50, f90 = _quantiles([r["mse_first20"] for r in rs if r["mse_first20"] is not None])
        nseg = max(len(r["segments"]) for r in rs)
        seg = [_quantiles([r["segments"][i]["mse"] for r in rs if i < len(r["segments"]) and
                           r["segments"][i]["mse"] is not None]) for i in range(nseg)]
        n, n_failed = len(rs), sum(1 for r in rs if r.get("failed", r["diverged"]))
        out.append({
            **dict(zip(GROUP_KEYS, key[:-1])), **{a: rs[0].get(a) for a in axes}, "faults": rs[0]["faults"],
            "label": re.sub(r" seed=-?\d+", "", rs[0]["label"]),
            "n": n, "mse_median": med, "mse_p10": p10, "mse_p90": p90, "mse_worst": max(mses) if mses else None,
            "mse_first20_median": f50, "mse_first20_p10": f10, "mse_first20_p90": f90,
            "segments": [{"t0": rs[0]["segments"][i]["t0"] if i < len(rs[0]["segments"]) else None,
                          "mse_median": q[1], "mse_p10": q[0], "mse_p90": q[2]} for i, q in enumerate(seg)],
            "n_diverged": sum(1 for r in rs if r["diverged"]), "n_failed": n_failed,
            "failures": {f: sum(1 for r in rs if r.get("failure") == f) for f in FAILURES},
            "failure_rate": n_failed / n,
            f"cvar{int(level * 100)}_mse": cvar(torch.tensor(mses, dtype=torch.float64), level) if mses else None,
        })
    return out


def batch_summary(rollouts: list[dict], level: float = 0.9) -> dict:
    """Failure rate (any failure label; divergence where rows carry no labels) and CVaR of the
    MSE over the rollouts that did not diverge, across the whole batch (all controllers mixed:
    see group_summary for statistics per setting)."""
    n = len(rollouts)
    failed = sum(1 for r in rollouts if r.get("failed", r["diverged"]))
    mses = torch.tensor([r["mse"] for r in rollouts if r["mse"] is not None], dtype=torch.float64)
    return {
        "n_rollouts": n,
        "n_diverged": sum(1 for r in rollouts if r["diverged"]),
        "failure_rate": failed / n if n else 0.0,
        f"cvar{int(level * 100)}_mse": cvar(mses, level) if len(mses) else None,
        "mean_mse": float(mses.mean()) if len(mses) else None,
    }
