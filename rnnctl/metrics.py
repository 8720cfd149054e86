"""Tracking metrics, accumulated online so that large batches need not record signals.

Shape legend: B batch (rollouts), F fault onsets, n = 6 joints.

* MSE of the true tracking error e = theta_d - theta (rad^2), per joint and over the joints,
  over the whole run, over segments split at each rollout's fault onsets, and over the first
  20 steps (the paper's Fig. 11 figure of merit).
* Recovery time after each onset (s): from the onset to the last sample in that segment at
  which ``max_j |e_j|`` exceeds ``recovery_tol`` (rad), plus one period; 0 if it never does;
  None if it still does at the end of the segment (not recovered).
* Over a batch: the failure (divergence) rate and the CVaR of the per-rollout MSE.

A rollout that diverged gets ``None`` for its error metrics: they would describe only the part
of the run before it blew up, and must not pass for a good result.
"""
from __future__ import annotations

import math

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

    Per sample it does two tensor operations: squared errors go into an accumulator that is
    folded into the per-segment sums only when some rollout crosses an onset (the segment of
    every rollout is constant in between), and max_j |e_j| goes into a (steps, B) buffer from
    which the recovery times are found at the end.
    """

    def __init__(self, onsets: Tensor, dt: float, horizon: float, steps: int,
                 recovery_tol: float = 0.01, first_n: int = 20):
        B, F = onsets.shape
        fk = {"dtype": onsets.dtype, "device": onsets.device}
        self.onsets, self.dt, self.horizon, self.tol, self.first_n = onsets, dt, horizon, recovery_tol, first_n
        self.sum_first = torch.zeros(B, 6, **fk)
        self.n_first = 0
        self.sum_seg = torch.zeros(B, F + 1, 6, **fk)
        self.n_seg = torch.zeros(B, F + 1, **fk)
        self._acc = torch.zeros(B, 6, **fk)  # squared errors since the last segment change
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

    def update(self, t: float, e: Tensor) -> None:
        """Add the sample e (B, 6) of the true tracking error taken at time t (s)."""
        if self._hot is None or (self._next < len(self._changes) and t + 1e-12 >= self._changes[self._next]):
            self._flush()
            while self._next < len(self._changes) and t + 1e-12 >= self._changes[self._next]:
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

    _STATE = ("sum_first", "n_first", "sum_seg", "n_seg", "_acc", "_n_acc", "_hot", "_next", "emax", "times", "n")

    def state_dict(self) -> dict:
        """Everything accumulated so far (tensors, ints and a list of floats)."""
        return {k: (getattr(self, k).clone() if isinstance(getattr(self, k), Tensor) else
                    list(getattr(self, k)) if isinstance(getattr(self, k), list) else getattr(self, k))
                for k in self._STATE}

    def load_state_dict(self, state: dict) -> None:
        missing = [k for k in self._STATE if k not in state]
        if missing:
            raise ValueError(f"metrics state lacks {missing}")
        for k in self._STATE:
            cur, new = getattr(self, k), state[k]
            if isinstance(cur, Tensor) and (not isinstance(new, Tensor) or new.shape != cur.shape):
                raise ValueError(f"metrics state {k!r} has the wrong shape for this run")
            setattr(self, k, new.clone() if isinstance(new, Tensor) else (list(new) if isinstance(new, list) else new))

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
                "segments": segs,
                "recovery_time": rec,
            })
        return out


def cvar(values: Tensor, level: float = 0.9) -> float:
    """Conditional value at risk: the mean of the worst (1 - level) fraction of values (at least one)."""
    v = values.flatten()
    v = v[torch.isfinite(v)]
    if v.numel() == 0:
        return math.nan
    k = max(1, math.ceil((1 - level) * v.numel()))
    return float(torch.topk(v, k).values.mean())


def batch_summary(rollouts: list[dict], level: float = 0.9) -> dict:
    """Failure rate and CVaR of the MSE over the rollouts that did not diverge."""
    n = len(rollouts)
    failed = sum(1 for r in rollouts if r["diverged"])
    mses = torch.tensor([r["mse"] for r in rollouts if r["mse"] is not None], dtype=torch.float64)
    return {
        "n_rollouts": n,
        "failure_rate": failed / n if n else 0.0,
        f"cvar{int(level * 100)}_mse": cvar(mses, level) if len(mses) else None,
        "mean_mse": float(mses.mean()) if len(mses) else None,
    }
