"""The costs behind ``sim.compile=auto``: measure, fit, and compare the fit to each measurement.

    python benchmarks/auto_costs.py                        # measure (about 8 minutes on 2 cores) and fit
    python benchmarks/auto_costs.py --json > c.jsonl       # the measurements, one JSON object per line
    python benchmarks/auto_costs.py --from-json c1.jsonl c2.jsonl --write   # fit the runs' medians;
                                                           # outputs/reference/auto_costs.md

Measures bench_rollout.py's closed_loop (eager), closed_loop_compiled (the compiled step) and
closed_loop_scan (biped, paper case 2, PD+RNN, float64, 1000 steps, each in its own process,
inductor's cache as the machine has it: compile times are outputs/reference/compile_times.md's)
on one thread, and eager and the scan on two threads where threads pay (256 rollouts and up).
Fits the per-step model of rnnctl.sim.compiled (a + b B per mode on one thread, a per-rollout
cost past L2_BATCH, a + c b per chunk of b rollouts for the scan, one THREAD_GAIN), prints the
fitted constants beside the ones in the code, and tabulates the code's estimate
(``estimate_step_s``) against every measurement. Keep the machine otherwise idle.
"""
from __future__ import annotations

import argparse
import datetime
import json
import platform
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_rollout  # noqa: E402
from speed_table import _torch_version, read_measurements, write_reference  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ONE_THREAD = {"closed_loop": (1, 4, 16, 64, 256, 1024), "closed_loop_compiled": (1, 4, 16, 64, 256, 1024),
              "closed_loop_scan": (1, 4, 16, 64, 256, 1024), "closed_loop_replay": (1, 4, 16, 64, 256, 1024)}
TWO_THREADS = {"closed_loop": (256, 1024, 4096), "closed_loop_scan": (64, 256, 1024, 4096),
               "closed_loop_replay": (64, 256, 1024, 4096)}
# closed_loop_replay: bench_rollout.py's closed_loop_scan with --scan-replay (the scan replayed)
MODE = {"closed_loop": "eager", "closed_loop_compiled": "step", "closed_loop_scan": "scan",
        "closed_loop_replay": "replay"}
CHUNKED = ("closed_loop_scan", "closed_loop_replay")  # costs per chunk of the batch


def measure(a) -> list[dict]:
    records = []
    for threads, plan in ((1, ONE_THREAD), (2, TWO_THREADS)):
        for what, batches in plan.items():
            if a.what and what not in a.what:
                continue
            for B in batches:
                bench_rollout.SCAN_REPLAY = what == "closed_loop_replay"
                r = bench_rollout._run_isolated("closed_loop_scan" if what in CHUNKED else what, B, a.steps,
                                                "float64", threads, a.timeout)
                r["what"] = what
                print(json.dumps(r) if a.json else _line(r), flush=True)
                records.append(r)
    return records


def _line(r: dict) -> str:
    if "error" in r:
        return f"{r['what']:<22} B={r['batch']:<5}: error {r['error']}"
    return f"{r['what']:<22} B={r['batch']:<5} {r['threads']} thread(s): {step_us(r):,.1f} us a step"


def step_us(r: dict) -> float:
    return 1e6 * r["batch"] / r["rollout_steps_per_s"]


def _linear_fit(xs: list[float], ys: list[float]) -> tuple[float, float]:
    """Least squares y = a + b x."""
    n, mx, my = len(xs), statistics.fmean(xs), statistics.fmean(ys)
    sxx = sum((x - mx) ** 2 for x in xs)
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx if n > 1 and sxx else 0.0
    return my - b * mx, b


def medians(records: list[dict]) -> dict:
    """(what, B, threads) -> (median us a step over the runs, every run's us a step)."""
    runs: dict = {}
    planned = {(w, B, n) for n, plan in ((1, ONE_THREAD), (2, TWO_THREADS)) for w, bs in plan.items() for B in bs}
    for r in records:
        if "error" not in r and (r["what"], r["batch"], r["threads"]) in planned:
            runs.setdefault((r["what"], r["batch"], r["threads"]), []).append(step_us(r))
    return {k: (statistics.median(v), v) for k, v in runs.items()}


def fit(records: list[dict]) -> dict:
    """The model's constants from the measurements (seconds)."""
    from rnnctl.sim.compiled import L2_BATCH
    from rnnctl.sim.scan import SCAN_CHUNK, scan_chunk_size, scan_chunks
    from rnnctl.sim.threads import MIN_BATCH_FOR_THREADS

    med = medians(records)
    one = {(w, B): t * 1e-6 for (w, B, n), (t, _) in med.items() if n == 1}
    two = {(w, B): t * 1e-6 for (w, B, n), (t, _) in med.items() if n == 2}
    out = {}
    for what in ("closed_loop", "closed_loop_compiled"):
        pts = sorted((B, t) for (w, B), t in one.items() if w == what)
        if not pts:
            continue
        a, b = _linear_fit([B for B, _ in pts if B <= L2_BATCH], [t for B, t in pts if B <= L2_BATCH])
        past = [(t - a - b * L2_BATCH) / (B - L2_BATCH) for B, t in pts if B > L2_BATCH]
        out[MODE[what]] = (a, b, statistics.median(past) if past else None)
    for what in CHUNKED:
        chunks = [(scan_chunk_size(B, SCAN_CHUNK), t / scan_chunks(B, SCAN_CHUNK))
                  for (w, B), t in one.items() if w == what]
        if chunks:
            out[MODE[what]] = _linear_fit([s for s, _ in chunks], [t for _, t in chunks]) + (None,)
    # the pairs where sim.threads=auto takes two threads: the scan from two chunks, eager from
    # MIN_BATCH_FOR_THREADS rollouts
    # (the replay's pairs apart: rnnctl.sim.compiled's THREAD_GAIN is the eager step's and the scan's)
    for key, whats in (("thread_gain", ("closed_loop", "closed_loop_scan")), ("replay_thread_gain", ("closed_loop_replay",))):
        gains = [one[k] / t - 1.0 for k, t in two.items() if k in one and k[0] in whats and
                 (scan_chunks(k[1], SCAN_CHUNK, 2) >= 2 if k[0] in CHUNKED else k[1] >= MIN_BATCH_FOR_THREADS)]
        out[key] = statistics.median(gains) if gains else None
    return out


