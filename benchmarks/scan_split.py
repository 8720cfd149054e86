"""Where a scanned run's time goes: inside the compiled program, around it, and in the driver.

    python benchmarks/scan_split.py --batch 1 --steps 10100
    python benchmarks/scan_split.py --robot panda --batch 16 --steps 2100

One closed_loop_scan run (bench_rollout.py's: paper case 2, PD+RNN, one thread) in this
process, timed after its first block (which compiles): the rate in rollout-steps/s as
bench_rollout.py reports it, and per step, microseconds spent in the compiled scan calls
(``fn``), in the rest of ``ScanBlock.__call__`` (packing, chunking, joining: ``wrap``), and in
simulate's loop outside the blocks (recording, metrics: ``driver``). For A/B runs of two
versions of the code, run this file from each checkout (PYTHONPATH) in turns; to profile the
compiled code, attach ``perf record -p`` after the first block.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_rollout  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robot", default="biped")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--steps", type=int, default=10100, help="steps (more than one block of 100)")
    p.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    p.add_argument("--unroll", type=int, default=None,
                   help="steps per iteration of the scan (default: rnnctl.sim.scan.SCAN_UNROLL)")
    p.add_argument("--no-pool", action="store_true", help="torch's allocator, not rnnctl.sim.pool's (scan.SCAN_POOL)")
    a = p.parse_args(argv)
    from rnnctl.sim import scan as scan_module

    scan_module.SCAN_POOL = not a.no_pool

    if a.unroll is not None:
        scan_module.SCAN_UNROLL = a.unroll

    if a.steps <= scan_module.SCAN_BLOCK:
        p.error(f"--steps must exceed one block ({scan_module.SCAN_BLOCK})")
    acc = {"fn": 0.0, "call": 0.0, "blocks": 0}
    init, call = scan_module.ScanBlock.__init__, scan_module.ScanBlock.__call__

    def timed_init(self, *args, **kw):
        init(self, *args, **kw)
        fn = self._fn  # (made here: the property compiles lazily, and this wraps what it made)

        def timed_fn(*f_args, **f_kw):
            t = time.perf_counter()
            out = fn(*f_args, **f_kw)
            if self.warm:  # the first call compiles: not counted
                acc["fn"] += time.perf_counter() - t
            return out

        self._compiled = timed_fn

    def timed_call(self, *args, **kw):
        warm = self.warm
        t = time.perf_counter()
        out = call(self, *args, **kw)
        if warm:
            acc["call"] += time.perf_counter() - t
            acc["blocks"] += 1
        return out

    scan_module.ScanBlock.__init__, scan_module.ScanBlock.__call__ = timed_init, timed_call
    bench_rollout.ROBOT = a.robot
    el, rollout_steps, info = bench_rollout.bench_closed_loop_scan(a.batch, a.steps, a.dtype, 1)
    steps = acc["blocks"] * scan_module.SCAN_BLOCK
    if not steps:
        raise SystemExit("no block ran after the first (nothing to time)")
    us = 1e6 / steps
    print(f"{a.robot} B={a.batch} {a.dtype}: {rollout_steps / el:,.0f} rollout-steps/s (compile_s "
          f"{info['compile_s']:.1f}); per step: fn {acc['fn'] * us:.1f} us, wrap {(acc['call'] - acc['fn']) * us:.1f} us, "
          f"driver {(el - acc['call']) * us:.1f} us")


if __name__ == "__main__":
    main()
