"""Gather a sweep's results into one CSV and one plot.

    python -m rnnctl.report outputs/multirun/2026-12-12/10-00-00 [--out DIR]

Every ``metrics.json`` below the directory (one per Hydra job, several rollouts each) becomes
rows of ``report.csv``; ``report.png`` plots the MSE against beta per fault setting, PD+RNN as
points and lines, PD as dashed horizontal lines.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

FIELDS = ["job", "overrides", "label", "controller", "beta", "seed", "diverged", "diverged_step", "mse",
          "mse_first20", "guard_count", "recovery_time", "segments_mse", "faults"]


def _overrides(job_dir: Path) -> str:
    f = job_dir / ".hydra" / "overrides.yaml"
    if not f.is_file():
        return ""
    lines = [l.strip()[2:] for l in f.read_text().splitlines() if l.strip().startswith("- ")]
    return " ".join(lines)


def gather(sweep_dir: Path) -> list[dict]:
    """One row per rollout of every job under sweep_dir."""
    rows = []
    for mf in sorted(sweep_dir.rglob("metrics.json")):
        try:
            data = json.loads(mf.read_text())
        except json.JSONDecodeError as err:
            print(f"rnnctl.report: skipping unreadable {mf}: {err}", file=sys.stderr)
            continue
        job = mf.parent.relative_to(sweep_dir).as_posix() or "."
        ov = _overrides(mf.parent)
        for r in data.get("rollouts", []):
            rows.append({
                "job": job, "overrides": ov, "label": r["label"], "controller": r["controller"],
                "beta": r["beta"], "seed": r["seed"], "diverged": r["diverged"], "diverged_step": r["diverged_step"],
                "mse": r["mse"], "mse_first20": r["mse_first20"], "guard_count": r["guard_count"],
                "recovery_time": json.dumps(r["recovery_time"]),
                "segments_mse": json.dumps([s["mse"] for s in r["segments"]]),
                "faults": json.dumps(r["faults"]),
            })
    return rows


def write_csv(rows: list[dict], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r[k] is None else r[k] for k in FIELDS})


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = defaultdict(list)
    for r in rows:
        groups[r["faults"]].append(r)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for gi, (faults, rs) in enumerate(sorted(groups.items())):
        name = ", ".join(f"{f['type']}" + (f"@{f['onset']:g}s" if "onset" in f else "") for f in json.loads(faults)) or "no faults"
        color = f"C{gi % 10}"
        pts = sorted((r["beta"], r["mse"]) for r in rs if r["controller"] == "pd_rnn" and r["mse"] is not None)
        if pts:
            by_beta = defaultdict(list)
            for b, m in pts:
                by_beta[b].append(m)
            bs = sorted(by_beta)
            ax.plot(bs, [sum(by_beta[b]) / len(by_beta[b]) for b in bs], "o-", color=color, label=f"PD+RNN: {name}")
        div = [r["beta"] for r in rs if r["controller"] == "pd_rnn" and r["diverged"]]
        for b in div:
            ax.plot([b], [ax.get_ylim()[1] if pts else 1.0], "x", color=color)
        pd = [r["mse"] for r in rs if r["controller"] == "pd" and r["mse"] is not None]
        if pd:
            ax.axhline(sum(pd) / len(pd), color=color, ls="--", lw=1, label=f"PD: {name}")
    ax.set_yscale("log")
    ax.set_xlabel("beta")
    ax.set_ylabel("tracking MSE over the run (rad^2)")
    ax.set_title(f"{len(rows)} rollouts (x: diverged)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rnnctl.report", description=__doc__.split("\n\n")[0])
    p.add_argument("sweep_dir", type=Path, help="a Hydra run or multirun directory")
    p.add_argument("--out", type=Path, default=None, help="where to write report.csv and report.png (default: sweep_dir)")
    a = p.parse_args(argv)
    if not a.sweep_dir.is_dir():
        p.error(f"{a.sweep_dir} is not a directory")
    rows = gather(a.sweep_dir)
    if not rows:
        p.error(f"no metrics.json found under {a.sweep_dir}; point it at a train_sim.py run or multirun directory")
    out = a.out or a.sweep_dir
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / "report.csv")
    plot(rows, out / "report.png")
    jobs = len({r["job"] for r in rows})
    print(f"rnnctl.report: {len(rows)} rollouts from {jobs} job(s) -> {out / 'report.csv'}, {out / 'report.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
