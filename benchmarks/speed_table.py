"""The README's speed tables, measured by bench_rollout.py and pasted between its markers.

    python benchmarks/speed_table.py            # measure (about 35 minutes on 2 cores) and paste
    python benchmarks/speed_table.py --print    # measure and print, README untouched
    python benchmarks/speed_table.py --paste    # paste the last measurement (outputs/reference/speed.md)
    python benchmarks/speed_table.py --mujoco   # the MuJoCo plant's table (the Panda; about 5 minutes)

Measures, each in its own process (bench_rollout's workers): the closed loop eager with 1 and
2 intra-op threads, the compiled step with 1 thread, and the scan (sim.compile=scan) both
compiled (sim.scan_replay=false: the path of a robot model with a matrix product in its step)
and replayed (the default, sim.scan_replay=auto, for the biped) with 1 thread and, where the
batch makes two chunks or more, 2 threads taking the chunks, float64 and float32, B =
1..4096 x 1000 steps; the compiled step's compile time with an empty
inductor cache (a first run) and with the cache that run left (a second run; the scan's are
benchmarks/compile_times.py's); and the same loop while two other processes keep both cores
busy. Keep the machine otherwise idle while it runs.

``--mujoco`` measures instead, on the Franka Panda (``--robot panda``), the closed loop with the
torch plant (Eq. 11) and with MuJoCo as the plant, and each plant alone, B = 1, 16, 1024 x 1000
steps, one torch thread, MuJoCo on 1 and 2 threads; it pastes between the mujoco-speed markers.
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_rollout import _run_isolated, busy as spinning  # noqa: E402

import torch  # noqa: E402

from rnnctl.sim.scan import default_chunk, scan_chunks  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BATCHES = (1, 16, 256, 1024, 4096)
STEPS = 1000
BEGIN, END = "<!-- speed:begin -->", "<!-- speed:end -->"
MJ_BEGIN, MJ_END = "<!-- mujoco-speed:begin -->", "<!-- mujoco-speed:end -->"


def measure(what, B, steps, dtype, threads, cold=False, cache_dir=None, replay=False):
    """One bench_rollout measurement in its own process; replay: the scan row replayed
    (bench_rollout's --scan-replay), which must then have run replayed."""
    import bench_rollout

    bench_rollout.SCAN_REPLAY = replay
    try:
        r = _run_isolated(what, B, steps, dtype, threads, 1800, cold, cache_dir)
    finally:
        bench_rollout.SCAN_REPLAY = False
    if "error" in r:
        raise SystemExit(f"{what} B={B} {dtype} {threads} thread(s) failed: {r['error']}")
    if replay and not r.get("scan_replayed"):
        raise SystemExit(f"{what} B={B} {dtype} {threads} thread(s) did not replay (its worker's warning says why)")
    print(f"  {what:<20}{' (replayed)' if replay else ''} {dtype} B={B:<5} threads={r['threads']} "
          f"{r['rollout_steps_per_s']:>10,.0f}/s" + (f" compile {r['compile_s']:.1f} s" if "compile_s" in r else ""),
          file=sys.stderr, flush=True)
    return r


def fmt(x: float) -> str:
    return f"{x:,.0f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--print", action="store_true", help="print the tables instead of pasting them")
    ap.add_argument("--paste", action="store_true", help="paste the last measurement without measuring")
    ap.add_argument("--batch", type=int, nargs="+", default=list(BATCHES))
    ap.add_argument("--mujoco", action="store_true", help="the MuJoCo plant's table (the Panda) instead")
    a = ap.parse_args(argv)
    out = ROOT / "outputs" / "reference" / ("speed_mujoco.md" if a.mujoco else "speed.md")
    markers = (MJ_BEGIN, MJ_END) if a.mujoco else (BEGIN, END)
    if a.paste:
        if not out.exists():
            raise SystemExit(f"{out.relative_to(ROOT)} does not exist yet: run without --paste to measure")
        return paste(out.read_text(), out, markers)
    if a.mujoco:
        text = mujoco_table()
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        if a.print:
            print(text)
            return 0
        return paste(text, out, markers)

    lines = []
    # --- compile times: a first run (empty cache) and a second one (the cache it left)
    cache_rows = []
    for B in (1, 1024):
        with tempfile.TemporaryDirectory(prefix="rnnctl-inductor-") as cache:
            first = measure("closed_loop_compiled", B, 100, "float64", 1, cache_dir=cache)
            second = measure("closed_loop_compiled", B, 300, "float64", 1, cache_dir=cache)  # another length
        cache_rows.append((B, first["compile_s"], second["compile_s"]))
    # --- the main table
    res: dict = {}
    for dtype in ("float64", "float32"):
        for B in a.batch:
            for threads in (1, 2):
                res[dtype, B, "eager", threads] = measure("closed_loop", B, STEPS, dtype, threads)
            res[dtype, B, "compiled", 1] = measure("closed_loop_compiled", B, STEPS, dtype, 1)
            for kind, replay in (("scan", False), ("replay", True)):
                res[dtype, B, kind, 1] = measure("closed_loop_scan", B, STEPS, dtype, 1, replay=replay)
                if scan_chunks(B, default_chunk(getattr(torch, dtype)), 2) >= 2:
                    res[dtype, B, kind, 2] = measure("closed_loop_scan", B, STEPS, dtype, 2, replay=replay)
    # --- a busy machine: two other processes spinning on the two cores
    busy: dict = {}
    with spinning(2):
        for B in (1, 16, 256, 1024):
            busy[B, "eager", 1] = measure("closed_loop", B, 300, "float64", 1)
            busy[B, "eager", 2] = measure("closed_loop", B, 100, "float64", 2)
            busy[B, "compiled", 1] = measure("closed_loop_compiled", B, 300, "float64", 1)
            busy[B, "scan", 1] = measure("closed_loop_scan", B, 300, "float64", 1)
            busy[B, "replay", 1] = measure("closed_loop_scan", B, 300, "float64", 1, replay=True)

    def rate(r):
        return r["rollout_steps_per_s"]

    today = datetime.date.today().isoformat()
    lines.append(f"Measured by `python benchmarks/speed_table.py` on {today}: {platform.machine()}, "
                 f"{os.cpu_count()} cores, torch {_torch_version()}; rollout-steps per second over "
                 f"{STEPS} steps (the compiled step: over the steps after the first; the scan: after its first "
                 "block of 100, which compiles), each in its own process; the scan's 2 threads take its chunks of "
                 f"at most {default_chunk(torch.float64)} rollouts in float64 and {default_chunk(torch.float32)} in "
                 "float32 (-: one chunk). The compiled scan is sim.scan_replay=false (a robot model with a matrix "
                 "product in its step runs it); the replayed scan is the default for the biped and any MJCF robot "
                 "(sim.scan_replay=auto). The XLA anchor's rates are in the side-by-side table below.")
    lines.append("")
    for dtype in ("float64", "float32"):
        lines.append(f"**{dtype}**")
        lines.append("")
        lines.append("| B | eager, 1 thread | eager, 2 threads | compiled step, 1 thread (compile s) | "
                     "compiled scan, 1 thread (compile s) | compiled scan, 2 threads | replayed scan, 1 thread "
                     "(compile s) | replayed scan, 2 threads | best | s per 1000 steps (best) | peak MB (best) |")
        lines.append("|---|---|---|---|---|---|---|---|---|---|---|")
        for B in a.batch:
            e1, e2, c1 = res[dtype, B, "eager", 1], res[dtype, B, "eager", 2], res[dtype, B, "compiled", 1]
            s1, s2 = res[dtype, B, "scan", 1], res.get((dtype, B, "scan", 2))
            r1, r2 = res[dtype, B, "replay", 1], res.get((dtype, B, "replay", 2))
            rows = [("eager 1", e1), ("eager 2", e2), ("compiled", c1), ("scan 1", s1), ("replay 1", r1)] + \
                ([("scan 2", s2)] if s2 else []) + ([("replay 2", r2)] if r2 else [])
            best_name, best = max(rows, key=lambda t: rate(t[1]))
            lines.append(f"| {B} | {fmt(rate(e1))} | {fmt(rate(e2))} | {fmt(rate(c1))} ({c1['compile_s']:.1f}) | "
                         f"{fmt(rate(s1))} ({s1['compile_s']:.1f}) | {fmt(rate(s2)) if s2 else '-'} | "
                         f"{fmt(rate(r1))} ({r1['compile_s']:.1f}) | {fmt(rate(r2)) if r2 else '-'} | "
                         f"{fmt(rate(best))} ({best_name}) | {B * 1000 / rate(best):.3g} | {best['peak_rss_mb']:.0f} |")
        lines.append("")
    lines.append("The compiled step's compile time (float64, 1 thread, `compile_s`: importing inductor, finding "
                 "the compiler, tracing and building the step):")
    lines.append("")
    lines.append("| B | first run (100 steps, empty inductor cache) | second run (300 steps, the cache the first left) |")
    lines.append("|---|---|---|")
    for B, cold, warm in cache_rows:
        lines.append(f"| {B} | {cold:.1f} s | {warm:.1f} s |")
    lines.append("")
    lines.append("While two other processes keep both cores busy (float64; eager 2 threads over 100 steps, the "
                 "others over 300):")
    lines.append("")
    lines.append("| B | eager, 1 thread | eager, 2 threads | compiled step, 1 thread | compiled scan, 1 thread | "
                 "replayed scan, 1 thread |")
    lines.append("|---|---|---|---|---|---|")
    for B in (1, 16, 256, 1024):
        lines.append(f"| {B} | {fmt(rate(busy[B, 'eager', 1]))} | {fmt(rate(busy[B, 'eager', 2]))} | "
                     f"{fmt(rate(busy[B, 'compiled', 1]))} | {fmt(rate(busy[B, 'scan', 1]))} | "
                     f"{fmt(rate(busy[B, 'replay', 1]))} |")
    text = "\n".join(lines) + "\n"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    if a.print:
        print(text)
        return 0
    return paste(text, out)


