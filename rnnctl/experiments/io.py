"""Files of a run: atomic writes, checkpoints, provenance, the recorded signals.

Everything a run writes goes through :func:`atomic_path` (a temporary file renamed over the
target), so an interrupted job never leaves a half-written file.
"""
from __future__ import annotations

import json
import os
import platform
import socket
import subprocess
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from .config import AppConfig, ConfigError

# Version 2: the loop state of rnnctl.sim.loop.LoopState, the samples recorded so far, no RNG state.
CHECKPOINT_FORMAT = "rnnctl-checkpoint-2"
# Settings that may differ between a run and its resumption (they do not change the result).
RESUME_FREE = {("resume",), ("overwrite",), ("sim", "progress"), ("sim", "checkpoint_every"), ("sim", "threads"),
               ("experiment", "plots"), ("plant", "threads")}
# ... and those a resumption may change on purpose: a longer run (extending one), the compiled
# or eager step, and the scan's chunks, steps per iteration and program (equal to 1e-12 rad where
# the loop is not chaotic; see the README).
RESUME_CHANGES = {("sim", "steps"), ("sim", "compile"), ("sim", "scan_chunk"), ("sim", "scan_unroll"),
                  ("sim", "scan_package"), ("sim", "scan_replay")}
GROUPS = ("robot", "plant", "controller", "rnn", "trajectory", "faults", "sweep", "sim", "experiment")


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


CLAIM = ".rnnctl-claim"  # held in a run dir while a run writes into it


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


@contextmanager
def claim_run_dir(out: Path):
    """Own the run directory ``out`` while the block runs: an exclusive create of its claim file
    (atomic on POSIX file systems), so that a second run into the same directory, started at the
    same moment, sees the first and stops with ConfigError instead of mixing its files in. A claim
    left by a run that died (same host, process gone) is taken over. The claim is removed at the
    end; a directory that this claim created and that is still empty then goes with it."""
    out = Path(out)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    path = out / CLAIM
    me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            break
        except FileExistsError:
            try:
                other = json.loads(path.read_text() or "{}")
            except (OSError, ValueError):
                other = {}
            stale = other.get("host") == me["host"] and isinstance(other.get("pid"), int) and not _alive(other["pid"])
            if not stale:
                who = f"pid {other.get('pid')} on {other.get('host')}, since {other.get('started')}" if other else "?"
                raise ConfigError(f"{out} is being written by another run ({who}); choose another hydra.run.dir "
                                  f"(or remove {path} if that run is gone)") from None
            path.unlink(missing_ok=True)  # a claim of a run that died: take it over
    else:
        raise ConfigError(f"could not claim {out}: {path} keeps coming back; another run is starting there")
    with os.fdopen(fd, "w") as f:
        json.dump(me, f)
    try:
        yield out
    finally:
        path.unlink(missing_ok=True)
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()


def write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: Path, obj) -> None:
    """JSON, atomically; NaN or inf is an error (none may reach the outputs)."""
    write_text(path, json.dumps(obj, indent=1, allow_nan=False))


