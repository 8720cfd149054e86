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
this process may use, divided among the jobs a multirun launcher runs at once, less those that
other processes keep busy now (:func:`other_load`).

"Now", not the 1-minute load average the policy read before: that average counts this process
itself and the runs its user made in the last minute, so a sequential multirun on an idle
machine dropped to one thread from its third job on, and a second run of the same compiled
scan took another thread count, hence other chunks and another program to compile; and it
sees a process that has just started spinning only a minute later (docs/speed.md, "The thread
policy reads the load now").

The compiled scan (rnnctl.sim.scan) uses its threads otherwise: each takes whole chunks of
rollouts, its kernels on one intra-op thread, and the threads meet only at the end of a block
of 100 steps, so they pay from two chunks on (the same free-core rule caps them); a batch of
fewer chunks than free cores is cut into more, one a core (rnnctl.sim.scan.scan_chunks).
"""
from __future__ import annotations

import os
import time

MIN_BATCH_FOR_THREADS = 256  # measured crossover (module docstring)
# other_load watches the CPUs this long (s): /proc/stat counts in clock ticks (10 ms on Linux),
# so 0.1 s on one CPU is 10 ticks, on two 20: a busy CPU reads as 1 +- 0.1
LOAD_SAMPLE_S = 0.1
# and its answer serves the calls of the next few seconds (s): the app's header and simulate
# plan the same run a few ms apart and must agree, and a script's many short runs should not
# each wait LOAD_SAMPLE_S
LOAD_REUSE_S = 5.0
_last_load: tuple[float, frozenset, float] | None = None  # (when, CPUs, load) of the last sample


def usable_cores() -> int:
    """CPUs this process may run on (cgroup/affinity aware, so right under SLURM)."""
    return max(1, len(usable_cpus()))


def usable_cpus() -> frozenset[int]:
    """The CPU numbers this process may run on (its affinity; all of os.cpu_count's where unknown)."""
    try:
        return frozenset(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return frozenset(range(os.cpu_count() or 1))


def cpu_ticks(cpus: frozenset[int], stat: str = "/proc/stat") -> tuple[int, int] | None:
    """(busy, all) clock ticks since boot summed over ``cpus``, from ``stat``'s per-CPU lines
    (busy: user, nice, system, irq, softirq and steal; all: those with idle and iowait); None
    where the file cannot be read or names none of them (not Linux, a sandbox)."""
    try:
        with open(stat) as f:
            lines = f.read().splitlines()
    except OSError:
        return None
    busy = total = seen = 0
    for line in lines:
        name, _, rest = line.partition(" ")
        if not (name.startswith("cpu") and name[3:].isdigit() and int(name[3:]) in cpus):
            continue  # (the "cpu" line sums every CPU of the machine, not only ours)
        try:
            user, nice, system, idle, iowait, irq, softirq, steal = (int(v) for v in rest.split()[:8])
        except ValueError:  # (a kernel older than steal's column: 2.6.11)
            return None
        busy += user + nice + system + irq + softirq + steal
        total += user + nice + system + idle + iowait + irq + softirq + steal
        seen += 1
    return (busy, total) if seen else None


def other_load(interval: float = LOAD_SAMPLE_S) -> float:
    """How many of the CPUs this process may run on other work keeps busy now (0 to their
    number): their busy share over ``interval`` s (this thread asleep, this process's own CPU
    time in it taken out) times their number, from /proc/stat (:func:`cpu_ticks`); where that
    cannot be read, the 1-minute load average (the whole machine's, this process included); 0 if
    neither is known. A sample serves the calls of the next LOAD_REUSE_S seconds."""
    global _last_load
    cpus = usable_cpus()
    now = time.monotonic()
    if _last_load is not None and _last_load[1] == cpus and now - _last_load[0] < LOAD_REUSE_S:
        return _last_load[2]
    before = after = cpu_ticks(cpus)
    if before is not None:
        own = time.process_time()
        time.sleep(interval)
        after, own = cpu_ticks(cpus), time.process_time() - own
    if before is None or after is None or after[1] <= before[1]:
        try:
            return os.getloadavg()[0]
        except (AttributeError, OSError):
            return 0.0
    busy, total = after[0] - before[0], after[1] - before[1]
    others = max(0.0, busy - own * os.sysconf("SC_CLK_TCK"))  # (ticks; torch's pool threads are ours)
    load = min(1.0, others / total) * len(cpus)
    _last_load = (time.monotonic(), cpus, load)
    return load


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
    if share == 1:  # (one thread whatever the load: no need to sample it)
        return 1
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
