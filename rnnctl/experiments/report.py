"""Gather a sweep's results into CSV files and one plot.

    python -m rnnctl.report outputs/multirun/2026-12-12/10-00-00 [--out DIR]

Every ``metrics.json`` below the directory (one per Hydra job, several rollouts each) becomes
rows of ``report.csv`` (one per rollout); ``report_groups.csv`` has one row per group of
rollouts that differ only by seed, across jobs (controller, beta, law, rate_scale, faults),
with the MSE's median, p10, p90 and the failures; ``report.png`` plots, per fault setting, the
median MSE against beta with its p10-p90 band for PD+RNN and PD's median as a dashed line.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

from ..sim.metrics import fault_key, group_summary

FIELDS = ["job", "overrides", "label", "controller", "beta", "law", "rate_scale", "seed", "diverged",
          "diverged_step", "failed", "failure", "mse", "mse_first20", "max_abs_error", "guard_count",
          "recovery_time", "segments_mse", "faults"]
GROUP_FIELDS = ["controller", "beta", "law", "rate_scale", "n", "mse_median", "mse_p10", "mse_p90", "mse_worst",
                "mse_first20_median", "n_diverged", "n_failed", "failure_rate", "cvar90_mse", "faults"]


def _overrides(job_dir: Path) -> str:
    f = job_dir / ".hydra" / "overrides.yaml"
    if not f.is_file():
        return ""
    lines = [l.strip()[2:] for l in f.read_text().splitlines() if l.strip().startswith("- ")]
    return " ".join(lines)


def load(sweep_dir: Path) -> list[tuple[str, str, dict]]:
    """(job, overrides, rollout row) for every rollout of every job under sweep_dir."""
    out = []
    for mf in sorted(sweep_dir.rglob("metrics.json")):
        try:
            data = json.loads(mf.read_text())
        except json.JSONDecodeError as err:
            print(f"rnnctl.report: skipping unreadable {mf}: {err}", file=sys.stderr)
            continue
        job = mf.parent.relative_to(sweep_dir).as_posix() or "."
        ov = _overrides(mf.parent)
        out += [(job, ov, r) for r in data.get("rollouts", [])]
    return out


def gather(sweep_dir: Path) -> list[dict]:
    """One flat row per rollout of every job under sweep_dir (the columns of report.csv)."""
    rows = []
    for job, ov, r in load(sweep_dir):
        rows.append({
            "job": job, "overrides": ov, **{k: r.get(k) for k in FIELDS if k in r and k not in ("faults",)},
            "failed": r.get("failed", r["diverged"]), "failure": r.get("failure"),
            "recovery_time": json.dumps(r["recovery_time"]),
            "segments_mse": json.dumps([s["mse"] for s in r["segments"]]),
            "faults": json.dumps(r["faults"]),
        })
    return rows


def write_csv(rows: list[dict], path: Path, fields: list[str] = FIELDS) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r.get(k) is None else (json.dumps(r[k]) if k == "faults" and not isinstance(r[k], str)
                                                          else r[k]) for k in fields})


def plot(groups: list[dict], path: Path, n_rollouts: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_faults = defaultdict(list)
    for g in groups:
        by_faults[fault_key(g["faults"])].append(g)
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for gi, (faults, gs) in enumerate(sorted(by_faults.items())):
        name = ", ".join(f"{f['type']}" + (f"@{f['onset']:g}s" if "onset" in f else "") for f in json.loads(faults)) \
            or "no faults"
        color = f"C{gi % 10}"
        rnn = sorted((g for g in gs if g["controller"] == "pd_rnn"), key=lambda g: (g["beta"], str(g["law"])))
        ok = [g for g in rnn if g["mse_median"] is not None]
        if ok:
            bs = [g["beta"] for g in ok]
            ax.fill_between(bs, [g["mse_p10"] for g in ok], [g["mse_p90"] for g in ok], color=color, alpha=0.2, lw=0)
            ax.plot(bs, [g["mse_median"] for g in ok], "o-", color=color, label=f"PD+RNN: {name} (median, p10-p90)")
            for g in ok:
                if g["n_failed"]:
                    ax.annotate(f"{g['n_failed']}/{g['n']}", (g["beta"], g["mse_median"]), textcoords="offset points",
                                xytext=(3, 5), fontsize=7, color=color)
        for g in rnn:
            if g["mse_median"] is None:
                ax.plot([g["beta"]], [ax.get_ylim()[1] if ok else 1.0], "x", color=color)
        pd = [g for g in gs if g["controller"] == "pd" and g["mse_median"] is not None]
        if pd:
            ax.axhline(pd[0]["mse_median"], color=color, ls="--", lw=1, label=f"PD: {name}")
    ax.set_yscale("log")
    ax.set_xlabel("beta")
    ax.set_ylabel("tracking MSE over the run (rad^2)")
    ax.set_title(f"{n_rollouts} rollouts (n/N: failed; x: all diverged)", fontsize=10)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.2e}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rnnctl.experiments.report", description=__doc__.split("\n\n")[0])
    p.add_argument("sweep_dir", type=Path, help="a Hydra run or multirun directory")
    p.add_argument("--out", type=Path, default=None, help="where to write the report (default: sweep_dir)")
    a = p.parse_args(argv)
    if not a.sweep_dir.is_dir():
        p.error(f"{a.sweep_dir} is not a directory")
    raw = load(a.sweep_dir)
    if not raw:
        p.error(f"no metrics.json found under {a.sweep_dir}; point it at a train_sim.py run or multirun directory")
    rows = gather(a.sweep_dir)
    groups = group_summary([r for _, _, r in raw])
    out = a.out or a.sweep_dir
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / "report.csv")
    write_csv(groups, out / "report_groups.csv", GROUP_FIELDS)
    plot(groups, out / "report.png", len(rows))
    jobs = len({r["job"] for r in rows})
    print(f"rnnctl.report: {len(rows)} rollouts from {jobs} job(s) in {len(groups)} group(s)")
    for g in groups:
        beta = "" if g["beta"] is None else f" beta={g['beta']:g}"
        print(f"  {g['controller']}{beta}: n={g['n']}, MSE median {_fmt(g['mse_median'])} "
              f"[{_fmt(g['mse_p10'])}, {_fmt(g['mse_p90'])}], failed {g['n_failed']}/{g['n']}")
    print(f"-> {out / 'report.csv'}, {out / 'report_groups.csv'}, {out / 'report.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