def atomic_torch_save(obj, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def save_signals(path: Path, res, specs) -> None:
    """rollout.npz (compressed): times (T,), each recorded signal (T, B, ...) in sim.record_dtype,
    labels, controllers, betas."""
    arrays = {"times": res.times.cpu().numpy()}
    arrays.update({name: s.cpu().numpy() for name, s in res.signals.items()})
    arrays["labels"] = np.array([s.label for s in specs])
    arrays["controllers"] = np.array([s.controller for s in specs])
    arrays["betas"] = np.array([np.nan if s.beta is None else s.beta for s in specs])
    arrays["diverged"] = res.diverged.cpu().numpy()
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:  # a file object, so numpy does not append ".npz" to the name
            np.savez_compressed(f, **arrays)


def config_fingerprint(cfg: AppConfig) -> dict:
    """The resolved config as a plain dict, less the settings that do not change a result."""
    d = OmegaConf.to_container(OmegaConf.structured(cfg))
    for path in RESUME_FREE:
        node = d
        for key in path[:-1]:
            node = node[key]
        node.pop(path[-1], None)
    return d


def checkpoint_path(resume: str) -> Path:
    """The checkpoint ``resume`` names: a file, or a run directory (its last checkpoint)."""
    p = Path(resume)
    if p.is_dir():
        found = sorted((p / "checkpoints" if (p / "checkpoints").is_dir() else p).glob("step_*.pt"),
                       key=lambda f: int(f.stem.split("_")[1]) if f.stem.split("_")[1].isdigit() else -1)
        if not found:
            raise ConfigError(f"resume={resume}: the directory holds no checkpoints/step_<k>.pt; run with "
                              "sim.checkpoint_every=K to write them")
        return found[-1]
    if not p.is_file():
        raise ConfigError(f"resume={resume}: no such checkpoint file or run directory")
    return p


def read_checkpoint(path: Path, device) -> dict:
    """A checkpoint's contents ({format, config, state}); ConfigError if it is not one."""
    try:
        ck = torch.load(path, map_location=device, weights_only=True)
    except Exception as err:  # a truncated, corrupt or foreign file: say what torch said, whole
        why = " ".join(str(err).split()) or type(err).__name__
        raise ConfigError(f"resume={path}: not a readable rnnctl checkpoint ({type(err).__name__}: "
                          f"{why if len(why) <= 300 else why[:300].rsplit(' ', 1)[0] + ' ...'})") from None
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT or "state" not in ck:
        raise ConfigError(f"resume={path}: not an rnnctl checkpoint (expected format {CHECKPOINT_FORMAT})")
    return ck


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def resumed_config(cfg: AppConfig, ck_config: dict, path: Path, overrides: list[str] | None) -> AppConfig:
    """The config to resume with: the checkpoint's own, with what may change on top.

    overrides: the command line's explicit overrides (Hydra's task overrides). Given, the run's
    config comes from the checkpoint and only RESUME_FREE and RESUME_CHANGES settings may be
    overridden (others only to the value they had). None (a call from Python, where cfg is the
    whole config): cfg must equal the checkpoint's config but for those settings.
    """
    free = {".".join(p) for p in RESUME_FREE}
    change = {".".join(p) for p in RESUME_CHANGES}
    current = OmegaConf.to_container(OmegaConf.structured(cfg))
    # A key the checkpoint lacks came after it was written: it ran with that key's default.
    ck_flat = {**_flat(OmegaConf.to_container(OmegaConf.structured(AppConfig))), **_flat(ck_config)}
    cur_flat = _flat(current)
    if overrides is None:
        diffs = [f"{k}: checkpoint {ck_flat.get(k)!r}, now {cur_flat.get(k)!r}"
                 for k in sorted(set(ck_flat) | set(cur_flat) - free)
                 if k not in free and k not in change and ck_flat.get(k) != cur_flat.get(k)]
        if diffs:
            raise ConfigError(f"resume={path}: the checkpoint was written with another config; resume with the same "
                              f"settings (or from the command line, which takes the run's own). Differences: "
                              + "; ".join(diffs[:8]))
        return cfg
    explicit = {}
    for o in overrides:
        key, _, val = o.lstrip("+~").partition("=")
        if not key.startswith("hydra"):
            explicit[key] = val
    merged = dict(ck_flat)
    for key in explicit:
        if key in GROUPS:
            raise ConfigError(f"resume={path} takes the run's own config: drop {key}={explicit[key]} (on resume only "
                              f"{', '.join(sorted(change | free - {'resume'}))} may change)")
        if key in free or key in change:
            continue
        if key not in cur_flat:  # inside a list (faults.items.1.onset): compare the list
            key = next((p for p in cur_flat if key.startswith(p + ".")), key)
        if key in cur_flat and cur_flat[key] != ck_flat.get(key):
            raise ConfigError(f"resume={path} takes the run's own config, where {key} is {ck_flat.get(key)!r}: drop "
                              f"{key}={explicit[key]} (on resume only {', '.join(sorted(change | free - {'resume'}))} "
                              "may change)")
    for key in free | change:
        if key in free or key in explicit:
            merged[key] = cur_flat.get(key)
    nested: dict = {}
    for key, v in merged.items():
        node = nested
        *head, last = key.split(".")
        for h in head:
            node = node.setdefault(h, {})
        node[last] = v
    try:
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(AppConfig), nested))
    except ConfigError:
        raise
    except Exception as err:
        raise ConfigError(f"resume={path}: its config does not fit this rnnctl ({str(err).splitlines()[0]})") from None


def provenance() -> dict:
    """Versions and git revision, so that a run dir says what made it."""
    rev = None
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        pass
    from .. import __version__

    return {"rnnctl": __version__, "torch": torch.__version__, "numpy": np.__version__,
            "python": platform.python_version(), "git_rev": rev, "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
            # what the last bits of a run depend on (README, "Reproducibility")
            "machine": platform.machine(), "cpu": _cpu_name(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "mkl_cbwr": os.environ.get("MKL_CBWR")}


def _cpu_name() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo; elsewhere what platform says)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"
