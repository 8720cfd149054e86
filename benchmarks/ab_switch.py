"""A/B pairs of one of rnnctl.sim.scan's switches (HAND_NEST, HAND_RIGID, HAND_SOLVE, ...) on the
replayed scan: one process alternates the two settings run by run, each with its own kept tapes.

    python benchmarks/ab_switch.py HAND_RIGID --robot panda --batch 16 --threads 1 --steps 2000 --pairs 4

Prints each pair's rollout-steps/s (the compile excluded: each setting's first run, the warm-up,
compiles or loads its tape), the median of the ratios on/off and the ratio of the two best runs.
Pairs alternate which setting runs first. The VM's speed drifts by more than many changes, so
compare within pairs, not across runs of this script.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_rollout  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("switch", help="a module-level bool of rnnctl.sim.scan (HAND_NEST, HAND_RIGID, HAND_SOLVE)")
    p.add_argument("--robot", default="biped")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--pairs", type=int, default=4)
    a = p.parse_args(argv)
    from rnnctl import simulate
    from rnnctl.sim import scan

    if not isinstance(getattr(scan, a.switch, None), bool):
        p.error(f"rnnctl.sim.scan has no switch {a.switch!r} (a module-level bool such as HAND_RIGID)")
    bench_rollout.ROBOT = a.robot
    caches = tempfile.mkdtemp(prefix="rnnctl-ab-")

    def rate(on: bool) -> float:
        setattr(scan, a.switch, on)
        scan.SHARED_PROGRAMS.clear()
        os.environ["RNNCTL_CACHE_DIR"] = os.path.join(caches, str(int(on)))  # (each its own tapes)
        _, model, ctl, faults, comp, traj = bench_rollout._setup(a.batch, a.dtype, a.threads)
        res = simulate(model, ctl, traj, a.steps, a.batch, faults, comp, record=(), compile="scan",
                       threads=a.threads, scan_replay=True)
        if not res.scan_replayed:
            raise SystemExit(f"the run was not replayed ({res.scan_replay_refused})")
        first = res.compile_s  # (the first block, compiled or loaded, is not timed)
        return a.batch * (a.steps - 100) / (res.wall_time - first)

    print(f"{a.switch}: {a.robot} B={a.batch} {a.dtype} threads={a.threads} steps={a.steps}; warm-up "
          f"off {rate(False):,.0f}, on {rate(True):,.0f}", flush=True)
    ratios, offs, ons = [], [], []
    for i in range(a.pairs):
        if i % 2 == 0:
            off, on = rate(False), rate(True)
        else:
            on, off = rate(True), rate(False)
        ratios.append(on / off)
        offs.append(off)
        ons.append(on)
        print(f"off {off:,.0f}  on {on:,.0f}  on/off {on / off:.3f}", flush=True)
    print(f"median on/off {statistics.median(ratios):.3f} ({min(ratios):.3f}-{max(ratios):.3f}); bests "
          f"{max(offs):,.0f} / {max(ons):,.0f} = {max(ons) / max(offs):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
