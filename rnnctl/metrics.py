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
        recovery_tol: rad, threshold of max_j |e_j| for the recovery time.
        first_n: the number of initial samples of the early MSE (paper: 20).
    """

    def __init__(self, onsets: Tensor, dt: float, horizon: float, recovery_tol: float = 0.01, first_n: int = 20):
        B, F = onsets.shape
        fk = {"dtype": onsets.dtype, "device": onsets.device}
        self.onsets, self.dt, self.horizon, self.tol, self.first_n = onsets, dt, horizon, recovery_tol, first_n
        self.sum_all = torch.zeros(B, 6, **fk)
        self.n_all = 0
        self.sum_first = torch.zeros(B, 6, **fk)
        self.n_first = 0
        self.sum_seg = torch.zeros(B, F + 1, 6, **fk)
        self.n_seg = torch.zeros(B, F + 1, **fk)
        self.last_exceed = torch.full((B, F), -math.inf, **fk)
        self.seg_last_t = torch.full((B, F), -math.inf, **fk)
        self._seg_ids = torch.arange(F + 1, device=onsets.device)

    def update(self, t: float, e: Tensor) -> None:
        """Add the sample e (B, 6) of the true tracking error taken at time t (s)."""
        sq = e * e
        self.sum_all += sq
        self.n_all += 1
        if self.n_first < self.first_n:
            self.sum_first += sq
            self.n_first += 1
        if self.onsets.shape[1] == 0:
            self.sum_seg[:, 0] += sq
            self.n_seg[:, 0] += 1
            return
        seg = (self.onsets <= t + 1e-12).sum(-1)  # (B,) segment index of this sample
        hot = (seg[:, None] == self._seg_ids).to(sq.dtype)  # (B, F+1) one-hot
        self.sum_seg += hot[:, :, None] * sq[:, None, :]
        self.n_seg += hot
        in_seg = hot[:, 1:].bool()  # (B, F): this sample lies in the segment after onset f
        exceed = (e.abs().amax(-1) > self.tol)[:, None] & in_seg
        self.last_exceed = torch.where(exceed, torch.full_like(self.last_exceed, t), self.last_exceed)
        self.seg_last_t = torch.where(in_seg, torch.full_like(self.seg_last_t, t), self.seg_last_t)

    def results(self, diverged: Tensor) -> list[dict]:
        """Per-rollout metrics (JSON-friendly); error metrics are None for diverged rollouts."""
        B, F = self.onsets.shape
        mse_j = (self.sum_all / max(self.n_all, 1)).cpu()
        first_j = (self.sum_first / max(self.n_first, 1)).cpu()
        seg_j = (self.sum_seg / self.n_seg.clamp(min=1)[..., None]).cpu()
        n_seg, onsets = self.n_seg.cpu(), self.onsets.cpu()
        last, seg_end = self.last_exceed.cpu(), self.seg_last_t.cpu()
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


def mse_per_joint(e: Tensor) -> Tensor:
    """Mean over time of e^2: e (T, B, 6) -> (B, 6), rad^2."""
    return (e * e).mean(0)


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
