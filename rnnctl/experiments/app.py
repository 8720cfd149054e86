"""The experiment runner behind ``train_sim.py``: config -> batch -> outputs.

:func:`run` is a plain function (tests call it directly): it builds the batch of the config
(rnnctl.experiments.batch: one rollout per sweep combination), simulates it, labels failures, summarizes
per group of seeds, and writes into the run directory ``metrics.json``, ``rollout.npz`` and the
figures (rnnctl.experiments.io, rnnctl.experiments.plots), then prints the table of groups.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from .batch import Batch, build
from ..sim.compiled import plan_run
from ..sim.scan import default_chunk, scan_chunk_size, scan_chunks
from .config import AppConfig, ConfigError, sampling_warning
from .io import (CHECKPOINT_FORMAT, atomic_torch_save, checkpoint_path, claim_run_dir, config_fingerprint,
                 provenance, read_checkpoint, resumed_config, save_signals, write_json, write_text)
from ..sim.metrics import batch_summary, group_summary, label_failures


def run(cfg: AppConfig, out_dir: str | Path, job: str | None = None, concurrent_jobs: int = 1,
        overrides: list[str] | None = None) -> dict:
    """Simulate the configured batch and write the outputs into out_dir; returns the summary.

    job: a line naming the job (a multirun's overrides), printed above its table.
    concurrent_jobs: jobs running side by side on this machine (for sim.threads=auto).
    overrides: the command line's explicit overrides; with ``resume``, the run then takes its
    config from the checkpoint and only these may change it (io.resumed_config).
    Raises ConfigError (a ValueError) for inputs that only show their problem once built
    (a trajectory file, a fault parameter), and for a directory another run is writing into
    (io.claim_run_dir); nothing is written then.
    """
    with claim_run_dir(Path(out_dir)) as out:
        return _run(cfg, out, job, concurrent_jobs, overrides)


def _run(cfg: AppConfig, out: Path, job: str | None, concurrent_jobs: int, overrides: list[str] | None) -> dict:
    if (out / "metrics.json").exists() and not cfg.overwrite:
        raise ConfigError(f"{out} already holds the results of a run; choose another hydra.run.dir or pass overwrite=true")
    start_state, resumed_from = None, None
    if cfg.resume:
        resumed_from = checkpoint_path(cfg.resume)
        ck = read_checkpoint(resumed_from, cfg.sim.device)
        cfg = resumed_config(cfg, ck.get("config") or {}, resumed_from, overrides)
        start_state = ck["state"]
        if not start_state.get("k", 0) < cfg.sim.steps:
            raise ConfigError(f"resume={resumed_from} is at step {start_state.get('k')}; sim.steps={cfg.sim.steps} "
                              "must be larger to continue (a longer run extends it)")
    batch = build(cfg)
    steps, dt = cfg.sim.steps, cfg.sim.dt
    # The mode and threads simulate will take (plan_run, with what simulate is passed; MuJoCo
    # steps outside torch: eager whatever auto would choose; true and scan are refused). Per
    # job (joblib reuses worker processes), from the batch size (the scan: its chunks) and the
    # jobs beside this one (rnnctl/sim/threads.py); simulate sets them for the run and
    # restores them afterwards.
    chunk = default_chunk(batch.model.dtype) if cfg.sim.scan_chunk is None else cfg.sim.scan_chunk
    mode, _, threads, _ = plan_run(cfg.sim.compile, cfg.sim.threads, batch.size, steps - (start_state or {}).get("k", 0),
                                   batch.model.device.type, batch.model, chunk, concurrent_jobs,
                                   mujoco=batch.plant is not None, unroll=cfg.sim.scan_unroll,
                                   replay=cfg.sim.replay_setting())
    chunks = scan_chunks(batch.size, chunk, threads) if mode == "scan" else None
    torch.manual_seed(cfg.seed)
    fingerprint = config_fingerprint(cfg)
    ckpt_dir = out / "checkpoints"

    def save_checkpoint(k: int, state: dict) -> None:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        atomic_torch_save({"format": CHECKPOINT_FORMAT, "config": fingerprint, "state": state},
                          ckpt_dir / f"step_{k}.pt")

    head = (f"rnnctl: job {job}\n" if job else "")
    plant = "" if batch.plant is None else (f", plant: MuJoCo {batch.plant.integrator}"
                                            + (" exact" if batch.plant.exact else "")
                                            + f" on {batch.plant.threads} thread(s)")
    print(head + f"rnnctl: {cfg.experiment.name} (faults: {cfg.faults.name}{plant}): {batch.size} rollout(s) x {steps} steps of "
          f"{dt * 1e3:g} ms ({cfg.sim.dtype}, {batch.model.device}, {threads} thread(s), "
          f"{ {'eager': 'eager step', 'step': 'compiled step', 'scan': 'compiled scan'}[mode]}"
          f"{f' in {chunks} chunks of {scan_chunk_size(batch.size, chunk, threads)}' if chunks and chunks > 1 else ''}); "
          f"writing to {out}"
          + (f"; resuming at step {start_state['k']}" if start_state else ""))
    coarse = sampling_warning(cfg)
    if coarse:
        print(f"rnnctl: warning: {coarse}", file=sys.stderr)
    if batch.late:
        print(f"rnnctl: warning: fault(s) {', '.join(batch.late)} start after the run ends at {steps * dt:g} s "
              "and do not act (lengthen sim.steps to see them)", file=sys.stderr)
    res = batch.simulate(on_checkpoint=save_checkpoint, start_state=start_state, concurrent_jobs=concurrent_jobs)
    if batch.plant is not None and batch.plant.warnings:
        said = ", ".join(f"{kind} ({count}x)" for kind, count in batch.plant.warnings.items())
        print(f"rnnctl: warning: MuJoCo warned: {said}; the rollouts concerned are labelled diverged", file=sys.stderr)

    rows = rollout_rows(batch, res.metrics)
    label_failures(rows, cfg.sim.failure_tol)
    groups = group_summary(rows)
    # metrics.json holds only what the simulation determines (same config and seed: same bytes);
    # timing and provenance go beside it.
    kp, kd = cfg.controller.gains(dt)
    summary = {"experiment": cfg.experiment.name, "faults": cfg.faults.name, "gains": {"kp": kp, "kd": kd},
               "failure_tol": cfg.sim.failure_tol, "batch": batch_summary(rows), "groups": groups}
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "config.yaml", OmegaConf.to_yaml(OmegaConf.structured(cfg)))
    write_json(out / "provenance.json", {**provenance(), "resumed_from": str(resumed_from) if resumed_from else None,
                                         "torch_threads": res.threads})
    write_json(out / "timing.json", {"wall_time_s": res.wall_time, "batch": batch.size, "steps": steps,
                                     "plant": cfg.plant.kind,
                                     "torch_threads": res.threads, "compiled": res.compiled,
                                     "compile_s": res.compile_s, "compile_steps": res.compile_steps,
                                     # the scan's blocks replayed (sim.scan_replay), from a kept tape, or why not
                                     "scan_replayed": res.scan_replayed, "scan_replay_loaded": res.scan_replay_loaded,
                                     "scan_replay_refused": res.scan_replay_refused,
                                     # the compiled scan (not replayed): loaded from disk, compiled, ...
                                     "scan_kept": res.scan_kept,
                                     "rollout_steps_per_s": batch.size * steps / res.wall_time if res.wall_time > 0 else None,
                                     # the same without the compile time and the steps run while compiling
                                     # (= the above when eager)
                                     "rollout_steps_per_s_after_compile":
                                         batch.size * (steps - res.compile_steps) / (res.wall_time - res.compile_s)
                                         if res.wall_time - res.compile_s > 0 else None})
    save_signals(out / "rollout.npz", res, batch.specs)
    if cfg.experiment.plots:
        from . import plots  # matplotlib only when figures are wanted

        plots.make_all(res, batch.specs, batch.model, out, groups=groups)
    # Last: a run that failed before this point holds no metrics.json, so rerunning it into the
    # same directory is not refused.
    write_json(out / "metrics.json", {"rollouts": rows, "summary": summary})
    print_table(groups, rows, head=f"rnnctl: job {job}" if job else None)
    # For sweepers: the median whole-run MSE of the PD+RNN rollouts, a diverged one counting as
    # inf (robust to a few bad seeds, inf once half of them diverge).
    pd_rnn = [math.inf if x["mse"] is None else x["mse"] for x in rows if x["controller"] == "pd_rnn"]
    summary["objective"] = float(np.median(pd_rnn)) if pd_rnn else math.inf
    return summary


def rollout_rows(batch: Batch, metrics: list[dict]) -> list[dict]:
    """One JSON row per rollout: its spec, the faults that acted, and its metrics."""
    rows = []
    for b, (spec, m) in enumerate(zip(batch.specs, metrics)):
        rows.append({"label": spec.label, "controller": spec.controller, "beta": spec.beta, "law": spec.law,
                     "rate_scale": spec.rate_scale,
                     "bracket_max": batch.cfg.rnn.bracket_max if spec.controller == "pd_rnn" else None,
                     "seed": spec.seed, "faults": spec.faults, "faults_acted": batch.faults_acted(b), **m})
    return rows


# ----------------------------------------------------------------------- printing
def _fmt(x, spec=".2e") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def _spread(med, p10, p90, n) -> str:
    """median [p10, p90], or the single value where the group has one rollout."""
    if med is None:
        return "-"
    return _fmt(med) if n == 1 else f"{_fmt(med)} [{_fmt(p10)}, {_fmt(p90)}]"


def print_table(groups: list[dict], rows: list[dict], head: str | None = None) -> None:
    """The summary at the end of a run: one line per group of seeds (median [p10, p90] of the
    MSE in rad^2 over the rollouts that did not diverge, and failures n/N), headed by ``head``
    (a multirun job's overrides) and written in one piece, so parallel jobs do not interleave."""
    nseg = max(len(g["segments"]) for g in groups)
    starts = {tuple(s["t0"] for s in g["segments"]) for g in groups}
    if len(starts) == 1:  # every group splits at the same onsets: the times head the columns
        seg_cols, start_col = [f"mse {t:g}s-" for t in next(iter(starts))], []
    else:  # onsets differ between groups (a swept onset): columns by index, times in each row
        seg_cols, start_col = [f"mse seg {s + 1}" for s in range(nseg)], ["segments from (s)"]
    cols = ["group", "n", "mse median [p10, p90]", *start_col, *seg_cols, "first20 median", "failed"]
    lines = []
    for g in groups:
        n = g["n"]
        segs = [_spread(s["mse_median"], s["mse_p10"], s["mse_p90"], n) for s in g["segments"]]
        segs += ["-"] * (nseg - len(segs))
        kinds = ", ".join(f"{v} {k}" for k, v in g["failures"].items() if v)
        when = [", ".join(f"{s['t0']:g}" for s in g["segments"])] if start_col else []
        lines.append([g["label"], str(n), _spread(g["mse_median"], g["mse_p10"], g["mse_p90"], n), *when, *segs,
                      _fmt(g["mse_first20_median"]), f"{g['n_failed']}/{n}" + (f" ({kinds})" if kinds else "")])
    widths = [max(len(h), *(len(l[i]) for l in lines)) for i, h in enumerate(cols)]
    text = [head] if head else []
    text.append("  ".join(h.ljust(w) for h, w in zip(cols, widths)).rstrip())
    text += ["  ".join(c.ljust(w) for c, w in zip(l, widths)).rstrip() for l in lines]
    text.append(f"(MSE of the true tracking error, rad^2; per rollout: metrics.json, {len(rows)} rows)")
    sys.stdout.write("\n".join(text) + "\n")
    sys.stdout.flush()
