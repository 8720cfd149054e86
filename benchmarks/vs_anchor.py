"""rnnctl's closed loop side by side with the JAX/XLA anchor, alternating, on this machine.

    source ../shared/anchor/jax/env.sh                  # once: a jax venv, $ANCHOR_PY
    python benchmarks/vs_anchor.py                      # B = 1, 16, 1024 float64 and 1024 float32
    python benchmarks/vs_anchor.py --batch 16 --dtype float64 --rounds 3 --json
    python benchmarks/vs_anchor.py --replay             # also the scan replayed from fixed buffers (sim.scan_replay)
    python benchmarks/vs_anchor.py --json > m.jsonl; python benchmarks/vs_anchor.py --from-json m.jsonl --paste
    python benchmarks/vs_anchor.py --from-json m1.jsonl m2.jsonl --paste   # two runs' rounds, medians over both

The anchor (``../shared/anchor/jax/``, an independent JAX program of exactly the loop that
bench_rollout.py times as ``closed_loop``; not part of rnnctl, never imported) runs through its
own ``bench.py`` in its own venv. For each (dtype, B), round by round, this script runs the
anchor and then each rnnctl row (eager on 1 and 2 torch threads, compiled step on 1, compiled scan on 1 and
2), every one in
a fresh process, so that the two see the same machine at nearly the same time; it prints each
measurement and then, per (dtype, B), the median over rounds of the anchor, of rnnctl's best
row, and their ratio (rnnctl / anchor: 1.0 or more is at or above the anchor). Rates are
rollout-steps per second over ``--steps`` steps, compile times excluded from both, each the
best of ``--repeats`` runs after a warm-up run in its process (default 3, the anchor's own
method; rnnctl's compiled rows rate each run over its steps after the first, which compiles or
loads the program). Keep the machine otherwise idle.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_rollout  # noqa: E402
from bench_rollout import _run_isolated  # noqa: E402
from speed_table import _torch_version, paste, read_measurements  # noqa: E402

import torch  # noqa: E402

from rnnctl.sim.scan import default_chunk, scan_chunks  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_ANCHOR = ROOT.parent / "shared" / "anchor" / "jax"
CASES = (("float64", 1), ("float64", 16), ("float64", 1024), ("float32", 1024))
# rnnctl's rows: (bench_rollout kind, torch threads); two eager threads only pay from B = 256
# (rnnctl/sim/threads.py), the compiled step only up to B of about 64 (rnnctl/sim/compiled.py).
BEGIN, END = "<!-- anchor:begin -->", "<!-- anchor:end -->"
# The scan on two threads takes its chunks over both cores (rnnctl/sim/scan.py): measured only
# where the batch has two chunks or more.
ROWS = (("closed_loop", 1), ("closed_loop", 2), ("closed_loop_compiled", 1), ("closed_loop_scan", 1),
        ("closed_loop_scan", 2))
# ... and the scan replayed from fixed buffers (bench_rollout.py --scan-replay: rnnctl.sim.replay)
REPLAY_ROWS = (("closed_loop_scan", 1), ("closed_loop_scan", 2))


def anchor_python() -> str:
    py = os.environ.get("ANCHOR_PY") or str(Path.home() / ".cache" / "rnnctl-jax-anchor" / "bin" / "python")
    if not Path(py).is_file():
        raise SystemExit("no anchor python: run `source ../shared/anchor/jax/env.sh` first (it builds the jax venv "
                         "and sets $ANCHOR_PY)")
    return py


def run_anchor(py: str, anchor_dir: Path, B: int, dtype: str, steps: int, timeout: float, repeats: int = 3) -> dict:
    cmd = [py, str(anchor_dir / "bench.py"), "--batch", str(B), "--dtype", dtype, "--steps", str(steps),
           "--repeats", str(repeats)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    lines = [ln for ln in p.stdout.splitlines() if ln.strip().startswith("{")]
    if p.returncode != 0 or not lines:
        return {"what": "anchor", "batch": B, "dtype": dtype, "error": (p.stderr.strip().splitlines() or ["?"])[-1]}
    r = json.loads(lines[-1])
    r["what"] = "anchor"
    return r


def measure(cases, a, py) -> list[dict]:
    """Every measurement, anchor and rnnctl alternating, round by round."""
    records = []
    for dtype, B in cases:
        for rnd in range(a.rounds):
            r = run_anchor(py, a.anchor_dir, B, dtype, a.steps, a.timeout, a.repeats)
            r["round"] = rnd
            _show(r, a.json)
            records.append(r)
            rows = [(what, threads, False) for what, threads in ROWS] + \
                [(what, threads, True) for what, threads in (REPLAY_ROWS if a.replay else ())]
            for what, threads, replay in rows:
                chunk = default_chunk(getattr(torch, dtype))
                if what == "closed_loop_scan" and threads > 1 and scan_chunks(B, chunk, 2) < 2:
                    continue
                bench_rollout.SCAN_REPLAY = replay  # (passed on to the worker)
                try:
                    r = _run_isolated(what, B, a.steps, dtype, threads, a.timeout)
                finally:
                    bench_rollout.SCAN_REPLAY = False
                r.update(rnnctl_threads=threads, round=rnd, scan_replay=replay)
                _show(r, a.json)
                records.append(r)
    return records


def read_runs(paths: list[Path]) -> list[dict]:
    """The measurements of --json runs, one file a run (its summary lines left out); each run
    numbers its rounds from 0, so a later file's rounds follow the earlier files' (a round's
    number is what summarize counts)."""
    records, first = [], 0
    for path in paths:
        run = [r for r in read_measurements(path) if "summary" not in r]
        for r in run:
            r["round"] = first + r.get("round", 0)
        first = 1 + max((r["round"] for r in run), default=first - 1)
        records += run
    return records


def summarize(records: list[dict]) -> list[dict]:
    """Per (dtype, B): medians over rounds of the anchor and of each rnnctl row, and the ratios
    of rnnctl's best row without the scan ("before") and with it ("now") to the anchor."""
    out = []
    for dtype, B in dict.fromkeys((r["dtype"], r["batch"]) for r in records):
        mine = [r for r in records if r["dtype"] == dtype and r["batch"] == B and "error" not in r]

        def med(what, threads=None, replay=False):
            xs = [r["rollout_steps_per_s"] for r in mine if r["what"] == what
                  and (threads is None or r.get("rnnctl_threads") == threads) and bool(r.get("scan_replay")) == replay]
            return statistics.median(xs) if xs else None

        def comp(what, replay=False):
            xs = [r["compile_s"] for r in mine if r["what"] == what and r.get("compile_s") is not None
                  and bool(r.get("scan_replay")) == replay]
            return statistics.median(xs) if xs else None

        row = {"dtype": dtype, "batch": B, "anchor": med("anchor"), "eager_1": med("closed_loop", 1),
               "eager_2": med("closed_loop", 2), "compiled": med("closed_loop_compiled"),
               "scan": med("closed_loop_scan", 1), "scan_2": med("closed_loop_scan", 2),
               "replay": med("closed_loop_scan", 1, True), "replay_2": med("closed_loop_scan", 2, True),
               "compiled_s": comp("closed_loop_compiled"), "scan_s": comp("closed_loop_scan"),
               "replay_s": comp("closed_loop_scan", True),
               "rounds": len({r.get("round") for r in mine})}
        # "before": the best row without the scan (eager or the compiled step); "now": the best.
        # (a round cut short, or a row that failed, leaves some rows out: None, not a crash)
        before = max((x for x in (row["eager_1"], row["eager_2"], row["compiled"]) if x is not None), default=None)
        now = max((x for x in (before, row["scan"], row["scan_2"], row["replay"], row["replay_2"]) if x is not None),
                  default=None)
        row.update(before=before, now=now,
                   ratio_before=before / row["anchor"] if row["anchor"] and before is not None else None,
                   ratio_now=now / row["anchor"] if row["anchor"] and now is not None else None)
        out.append(row)
    return out