def mujoco_table() -> str:
    """The Panda's closed loop and plant, torch (Eq. 11) against MuJoCo (implicitfast)."""
    import bench_rollout

    bench_rollout.ROBOT = "panda"
    batches = (1, 16, 1024)
    res = {}
    for B in batches:
        res["loop", "torch", B] = measure("closed_loop", B, STEPS, "float64", 1)
        res["plant", "torch", B] = measure("plant", B, STEPS, "float64", 1)
        for pt in (1, 2):
            bench_rollout.PLANT_THREADS = pt
            res["loop", "mujoco", pt, B] = measure("closed_loop_mujoco", B, STEPS, "float64", 1)
            res["plant", "mujoco", pt, B] = measure("plant_mujoco", B, STEPS, "float64", 1)

    def rate(r):
        return r["rollout_steps_per_s"]

    lines = [f"Measured by `python benchmarks/speed_table.py --mujoco` on {datetime.date.today().isoformat()}: "
             f"{platform.machine()}, {os.cpu_count()} cores, torch {_torch_version()}, mujoco {_mujoco_version()}; the "
             "Franka Panda, float64, rollout-steps per second over 1000 steps, 1 torch thread, each in its own "
             "process. Closed loop: PD+RNN under the case-2 faults carried over (benchmarks/bench_rollout.py); "
             "MuJoCo: implicitfast with the file's damping and limits.", "",
             "| B | closed loop, torch plant | closed loop, MuJoCo plant (1 / 2 MuJoCo threads) | "
             "plant alone, Eq. 11 in torch | plant alone, MuJoCo (1 / 2 threads) |", "|---|---|---|---|---|"]
    for B in batches:
        lines.append(f"| {B} | {fmt(rate(res['loop', 'torch', B]))} | {fmt(rate(res['loop', 'mujoco', 1, B]))} / "
                     f"{fmt(rate(res['loop', 'mujoco', 2, B]))} | {fmt(rate(res['plant', 'torch', B]))} | "
                     f"{fmt(rate(res['plant', 'mujoco', 1, B]))} / {fmt(rate(res['plant', 'mujoco', 2, B]))} |")
    return "\n".join(lines) + "\n"


