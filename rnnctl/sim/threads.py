"""How many intra-op threads torch should use for a run (``sim.threads=auto``).

The closed loop is hundreds of small tensor operations per step. Measured on this project's
2-core VM (benchmarks/bench_rollout.py, closed loop, float64, 300 steps, rollout-steps/s):

    B                  1      8     32     64    128    256   1024
    quiet, 1 thread  1,531 10,853 29,976 45,325 62,829 72,339 65,250
    quiet, 2 threads 1,423 10,074 29,394 46,700 66,280 103,080 128,675
    busy,  1 thread  1,184  6,765 19,952 31,618 38,858 43,049 36,653
    busy,  2 threads   573  1,564 12,739    813    760  1,519  5,250

("busy": two other processes spinning on the two cores.) A second intra-op thread pays only
from B of about 256 on a quiet machine, and on a busy one it collapses the run by 10 to 40
times (the threads wait on each other at every operation). So ``auto`` takes one thread below
:data:`MIN_BATCH_FOR_THREADS` rollouts, and above it only the cores that are free: the cores
this process may use, divided among the jobs a multirun launcher runs at once, less the load
other processes put on the machine.

The compiled scan (rnnctl.sim.scan) uses its threads otherwise: each takes whole chunks of
rollouts, its kernels on one intra-op thread, and the threads meet only at the end of a block
of 100 steps, so they pay from two chunks on (the same free-core rule caps them); a batch of
fewer chunks than free cores is cut into more, one a core (rnnctl.sim.scan.scan_chunks).
"""
from __future__ import annotations

import os

MIN_BATCH_FOR_THREADS = 256  # measured crossover (module docstring)


def usable_cores() -> int:
    """CPUs this process may run on (cgroup/affinity aware, so right under SLURM)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def other_load() -> float:
    """The 1-minute load average: runnable processes competing for the cores (0 if unknown)."""
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return 0.0


def choose_threads(setting: str | int, batch: int, concurrent_jobs: int = 1, cores: int | None = None,
                   load: float | None = None, chunks: int | None = None) -> int:
    """The intra-op thread count for a run of ``batch`` rollouts, or with ``chunks`` (the
    compiled scan's chunk count, rnnctl.sim.scan) the threads that take its chunks in turn.

    setting: "auto", or an integer (0: all usable cores; n: n threads, as asked).
    concurrent_jobs: jobs a launcher runs side by side on this machine (1 outside multirun).
    cores, load: for tests; default to the machine's.
    chunks: the scan's threads share no operation (each runs whole chunks and only the
        block's end waits for all), so under "auto" they pay from two chunks on; never more
        than one a chunk.
    """
    cores = usable_cores() if cores is None else cores
    if setting != "auto":
        n = int(setting)
        return cores if n == 0 else n
    if (batch < MIN_BATCH_FOR_THREADS) if chunks is None else chunks < 2:
        return 1
    share = max(1, cores // max(1, concurrent_jobs))
    free = cores - (other_load() if load is None else load)
    n = max(1, min(share, round(free)))
    return n if chunks is None else min(n, chunks)


def concurrent_jobs_of(hydra_cfg) -> int:
    """How many jobs the running Hydra launcher runs at once on this machine (1 outside a
    multirun or with the sequential basic launcher)."""
    if hydra_cfg is None or hydra_cfg.mode.name != "MULTIRUN":
        return 1
    launcher = hydra_cfg.launcher
    target = str(launcher.get("_target_", ""))
    if "BasicLauncher" in target:
        return 1
    if "Slurm" in target:
        return 1  # each job has its own allocation (usable_cores sees it)
    n = launcher.get("n_jobs", -1)  # joblib; submitit_local runs the whole array at once
    n = usable_cores() if n is None or n <= 0 else int(n)
    return max(1, min(n, usable_cores()))
