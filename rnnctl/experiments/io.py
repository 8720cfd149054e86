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
    from .. import __version__

    return {"rnnctl": __version__, "torch": torch.__version__, "numpy": np.__version__,
            "python": platform.python_version(), "git_rev": rev, "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