def markdown(rows: list[dict], steps: int, repeats: int = 1) -> str:
    def f(x):
        return "-" if x is None else f"{x:,.0f}"

    lines = [f"Measured by `python benchmarks/vs_anchor.py` on {datetime.date.today().isoformat()}: "
             f"{platform.machine()}, {os.cpu_count()} cores, torch {_torch_version()}; paper case 2, PD+RNN on every "
             f"rollout, {steps} steps, rollout-steps/s (compile times excluded), each measurement in its own process, "
             f"the anchor and rnnctl alternating, the median of {max(r['rounds'] for r in rows) if rows else 0} "
             "round(s); rnnctl's rows on the torch threads shown, "
             + (f"each the best of {repeats} runs after a warm-up run in its process, as the anchor's; "
                if repeats > 1 else "one run each (the anchor: the best of 3 after a warm-up); ")
             + "the anchor as its "
             "bench.py runs it (one device per core, chunks of 16/32 rollouts). The scan cuts a batch into equal "
             f"chunks of at most {default_chunk(torch.float64)} rollouts in float64 and "
             f"{default_chunk(torch.float32)} in float32 "
             "(rnnctl.sim.scan.default_chunk), and on 2 threads a batch of one such chunk into two "
             "(down to SCAN_SPLIT_MIN rollouts each); the threads take the chunks in turn (only where there are two "
             "or more). Compile s: the compiled step's first "
             "step, the scan's first block of 100 steps (inductor's cache warm where the configuration ran before).",
             "",
             "| dtype | B | XLA anchor | eager, 1 thread | eager, 2 threads | compiled step, 1 thread (compile s) | "
             "compiled scan, 1 thread (compile s) | compiled scan, 2 threads | replayed scan, 1 thread (compile s) | "
             "replayed scan, 2 threads | best without the scan / anchor | best / anchor |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cs = f" ({r['compiled_s']:.0f})" if r["compiled_s"] is not None else ""
        ss = f" ({r['scan_s']:.0f})" if r["scan_s"] is not None else ""
        rs = f" ({r['replay_s']:.0f})" if r.get("replay_s") is not None else ""
        lines.append(f"| {r['dtype']} | {r['batch']} | {f(r['anchor'])} | {f(r['eager_1'])} | {f(r['eager_2'])} | "
                     f"{f(r['compiled'])}{cs} | {f(r['scan'])}{ss} | {f(r.get('scan_2'))} | {f(r.get('replay'))}{rs} | "
                     f"{f(r.get('replay_2'))} | {r['ratio_before']:.2f}x | "
                     f"{r['ratio_now']:.2f}x |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, nargs="+", help="batch sizes (default: the issue's cases)")
    ap.add_argument("--dtype", nargs="+", choices=("float64", "float32"), help="dtypes (default: the issue's cases)")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=1, help="alternations of anchor and rnnctl per case")
    ap.add_argument("--repeats", type=int, default=3,
                    help="timed runs per measurement after a warm-up, the best taken, for the anchor and rnnctl alike "
                         "(default 3, the anchor's bench.py default)")
    ap.add_argument("--anchor-dir", type=Path, default=DEFAULT_ANCHOR)
    ap.add_argument("--replay", action="store_true",
                    help="also the scan replayed from fixed buffers (bench_rollout.py --scan-replay) on 1 and 2 threads")
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per measurement")
    ap.add_argument("--json", action="store_true", help="one JSON object per measurement and per summary line")
    ap.add_argument("--from-json", type=Path, nargs="+",
                    help="summarize the measurements of earlier --json runs instead (several files: their rounds "
                         "counted apart, the medians over all)")
    ap.add_argument("--paste", action="store_true", help="write outputs/reference/vs_anchor.md and paste it into "
                    "README.md between the anchor markers")
    a = ap.parse_args(argv)
    if a.repeats < 1:
        ap.error("--repeats must be a positive integer")
    missing = [str(f) for f in a.from_json or () if not f.is_file()]
    if missing:
        ap.error(f"--from-json: no such file {', '.join(missing)} (the output of an earlier run with --json)")
    bench_rollout.REPEATS = a.repeats  # passed on to each rnnctl worker
    if a.from_json:
        records = read_runs(a.from_json)
    else:
        if not (a.anchor_dir / "bench.py").is_file():
            raise SystemExit(f"no anchor at {a.anchor_dir} (its bench.py); pass --anchor-dir")
        py = anchor_python()
        cases = [(d, B) for d in (a.dtype or ("float64", "float32")) for B in (a.batch or (1, 16, 1024))]
        if not (a.batch or a.dtype):
            cases = list(CASES)
        print(f"# {platform.machine()}, {os.cpu_count()} cores; {a.steps} steps; rollout-steps/s (higher is better); "
              "rnnctl rows each in a fresh process with the torch threads shown; the anchor as its bench.py runs it",
              flush=True)
        records = measure(cases, a, py)
    rows = summarize(records)
    print("", flush=True)
    print(f"{'dtype':<8} {'B':>6} {'anchor':>10} {'best before':>12} {'now':>10} {'before':>7} {'now':>7}")
    for row in rows:
        if a.json:
            print(json.dumps({"summary": row}))
        def f(x, fmt):  # (a row left out: "-")
            return "-" if x is None else format(x, fmt)

        print(f"{row['dtype']:<8} {row['batch']:>6} {f(row['anchor'], ',.0f'):>10} {f(row['before'], ',.0f'):>12} "
              f"{f(row['now'], ',.0f'):>10} {f(row['ratio_before'], '.2f'):>6}x {f(row['ratio_now'], '.2f'):>6}x",
              flush=True)
    if a.paste:
        steps = next((r["steps"] for r in records if "steps" in r), a.steps)
        repeats = max([r.get("repeats") or 1 for r in records if r.get("what") != "anchor"] or [1])
        text = markdown(rows, steps, repeats)
        out = ROOT / "outputs" / "reference" / "vs_anchor.md"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        return paste(text, out, (BEGIN, END))
    return 0


def _show(r: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(r), flush=True)
        return
    name = r["what"] + (f" ({r.get('rnnctl_threads')} thread(s))" if "rnnctl_threads" in r else "")
    if "error" in r:
        print(f"  {name:<32} {r['dtype']} B={r['batch']:<5} failed: {r['error']}", flush=True)
        return
    extra = f" compile {r['compile_s']:.1f} s" if r.get("compile_s") is not None else ""
    print(f"  {name:<32} {r['dtype']} B={r['batch']:<5} {r['rollout_steps_per_s']:>10,.0f}/s{extra}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
