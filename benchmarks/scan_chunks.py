"""The compiled scan's chunk size: rollout-steps/s of closed_loop_scan against rollouts per chunk.

    python benchmarks/scan_chunks.py                    # float64 and float32, B = 1024, 1 and 2 threads
    python benchmarks/scan_chunks.py --json > c.jsonl   # the measurements, one JSON object per line
    python benchmarks/scan_chunks.py --from-json c.jsonl --write   # outputs/reference/scan_chunks.md

rnnctl.sim.scan cuts a batch into chunks of ``sim.scan_chunk`` rollouts, all through one
compiled program, with threads taking the chunks in turn. This measures B rollouts x 1000 steps
(paper case 2, PD+RNN, bench_rollout.py's closed_loop_scan, each in a fresh process) for each
chunk size and thread count; SCAN_CHUNK in rnnctl/sim/scan.py is the choice written down from
it. Keep the machine otherwise idle.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_rollout  # noqa: E402
from speed_table import _torch_version, read_measurements, write_reference  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CHUNKS = (8, 16, 32, 64, 128)


def measure(a) -> list[dict]:
    records = []
    for dtype in a.dtype:
        for chunk in a.chunk:
            for threads in a.threads:
                bench_rollout.SCAN_CHUNK = chunk  # passed on to the worker process
                r = bench_rollout._run_isolated("closed_loop_scan", a.batch, a.steps, dtype, threads, a.timeout)
                r.update(scan_chunk=chunk, requested_threads=threads)
                print(json.dumps(r) if a.json else _line(r), flush=True)
                records.append(r)
    return records


def _line(r: dict) -> str:
    if "error" in r:
        return f"{r['dtype']:<8} chunk {r['scan_chunk']:>4} threads {r['requested_threads']}: error {r['error']}"
    return (f"{r['dtype']:<8} chunk {r['scan_chunk']:>4} threads {r['threads']}: {r['rollout_steps_per_s']:>10,.0f} "
            f"rollout-steps/s (compile {r['compile_s']:.0f} s, peak {r['peak_rss_mb']:.0f} MB)")


def markdown(records: list[dict]) -> str:
    ok = [r for r in records if "error" not in r]
    B = ok[0]["batch"] if ok else "?"
    steps = ok[0]["steps"] if ok else "?"
    threads = sorted({r["requested_threads"] for r in ok})
    head = (f"Measured by `python benchmarks/scan_chunks.py` on {datetime.date.today().isoformat()}: "
            f"{platform.machine()}, {os.cpu_count()} cores, torch {_torch_version()}; closed_loop_scan, paper case 2, "
            f"PD+RNN, B = {B} x {steps} steps, rollout-steps/s (the first block, which compiles, excluded), each in "
            "its own process; the median where a setting ran more than once.\n\n")
    lines = ["| dtype | rollouts per chunk | " + " | ".join(f"{t} thread(s)" for t in threads) + " |",
             "|---|---|" + "---|" * len(threads)]
    for dtype in dict.fromkeys(r["dtype"] for r in ok):
        for chunk in sorted({r["scan_chunk"] for r in ok if r["dtype"] == dtype}):
            cells = []
            for t in threads:
                xs = [r["rollout_steps_per_s"] for r in ok
                      if r["dtype"] == dtype and r["scan_chunk"] == chunk and r["requested_threads"] == t]
                cells.append(f"{statistics.median(xs):,.0f}" if xs else "-")
            lines.append(f"| {dtype} | {chunk} | " + " | ".join(cells) + " |")
    return head + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--chunk", type=int, nargs="+", default=list(CHUNKS), help="rollouts per chunk")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--dtype", nargs="+", choices=("float64", "float32"), default=["float64", "float32"])
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per measurement")
    ap.add_argument("--json", action="store_true", help="one JSON object per measurement")
    ap.add_argument("--from-json", type=Path, help="tabulate the measurements of an earlier --json run")
    ap.add_argument("--write", action="store_true", help="write outputs/reference/scan_chunks.md")
    a = ap.parse_args(argv)
    if a.batch < 2 or a.steps <= 100 or any(c < 1 for c in a.chunk) or any(t < 1 for t in a.threads):
        ap.error("--batch must be at least 2, --steps more than one block (100), --chunk and --threads positive")
    if a.from_json:
        records = read_measurements(a.from_json)
        for r in records:  # bench_rollout's own lines carry the chunk and the threads the run had
            r.setdefault("requested_threads", r.get("threads"))
    else:
        records = measure(a)
    text = markdown(records)
    print("\n" + text)
    if a.write:
        out = write_reference("scan_chunks.md", text)
        print(f"wrote {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
