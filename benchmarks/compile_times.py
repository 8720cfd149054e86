"""How long the compiled scan takes to compile: with an empty inductor cache and with a warm one.

    python benchmarks/compile_times.py                       # measure (about 15 minutes on 2 cores)
    python benchmarks/compile_times.py --json > t.jsonl      # the measurements, one JSON object per line
    python benchmarks/compile_times.py --busy 1              # while another process spins (a busy machine)
    python benchmarks/compile_times.py --from-json t.jsonl --write   # outputs/reference/compile_times.md

For each configuration (robot, B, dtype) and each repeat: a first run of closed_loop_scan
(bench_rollout.py, paper case 2, PD+RNN, one thread) on an empty inductor cache, then a second
run of another length (300 steps against 200) on the cache the first left, each in a fresh
process. ``compile_s`` is the first block of each run: importing inductor, tracing the scan,
compiling it (or, warm, loading it from the cache), and its 100 steps. Keep the machine
otherwise idle (``--busy N`` keeps N processes of its own spinning meanwhile, as on a shared
machine: a compile's two C++ files and the kernels' libraries, built at once on two cores, then
share them with the spinners).
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_rollout  # noqa: E402
from speed_table import _torch_version, read_measurements, write_reference  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# (robot, B, dtype): the anchor's batch sizes in float64, its float32 row, and the Panda
CONFIGS = (("biped", 1, "float64"), ("biped", 16, "float64"), ("biped", 1024, "float64"),
           ("biped", 1024, "float32"), ("panda", 16, "float64"))


def measure(a) -> list[dict]:
    with bench_rollout.busy(a.busy):
        return _measure(a)


def _measure(a) -> list[dict]:
    records = []
    for repeat in range(a.repeat):
        for robot, B, dtype in CONFIGS:
            if (a.robot and robot not in a.robot) or (a.batch and B not in a.batch):
                continue
            # passed on to the worker processes
            bench_rollout.ROBOT, bench_rollout.SCAN_UNROLL, bench_rollout.SCAN_POOL = robot, a.scan_unroll, not a.no_scan_pool
            bench_rollout.SCAN_PACKAGE, bench_rollout.SCAN_REPLAY = a.scan_package, a.scan_replay
            bench_rollout.KEEP_PROGRAMS, bench_rollout.HAND_SCAN = not a.no_keep_programs, not a.no_hand_scan
            with tempfile.TemporaryDirectory(prefix="rnnctl-inductor-") as cache:
                for cache_state, steps in (("cold", 200), ("warm", 300)):
                    r = bench_rollout._run_isolated("closed_loop_scan", B, steps, dtype, 1, a.timeout,
                                                    cache_dir=cache)
                    r.update(cache=cache_state, repeat=repeat, busy=a.busy)
                    print(json.dumps(r) if a.json else _line(r), flush=True)
                    records.append(r)
    return records


def _line(r: dict) -> str:
    head = f"{r['robot']:<6} B={r['batch']:<5} {r['dtype']:<8} {_program(r):<13} {r['cache']}"
    if "error" in r:
        return f"{head}: error {r['error']}"
    return f"{head}: compile {r['compile_s']:.1f} s, then {r['rollout_steps_per_s']:,.0f} rollout-steps/s"


def _program(r: dict) -> str:
    """Which compiled program a run had: torch.compile's scan (kept on disk, rnnctl.sim.kept, or
    traced in every process), an AOTInductor package's, or the replayed iteration's
    (torch.compile of one iteration, rnnctl.sim.replay); and ", N busy" where N processes spun."""
    busy = f", {r['busy']} busy" if r.get("busy") else ""
    return _program_only(r) + busy


def _program_only(r: dict) -> str:
    if r.get("scan_package"):  # (its hand-written kernels through their C shims: since 2026-12-25)
        return "package, hand-written kernels" if r.get("hand_scan") else "package"
    if r.get("scan_replay"):
        return "replay"
    name = "torch.compile, kept" if r.get("scan_kept") in ("stored", "loaded") else "torch.compile"
    return name + ", hand-written kernels" if r.get("hand_scan") else name


def markdown(records: list[dict]) -> str:
    ok = [r for r in records if "error" not in r]
    head = (f"Measured by `python benchmarks/compile_times.py` on {datetime.date.today().isoformat()}: "
            f"{platform.machine()}, {os.cpu_count()} cores, torch {_torch_version()}; closed_loop_scan, paper case 2, "
            "PD+RNN, one thread, each run in its own process. `compile_s` is a run's first block (importing "
            "inductor, tracing, compiling or loading from inductor's cache, and 100 steps). Cold: an empty "
            "inductor cache; warm: a run of another length on the cache the cold run left. Program: the scan "
            "compiled by torch.compile (kept: its ahead-of-time program stored on disk by the cold run and "
            "loaded, untraced, by the warm one, rnnctl.sim.kept, the default; not kept: `--no-keep-programs`, "
            "traced again by each process; hand-written kernels: the robot's terms, the solve and the network's "
            "sensitivity by rnnctl's kernels through their C++ ops, rnnctl.sim.scan.HAND_SCAN, the default since "
            "2026-12-25, `--no-hand-scan` without), or taken from an AOTInductor package (`--scan-package`, "
            "rnnctl.sim.package: cold, built and stored; warm, loaded; with the hand-written kernels through their "
            "C shims since 2026-12-25, the fifteenth session), or one iteration compiled by torch.compile and "
            "replayed (`--scan-replay`, rnnctl.sim.replay: its first block includes the recording and the check). "
            "N busy: while N other processes spun (`--busy N`). Median [min, max] over the repeats.\n\n")
    lines = ["| robot | B | dtype | program | cold compile s | warm compile s | runs |", "|---|---|---|---|---|---|---|"]
    for robot, B, dtype, prog in dict.fromkeys((r["robot"], r["batch"], r["dtype"], _program(r)) for r in ok):
        times = {cache_state: [r["compile_s"] for r in ok if (r["robot"], r["batch"], r["dtype"], _program(r),
                                                              r["cache"]) == (robot, B, dtype, prog, cache_state)]
                 for cache_state in ("cold", "warm")}
        cells = [f"{statistics.median(xs):.1f} [{min(xs):.1f}, {max(xs):.1f}]" if xs else "-" for xs in times.values()]
        lines.append(f"| {robot} | {B} | {dtype} | {prog} | {cells[0]} | {cells[1]} | {len(times['cold'])} |")
    failed = [r for r in records if "error" in r]
    if failed:
        lines.append("")
        lines.append(f"Failed runs: {len(failed)} of {len(records)}.")
    return head + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=2, help="cold + warm pairs per configuration (default 2)")
    ap.add_argument("--robot", nargs="+", choices=("biped", "panda"), help="only these robots' configurations")
    ap.add_argument("--batch", type=int, nargs="+", help="only these batch sizes' configurations")
    ap.add_argument("--timeout", type=float, default=1200, help="seconds per run")
    ap.add_argument("--scan-unroll", type=int, default=None,
                    help="steps per iteration of the scan (default: rnnctl's, rnnctl.sim.scan.SCAN_UNROLL)")
    ap.add_argument("--no-scan-pool", action="store_true",
                    help="the scan without rnnctl.sim.pool (whose first build is part of a cold compile)")
    ap.add_argument("--scan-package", action="store_true",
                    help="the scan's program from an AOTInductor package (rnnctl.sim.package): cold builds it, warm loads it")
    ap.add_argument("--scan-replay", action="store_true",
                    help="the scan replayed from fixed buffers (rnnctl.sim.replay): one iteration compiled")
    ap.add_argument("--no-keep-programs", action="store_true",
                    help="torch.compile's scan not kept on disk (rnnctl.sim.kept): each run traces it again")
    ap.add_argument("--no-hand-scan", action="store_true",
                    help="the compiled scan traces the robot's terms, the solve and the nest (rnnctl.sim.scan.HAND_SCAN "
                         "off; before 2026-12-25, every torch.compile row)")
    ap.add_argument("--busy", type=int, default=0,
                    help="keep this many other processes spinning during the measurements (a busy machine)")
    ap.add_argument("--json", action="store_true", help="one JSON object per run, one per line")
    ap.add_argument("--from-json", type=Path, help="tabulate these measurements instead of measuring")
    ap.add_argument("--write", action="store_true",
                    help="write outputs/reference/compile_times.md (and the measurements beside it)")
    a = ap.parse_args(argv)
    if a.repeat < 1:
        raise SystemExit(f"--repeat must be at least 1, got {a.repeat}")
    if a.busy < 0:
        raise SystemExit(f"--busy must be at least 0, got {a.busy}")
    if a.from_json:
        records = read_measurements(a.from_json)
    else:
        records = measure(a)
    text = markdown(records)
    if a.write:
        out = write_reference("compile_times.md", text, records)
        print(f"wrote {out.relative_to(ROOT)}", file=sys.stderr)
    if not a.json:
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
