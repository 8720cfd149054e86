"""The experiment runner behind ``train_sim.py``: config -> batched rollouts -> outputs.

:func:`run` is a plain function (tests call it directly): it expands the sweep axes into the
batch dimension (one rollout per combination), simulates them in one batch, and writes into
the run directory ``metrics.json``, ``rollout.npz`` and the figures.
"""
from __future__ import annotations

import itertools
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from .biped import BipedModel
from .compensator import RNNCompensator
from .config import MAGNITUDE_PARAM, AppConfig, ConfigError
from .controller import ComputedTorquePD
from .faults import FaultSet, make_fault
from .metrics import batch_summary
from .rollout import RolloutResult, simulate
from .trajectory import FileTrajectory, GaitTrajectory, HoldTrajectory, Trajectory


@dataclass
class RolloutSpec:
    """One rollout of the batch."""

    label: str
    controller: str  # "pd" | "pd_rnn"
    beta: float | None
    seed: int
    faults: list[dict]  # fault specs with this rollout's values


def expand_sweep(cfg: AppConfig) -> list[RolloutSpec]:
    """The product of controllers x beta x onset x magnitude x seeds, PD rollouts without beta."""
    items = [dict(s) for s in cfg.faults.items]
    sw = cfg.sweep
    betas = list(sw.beta) or [cfg.rnn.beta]
    onsets = list(sw.onset) or [None]
    mags = list(sw.magnitude) or [None]
    seeds = [cfg.seed + i for i in range(sw.seeds)]
    target = sw.fault % len(items) if items else None
    specs = []
    for ctrl in cfg.experiment.controllers:
        for beta, onset, mag, seed in itertools.product(betas if ctrl == "pd_rnn" else [None], onsets, mags, seeds):
            faults = [dict(s) for s in items]
            tags = [ctrl if ctrl == "pd" or len(betas) == 1 else f"{ctrl} beta={beta:g}"]
            if onset is not None:
                faults[target]["onset"] = float(onset)
                tags.append(f"onset={onset:g}")
            if mag is not None:
                faults[target][MAGNITUDE_PARAM[faults[target]["type"]]] = float(mag)
                tags.append(f"{MAGNITUDE_PARAM[faults[target]['type']]}={mag:g}")
            if len(seeds) > 1:
                tags.append(f"seed={seed}")
            specs.append(RolloutSpec(" ".join(tags), ctrl, beta, seed, faults))
    return specs


def build_faults(specs: list[RolloutSpec], dtype, device) -> FaultSet:
    """One FaultSet for the batch; parameters that differ between rollouts become (B,) tensors."""
    B = len(specs)
    if not specs[0].faults:
        return FaultSet([], B, dtype, device)
    faults = []
    for i, first in enumerate(specs[0].faults):
        params = {}
        for key, v in first.items():
            if key == "type":
                continue
            vals = [s.faults[i][key] for s in specs]
            if isinstance(v, (int, float)) and not isinstance(v, bool) and any(x != v for x in vals):
                params[key] = torch.tensor(vals, dtype=dtype)
            else:
                params[key] = v
        faults.append(make_fault(first["type"], **params))
    return FaultSet(faults, B, dtype, device)


def build_trajectory(cfg: AppConfig) -> Trajectory:
    t = cfg.trajectory
    if t.kind == "gait":
        return GaitTrajectory(tuple(t.theta0), tuple(t.amplitude), t.period)
    if t.kind == "hold":
        return HoldTrajectory(tuple(t.theta0))
    return FileTrajectory(t.path)