def _mujoco_version() -> str:
    import mujoco

    return mujoco.__version__


def paste(text: str, out: Path, markers: tuple[str, str] = (BEGIN, END)) -> int:
    begin, end = markers
    readme = ROOT / "README.md"
    s = readme.read_text()
    if begin not in s or end not in s:
        raise SystemExit(f"README.md lacks the {begin} / {end} markers")
    head, rest = s.split(begin, 1)
    readme.write_text(head + begin + "\n" + text + end + rest.split(end, 1)[1])
    print(f"pasted into README.md (and {out.relative_to(ROOT)})")
    return 0


def read_measurements(*paths: Path) -> list[dict]:
    """The measurements in these files of --json lines (one JSON object a line; other lines,
    such as a header or a blank, skipped)."""
    import json

    return [json.loads(line) for path in paths for line in Path(path).read_text().splitlines()
            if line.startswith("{")]


def write_reference(name: str, text: str, records: list[dict] | None = None) -> Path:
    """Write outputs/reference/<name> (and, given the records, <stem>_measurements.jsonl beside it:
    one JSON object a line, what --from-json reads back); the path written."""
    import json

    out = ROOT / "outputs" / "reference" / name
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    if records is not None:
        out.with_name(f"{out.stem}_measurements.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return out


def _torch_version() -> str:
    import torch

    return torch.__version__


if __name__ == "__main__":
    sys.exit(main())
