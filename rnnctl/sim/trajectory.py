"""Reference joint trajectories theta_d(t) (rad), sampled at the controller's period.

Shape legend: T samples, n joints (of whichever robot; the loop checks the width).

The paper gives no reference trajectory, only that it "uses gravity to increase angular
momentum in the single support phase", and the start theta(0) = [0.37, -1, 0.75, -0.15, 0.56,
3.85] rad at rest. rnnctl's default (:class:`GaitTrajectory`) is a smooth, gait-like swing
that starts at theta(0) with zero velocity: every joint moves by a raised cosine

    theta_d(t) = theta(0) + A (1 - cos(2 pi t / T)) / 2

so the biped's stance leg pitches forward while the swing thigh and calf swing through and
back, with amplitudes A (rad) and period T (s) as parameters. This is rnnctl's choice, not the
paper's. Every robot gets the same form around its home posture, with its own amplitudes (its
config: ``configs/robot/*.yaml``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..robots.biped import THETA0_PAPER

# rnnctl's default amplitudes for the biped (rad): stance calf and thigh pitch forward, trunk
# stays nearly upright, swing thigh and calf swing through, swing foot follows.
GAIT_AMPLITUDE = (0.25, 0.3, -0.1, 0.5, 0.4, 0.3)


def _angles(name: str, v, n: int | None = None) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.ndim != 1 or a.size < 1 or not np.isfinite(a).all() or (n is not None and a.size != n):
        want = f"{n} finite angles" if n is not None else "finite angles, one per joint"
        raise ValueError(f"trajectory.{name} must be {want} in rad, got {v}")
    return a


class Trajectory:
    """Base class: ``table(steps, dt)`` returns theta_d at k = -1, 0, ..., steps (steps + 2, n)."""

    def positions(self, t: np.ndarray) -> np.ndarray:
        """theta_d at times t (T,) in s -> (T, n) rad."""
        raise NotImplementedError

    def table(self, steps: int, dt: float, dtype=torch.float64, device=None) -> Tensor:
        """Rows k = -1..steps; theta_d(-1) = theta_d(0) (the reference rests before t = 0)."""
        t = np.arange(-1, steps + 1, dtype=np.float64) * dt
        t[0] = 0.0
        return torch.as_tensor(self.positions(t), dtype=dtype, device=device)


@dataclass
class GaitTrajectory(Trajectory):
    """The default gait-like swing (module docstring). theta0, amplitude: n values each, rad
    (default: the biped's); period in s."""

    theta0: tuple[float, ...] = THETA0_PAPER
    amplitude: tuple[float, ...] = GAIT_AMPLITUDE
    period: float = 2.5

    def __post_init__(self):
        n = _angles("theta0", self.theta0).size
        _angles("amplitude", self.amplitude, n)
        if not (self.period > 0 and math.isfinite(self.period)):
            raise ValueError(f"trajectory.period must be > 0 s, got {self.period}")

    def positions(self, t):
        th0, A = np.asarray(self.theta0), np.asarray(self.amplitude)
        return th0 + A * (1 - np.cos(2 * np.pi * t[:, None] / self.period)) / 2


@dataclass
class HoldTrajectory(Trajectory):
    """Hold a posture (n angles, rad)."""

    theta0: tuple[float, ...] = THETA0_PAPER

    def __post_init__(self):
        _angles("theta0", self.theta0)

    def positions(self, t):
        q = np.asarray(self.theta0, dtype=np.float64)
        return np.broadcast_to(q, (len(t), q.size)).copy()


@dataclass
class FileTrajectory(Trajectory):
    """theta_d from a file: CSV (header optional; comma-, semicolon-, tab- or space-separated) or
    NPZ, a time column (s) then n angle columns (rad).

    NPZ files hold arrays ``t`` (T,) and ``theta`` (T, n), or one array ``data`` (T, n + 1). The
    samples are linearly interpolated to the controller's period. Time must start at 0 or
    before and increase strictly; the file must cover the horizon. ``joints``: the n the file
    must have (None: any; the loop checks it against the robot either way).
    """

    path: str = ""
    joints: int | None = None
    _t: np.ndarray = field(init=False, repr=False)
    _q: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        p = Path(self.path)
        if not p.is_file():
            raise ValueError(f"trajectory file {str(p)!r} does not exist; give trajectory.path a CSV or NPZ file")
        if p.suffix.lower() == ".npz":
            with np.load(p) as z:
                if "t" in z and "theta" in z:
                    t, q = np.asarray(z["t"], float), np.asarray(z["theta"], float)
                elif "data" in z:
                    d = np.asarray(z["data"], float)
                    if d.ndim != 2 or d.shape[1] < 2:
                        raise ValueError(f"{p}: array 'data' must have shape (T, 1 + n) = time + n angles, got {d.shape}")
                    t, q = d[:, 0], d[:, 1:]
                else:
                    raise ValueError(f"{p}: an NPZ trajectory needs arrays 't' and 'theta', or 'data'; found {list(z)}")
        else:
            delim, name = _delimiter(p)
            try:
                d = np.genfromtxt(p, delimiter=delim, dtype=float, comments="#")
            except ValueError as err:
                raise ValueError(f"{p}: could not read as {name}-separated text ({err})") from None
            if d.ndim == 2 and np.isnan(d[0]).all():  # a header row
                d = d[1:]
            if d.ndim == 1:
                d = d[None, :]
            if d.ndim != 2 or d.shape[1] < 2:
                raise ValueError(f"{p}: a text trajectory needs a time column (s) and one angle column (rad) per "
                                 f"joint; read as {name}-separated it has {d.shape[-1]} column(s)")
            t, q = d[:, 0], d[:, 1:]
        if q.ndim != 2 or t.shape != (q.shape[0],):
            raise ValueError(f"{p}: need a time column (T,) and angle columns (T, n), got {t.shape} and {q.shape}")
        if self.joints is not None and q.shape[1] != self.joints:
            sep = "" if p.suffix.lower() == ".npz" else f" (read as {_delimiter(p)[1]}-separated)"
            raise ValueError(f"{p}: has {q.shape[1]} angle column(s){sep}; the robot has {self.joints} joints (give a "
                             f"time column, then one column per joint)")
        if len(t) < 2:
            raise ValueError(f"{p}: need at least 2 samples, got {len(t)}")
        if not (np.isfinite(t).all() and np.isfinite(q).all()):
            raise ValueError(f"{p}: contains non-finite values (NaN or inf)")
        if not (np.diff(t) > 0).all():
            raise ValueError(f"{p}: time must increase strictly")
        if t[0] > 0:
            raise ValueError(f"{p}: time must start at 0 s or before, starts at {t[0]} s")
        self._t, self._q = t, q

    def positions(self, t):
        if t.max() > self._t[-1] + 1e-12:
            raise ValueError(f"{self.path}: covers up to t = {self._t[-1]} s but the run needs t = {t.max():g} s; "
                             "shorten sim.steps or extend the file")
        return np.stack([np.interp(t, self._t, self._q[:, j]) for j in range(self._q.shape[1])], axis=-1)


def _delimiter(path: Path) -> tuple[str | None, str]:
    """The column separator of a text trajectory, from its first data line: comma, semicolon,
    tab or spaces (None: numpy's any whitespace), and its name for messages."""
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            for sep, name in ((",", "comma"), (";", "semicolon"), ("\t", "tab")):
                if sep in line:
                    return sep, name
            return None, "space"
    return ",", "comma"