def run(cfg: AppConfig, out_dir: str | Path) -> dict:
    """Simulate the configured batch and write the outputs into out_dir; returns the summary.

    Raises ConfigError (a ValueError) for inputs that only show their problem once built
    (a trajectory file, a fault onset outside the run); nothing is written then.
    """
    out = Path(out_dir)
    if (out / "metrics.json").exists() and not cfg.overwrite:
        raise ConfigError(f"{out} already holds the results of a run; choose another hydra.run.dir or pass overwrite=true")
    torch.set_num_threads(cfg.sim.threads or os.cpu_count() or 1)  # per job: joblib reuses workers
    torch.manual_seed(cfg.seed)
    dtype = {"float64": torch.float64, "float32": torch.float32}[cfg.sim.dtype]
    device = torch.device(cfg.sim.device)
    dt, steps = cfg.sim.dt, cfg.sim.steps

    specs = expand_sweep(cfg)
    B = len(specs)
    try:
        traj = build_trajectory(cfg)
        ref = traj.table(steps, dt, dtype=dtype, device=device)
        faults = build_faults(specs, dtype, device)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    late = sorted({(f["type"], f.get("onset", 0.0)) for spec in specs for f in spec.faults
                   if not f.get("onset", 0.0) < steps * dt})
    if late:
        kind, onset = late[0]
        raise ConfigError(f"a {kind} fault has onset {onset} s, after the run ends at {steps * dt:g} s "
                          "(sim.steps * sim.dt); move the onset or lengthen the run")
    nominal = BipedModel.paper(dtype=dtype, device=device)
    plant_model = None  # the true robot is the nominal one unless robot.mass_scale says otherwise
    if any(x != 1.0 for x in cfg.robot.mass_scale):
        plant_model = nominal.with_mass_scale(torch.tensor(cfg.robot.mass_scale, dtype=dtype, device=device))
    kp, kd = cfg.controller.gains(dt)
    controller = ComputedTorquePD(nominal, dt, kp, kd)
    use_rnn = torch.tensor([s.controller == "pd_rnn" for s in specs], device=device)
    betas = torch.tensor([s.beta if s.beta is not None else cfg.rnn.beta for s in specs], dtype=dtype)
    r = cfg.rnn
    compensator = None
    if bool(use_rnn.any()):
        compensator = RNNCompensator(
            6, 6, r.hidden, batch=B, lam=r.lam, beta=betas, law=r.law, init=r.init, dtype=dtype, device=device,
            generator=[torch.Generator().manual_seed(s.seed) for s in specs], lr=r.lr, truncate=r.truncate,
            train_w=r.train_w, lr_w=r.lr_w, guard_tol=r.guard_tol)

    fingerprint = config_fingerprint(cfg)
    start_state = load_checkpoint(cfg.resume, fingerprint, device) if cfg.resume else None
    ckpt_dir = out / "checkpoints"

    def save_checkpoint(k: int, state: dict) -> None:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        atomic_torch_save({"format": CHECKPOINT_FORMAT, "config": fingerprint, "state": state},
                          ckpt_dir / f"step_{k}.pt")

    print(f"rnnctl: {cfg.experiment.name}: {B} rollout(s) x {steps} steps of {dt * 1e3:g} ms "
          f"({cfg.sim.dtype}, {device}); writing to {out}"
          + (f"; resuming at step {start_state['k']}" if start_state else ""))
    res = simulate(nominal, controller, ref, steps, B, faults, compensator, use_rnn,
                   plant_model=plant_model, seeds=[s.seed for s in specs], rnn_input=r.input,
                   record=cfg.sim.record, record_every=cfg.sim.record_every, angle_bound=cfg.sim.angle_bound,
                   velocity_bound=cfg.sim.velocity_bound, recovery_tol=cfg.sim.recovery_tol,
                   progress=cfg.sim.progress, checkpoint_every=cfg.sim.checkpoint_every,
                   on_checkpoint=save_checkpoint, start_state=start_state)

    rows = []
    for spec, m in zip(specs, res.metrics):
        rows.append({"label": spec.label, "controller": spec.controller, "beta": spec.beta, "seed": spec.seed,
                     "faults": spec.faults, **m})
    # metrics.json holds only what the simulation determines (same config and seed: same bytes);
    # timing and provenance go beside it.
    summary = {"experiment": cfg.experiment.name, "gains": {"kp": kp, "kd": kd}, "batch": batch_summary(rows)}
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "config.yaml", OmegaConf.to_yaml(OmegaConf.structured(cfg)))
    write_json(out / "provenance.json", {**provenance(), "resumed_from": cfg.resume})
    write_json(out / "timing.json", {"wall_time_s": res.wall_time, "batch": B, "steps": steps,
                                     "rollout_steps_per_s": B * steps / res.wall_time if res.wall_time > 0 else None})
    write_json(out / "metrics.json", {"rollouts": rows, "summary": summary})
    save_signals(out / "rollout.npz", res, specs)
    if cfg.experiment.plots:
        from . import plots  # matplotlib only when figures are wanted

        plots.make_all(res, specs, nominal, out)
    print_table(rows)
    pd_rnn = [x["mse"] for x in rows if x["controller"] == "pd_rnn"]
    summary["objective"] = (float(np.mean(pd_rnn)) if pd_rnn and all(v is not None for v in pd_rnn) else float("inf"))
    return summary