def markdown(records: list[dict], note: str | None = None) -> str:
    from rnnctl.sim import compiled

    f = fit(records)
    code = {"eager": (*compiled.EAGER_STEP_S, compiled.EAGER_STEP_S_PAST_L2),
            "step": (*compiled.COMPILED_STEP_S, compiled.COMPILED_STEP_S_PAST_L2),
            "scan": (*compiled.SCAN_STEP_S, compiled.SCAN_STEP_S_PAST_L2),
            "replay": (*compiled.REPLAY_STEP_S, compiled.SCAN_STEP_S_PAST_L2)}
    day = datetime.date.today().isoformat()
    lines = [f"Measured by `python benchmarks/auto_costs.py` on {day}: {platform.machine()}, "
             f"{bench_rollout.os.cpu_count()} cores, torch {_torch_version()}; biped, paper case 2, PD+RNN, float64, "
             "1000 steps, each run in its own process; the time per step after the compile, the median over "
             f"{max(len(v[1]) for v in medians(records).values())} run(s) of the measurements. The constants are "
             "`rnnctl.sim.compiled`'s (rounded from this fit); `sim.compile=auto` compiles where the estimated "
             f"saving is at least {compiled.AUTO_MARGIN:g} cold compiles (`choose_mode`).", "",
             *([note, ""] if note else []),
             "| mode | a (us a step) | b (us a rollout-step) | past L2 (us a rollout-step) | in the code |",
             "|---|---|---|---|---|"]
    for mode in ("eager", "step", "scan", "replay"):
        if mode not in f:
            continue
        a, b, past = f[mode]
        ca, cb, cp = code[mode]
        unit = " (per chunk)" if mode in ("scan", "replay") else ""
        lines.append(f"| {mode}{unit} | {a * 1e6:.1f} | {b * 1e6:.2f} | {'-' if past is None else f'{past * 1e6:.1f}'} | "
                     f"{ca * 1e6:g}, {cb * 1e6:g}, {cp * 1e6:g} |")
    tg, rg = f["thread_gain"], f["replay_thread_gain"]
    lines += ["", "The scan's cost past L2 (a chunk of more than L2_BATCH rollouts: sim.scan_chunk=0 or large) is not "
                  "measured here: outputs/reference/scan_chunks.md (the batch in one piece) gives it.", "",
              f"Two threads: {'-' if tg is None else f'{1 + tg:.2f}'} times one, median over the pairs below "
                  f"(THREAD_GAIN in the code: {compiled.THREAD_GAIN:g}, that is {1 + compiled.THREAD_GAIN:g} times); "
                  f"the replay's pairs: {'-' if rg is None else f'{1 + rg:.2f}'} times "
                  f"(REPLAY_THREAD_GAIN: {compiled.REPLAY_THREAD_GAIN:g}).", "",
              "| what | B | threads | measured us a step: median (each run) | estimated | estimate / median |",
              "|---|---|---|---|---|---|"]
    for (what, B, threads), (t, each) in medians(records).items():
        est = compiled.estimate_step_s(MODE[what], B, threads) * 1e6
        lines.append(f"| {what} | {B} | {threads} | {t:,.1f} ({', '.join(f'{x:,.0f}' for x in each)}) | {est:,.1f} | "
                     f"{est / t:.2f} |")
    failed = [r for r in records if "error" in r]
    if failed:
        lines += ["", "Failed: " + "; ".join(f"{r['what']} B={r['batch']}: {r['error']}" for r in failed)]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--timeout", type=float, default=900)
    p.add_argument("--json", action="store_true", help="print the measurements as JSON lines")
    p.add_argument("--what", nargs="+", choices=list(MODE), help="measure only these rows (default: all)")
    p.add_argument("--from-json", type=Path, nargs="+", help="fit these measurements (one or more runs' files; "
                   "the median over the runs) instead of measuring")
    p.add_argument("--note", help="a paragraph for the table's head (where and when the measurements were made)")
    p.add_argument("--write", action="store_true",
                   help="write outputs/reference/auto_costs.md (and the measurements beside it)")
    a = p.parse_args(argv)
    if a.from_json:
        records = read_measurements(*a.from_json)
    else:
        records = measure(a)
    if a.json:
        return 0
    text = markdown(records, a.note)
    print(text)
    if a.write:
        out = write_reference("auto_costs.md", text, records)
        print(f"wrote {out.relative_to(ROOT)} and the measurements beside it")
    return 0


if __name__ == "__main__":
    sys.exit(main())
