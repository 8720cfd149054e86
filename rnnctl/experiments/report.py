"""Gather a sweep's results into CSV files and one plot.

    python -m rnnctl.report outputs/multirun/2026-12-12/10-00-00 [--out DIR]

Every ``metrics.json`` below the directory (one per Hydra job, several rollouts each) becomes
rows of ``report.csv`` (one per rollout). A group is every rollout that shares every setting
but the seed: the settings that vary across the jobs (any key of their ``config.yaml``, found
by comparing them: ``controller.omega_n``, ``rnn.rate_scale``, ...) are the report's axes, a
column each in both CSV files, beside the in-batch ones (controller, beta, law, rate_scale,
faults). ``report_groups.csv`` has one row per group with the MSE's median, p10, p90 and the
failures; ``report.png`` plots the median MSE against beta with its p10-p90 band for PD+RNN,
one line per combination of the axes and the fault setting, PD's median dashed.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

from ..sim.metrics import fault_key, group_summary

# Settings that do not change a result (a job's seed is what a group pools over).
NOT_AXES = {"seed", "resume", "overwrite", "sim.progress", "sim.checkpoint_every", "sim.threads", "experiment.plots",
            "sweep.seeds", "experiment.name", "faults.name"}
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


def _settings(job_dir: Path) -> dict:
    """The job's resolved config (its config.yaml) as dotted keys; lists and dicts as JSON."""
    f = job_dir / "config.yaml"
    if not f.is_file():
        return {}
    import yaml

    out = {}

    def walk(node, prefix):
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{prefix}{k}.")
        else:
            out[prefix[:-1]] = json.dumps(node, sort_keys=True) if isinstance(node, list) else node

    walk(yaml.safe_load(f.read_text()) or {}, "")
    return out


def find_axes(settings: list[dict]) -> list[str]:
    """The settings whose values differ between jobs (NOT_AXES aside), in a stable order."""
    keys = sorted({k for s in settings for k in s})
    return [k for k in keys if k not in NOT_AXES and not k.startswith("hydra")
            and len({json.dumps(s.get(k), sort_keys=True) for s in settings}) > 1]


def load(sweep_dir: Path) -> tuple[list[tuple[str, str, dict]], list[str]]:
    """(job, overrides, rollout row) for every rollout of every job under sweep_dir, each row
    with the job's values of the axes; and the axes."""
    jobs = []
    for mf in sorted(sweep_dir.rglob("metrics.json")):
        try:
            data = json.loads(mf.read_text())
        except json.JSONDecodeError as err:
            print(f"rnnctl.report: skipping unreadable {mf}: {err}", file=sys.stderr)
            continue
        jobs.append((mf.parent, data))
    settings = [_settings(d) for d, _ in jobs]
    axes = find_axes(settings)
    out = []
    for (d, data), st in zip(jobs, settings):
        job = d.relative_to(sweep_dir).as_posix() or "."
        ov = _overrides(d)
        out += [(job, ov, {**r, **{a: _applies(a, r, st) for a in axes}}) for r in data.get("rollouts", [])]
    return out, axes


def _applies(axis: str, row: dict, settings: dict):
    """The job's value of an axis for this rollout; None where it does not apply (the network's
    settings, rnn.*, to a PD rollout: PD rollouts of jobs that differ only there are one group)."""
    return None if row.get("controller") == "pd" and axis.startswith("rnn.") else settings.get(axis)


def gather(sweep_dir: Path) -> tuple[list[dict], list[str]]:
    """One flat row per rollout of every job under sweep_dir (the columns of report.csv), and the axes."""
    rows = []
    raw, axes = load(sweep_dir)
    for job, ov, r in raw:
        rows.append({
            "job": job, "overrides": ov, **{a: r[a] for a in axes},
            **{k: r.get(k) for k in FIELDS if k in r and k not in ("faults",)},
            "failed": r.get("failed", r["diverged"]), "failure": r.get("failure"),
            "recovery_time": json.dumps(r["recovery_time"]),
            "segments_mse": json.dumps([s["mse"] for s in r["segments"]]),
            "faults": json.dumps(r["faults"]),
        })
    return rows, axes


def write_csv(rows: list[dict], path: Path, fields: list[str] = FIELDS) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r.get(k) is None else (json.dumps(r[k]) if k == "faults" and not isinstance(r[k], str)
                                                          else r[k]) for k in fields})


def axes_label(g: dict, axes: list[str]) -> str:
    """'omega_n=10 rate_scale=2' for a group's values of the axes (last key part only), less
    those that do not apply to it (None) and those its own columns show already (rnn.beta)."""
    out = []
    for a in axes:
        short, v = a.rsplit(".", 1)[-1], g.get(a)
        if v is None or (short in g and g[short] is not None and str(g[short]) == str(v)):
            continue
        out.append(f"{short}={v}")
    return " ".join(out)


def plot(groups: list[dict], path: Path, n_rollouts: int, axes: list[str] = ()) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = defaultdict(list)  # one line per combination of the axes and the fault setting
    for g in groups:
        lines[(axes_label(g, list(axes)), fault_key(g["faults"]))].append(g)
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for gi, ((setting, faults), gs) in enumerate(sorted(lines.items())):
        name = ", ".join(f"{f['type']}" + (f"@{f['onset']:g}s" if "onset" in f else "") for f in json.loads(faults)) \
            or "no faults"
        name = f"{setting}: {name}" if setting else name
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
    p = argparse.ArgumentParser(prog="python -m rnnctl.report", description=__doc__.split("\n\n")[0])
    p.add_argument("sweep_dir", type=Path, help="a Hydra run or multirun directory")
    p.add_argument("--out", type=Path, default=None, help="where to write the report (default: sweep_dir)")
    a = p.parse_args(argv)
    if not a.sweep_dir.is_dir():
        p.error(f"{a.sweep_dir} is not a directory")
    raw, axes = load(a.sweep_dir)
    if not raw:
        p.error(f"no metrics.json found under {a.sweep_dir}; point it at a train_sim.py run or multirun directory")
    rows, _ = gather(a.sweep_dir)
    groups = group_summary([r for _, _, r in raw], axes=tuple(axes))
    out = a.out or a.sweep_dir
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / "report.csv", FIELDS[:2] + axes + FIELDS[2:])
    write_csv(groups, out / "report_groups.csv", axes + GROUP_FIELDS)
    plot(groups, out / "report.png", len(rows), axes)
    jobs = len({r["job"] for r in rows})
    print(f"rnnctl.report: {len(rows)} rollouts from {jobs} job(s) in {len(groups)} group(s)"
          + (f"; the jobs differ in {', '.join(axes)}" if axes else ""))
    for g in groups:
        beta = "" if g["beta"] is None else f" beta={g['beta']:g}"
        setting = axes_label(g, axes)
        print(f"  {g['controller']}{beta}{' ' + setting if setting else ''}: n={g['n']}, MSE median {_fmt(g['mse_median'])} "
              f"[{_fmt(g['mse_p10'])}, {_fmt(g['mse_p90'])}], failed {g['n_failed']}/{g['n']}")
    print(f"-> {out / 'report.csv'}, {out / 'report_groups.csv'}, {out / 'report.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