# ----------------------------------------------------------------------- outputs
CHECKPOINT_FORMAT = "rnnctl-checkpoint-1"
# Settings that may differ between a run and its resumption (they do not change the result).
RESUME_FREE = {("resume",), ("overwrite",), ("sim", "progress"), ("sim", "checkpoint_every"), ("sim", "threads"),
               ("experiment", "plots")}


@contextmanager
def atomic_path(path: Path):
    """Yield a temporary path beside ``path``; on success rename it over ``path`` (atomic), so an
    interrupted job never leaves a half-written file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: Path, obj) -> None:
    """JSON, atomically; NaN or inf is an error (none may reach the outputs)."""
    write_text(path, json.dumps(obj, indent=1, allow_nan=False))


def atomic_torch_save(obj, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def save_signals(path: Path, res: RolloutResult, specs: list[RolloutSpec]) -> None:
    """rollout.npz: times (T,), each recorded signal (T, B, ...), labels, controllers, betas."""
    arrays = {"times": res.times.cpu().numpy()}
    arrays.update({name: s.cpu().numpy() for name, s in res.signals.items()})
    arrays["labels"] = np.array([s.label for s in specs])
    arrays["controllers"] = np.array([s.controller for s in specs])
    arrays["betas"] = np.array([np.nan if s.beta is None else s.beta for s in specs])
    arrays["diverged"] = res.diverged.cpu().numpy()
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:  # a file object, so numpy does not append ".npz" to the name
            np.savez(f, **arrays)


def config_fingerprint(cfg: AppConfig) -> dict:
    """The resolved config as a plain dict, less the settings that do not change a result."""
    d = OmegaConf.to_container(OmegaConf.structured(cfg))
    for path in RESUME_FREE:
        node = d
        for key in path[:-1]:
            node = node[key]
        node.pop(path[-1], None)
    return d


def _diff(a, b, prefix=""):
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix[:-1]}: checkpoint {a!r}, now {b!r}"]


def load_checkpoint(path: str, fingerprint: dict, device) -> dict:
    """The loop state of a checkpoint written by this config; ConfigError if it is not one."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"resume={path}: no such checkpoint file")
    try:
        ck = torch.load(p, map_location=device, weights_only=True)
    except Exception as err:  # a truncated, corrupt or foreign file
        raise ConfigError(f"resume={path}: not a readable rnnctl checkpoint ({type(err).__name__}: "
                          f"{str(err).splitlines()[0][:200]})") from None
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT or "state" not in ck:
        raise ConfigError(f"resume={path}: not an rnnctl checkpoint (expected format {CHECKPOINT_FORMAT})")
    diffs = _diff(ck.get("config"), fingerprint)
    if diffs:
        raise ConfigError(f"resume={path}: the checkpoint was written with another config; resume with the same "
                          f"settings. Differences: " + "; ".join(diffs[:8]))
    return ck["state"]


def provenance() -> dict:
    """Versions and git revision, so that a run dir says what made it."""
    rev = None
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        pass
    from . import __version__

    return {"rnnctl": __version__, "torch": torch.__version__, "numpy": np.__version__,
            "python": platform.python_version(), "git_rev": rev, "time": time.strftime("%Y-%m-%dT%H:%M:%S")}


def _fmt(x, spec=".3e") -> str:
    return "-" if x is None else format(x, spec)


def print_table(rows: list[dict]) -> None:
    """The summary table at the end of a run."""
    nseg = max(len(r["segments"]) for r in rows)
    seg_names = [f"mse[{rows[0]['segments'][s]['t0']:g}s-]" if s < len(rows[0]["segments"]) else f"seg{s}"
                 for s in range(nseg)]
    head = ["rollout", "diverged", "mse", *seg_names, "first20", "recovery (s)", "guards"]
    lines = []
    for r in rows:
        segs = [_fmt(s["mse"]) for s in r["segments"]] + ["-"] * (nseg - len(r["segments"]))
        rec = ",".join("never" if t is None else f"{t:.2f}" for t in r["recovery_time"]) or "-"
        rec = "-" if r["diverged"] else rec
        div = f"step {r['diverged_step']}" if r["diverged"] else "no"
        lines.append([r["label"], div, _fmt(r["mse"]), *segs, _fmt(r["mse_first20"]), rec, str(r["guard_count"])])
    widths = [max(len(h), *(len(l[i]) for l in lines)) for i, h in enumerate(head)]
    print("  ".join(h.ljust(w) for h, w in zip(head, widths)))
    for l in lines:
        print("  ".join(c.ljust(w) for c, w in zip(l, widths)))
    sys.stdout.flush()
