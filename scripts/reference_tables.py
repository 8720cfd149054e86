"""Re-measure every claim of the README over seeds and write the tables into it.

    python scripts/reference_tables.py            # all jobs (a few minutes on 2 cores)
    python scripts/reference_tables.py --tables   # only rebuild the tables from existing runs

Each job is one ``python train_sim.py ...`` command (printed, so any number can be reproduced
by hand) run into ``outputs/reference/<job>/``; the PD+RNN settings run 32 weight seeds each
(the experiments' default). The tables (median [p10, p90] over the seeds of the rollouts that
did not diverge, and failures n/N) go to ``outputs/reference/tables.md`` and replace the block
between the ``reference:begin`` and ``reference:end`` markers of README.md;
``outputs/reference/fig11_readings.png`` shows Fig. 11 under both readings of Eq. 23.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "outputs" / "reference"
NOPLOT = ["experiment.plots=false"]

# name -> overrides of train_sim.py
JOBS: dict[str, list[str]] = {
    "paper_case2": [],  # the default run: its wall time is the README's
    "paper_case1": ["experiment=paper_case1"],
    "beta_sweep": ["experiment=beta_sweep"],
    "beta_sweep_c1": ["experiment=beta_sweep", "rnn.rate_scale=1.0"],
    "law_conic": ["sweep.beta=[0.5,0.8]", *NOPLOT],
    "law_nlms": ["sweep.beta=[0.5,0.8]", "rnn=nlms", *NOPLOT],
    "law_fixed": ["sweep.beta=[0.5,0.8]", "rnn.law=fixed", *NOPLOT],
    "law_truncated": ["sweep.beta=[0.5,0.8]", "rnn.truncate=true", *NOPLOT],
    "omega10": ["controller.omega_n=10", *NOPLOT],
    "omega40": ["controller.omega_n=40", *NOPLOT],
    **{f"bracket{b}": [f"rnn.bracket_max={b}", *NOPLOT] for b in ("1.0", "1.2", "1.5", "2.0")},
    "float32": ["sim.dtype=float32", *NOPLOT],
    "paper_init": ["experiment=beta_sweep", "rnn.init=paper", "sim.steps=200", *NOPLOT],
    # The compiled step against the eager one, angles recorded in float64: where they agree to
    # rounding (beta = 0.5, 200 steps) and where the chaotic regime (c beta = 1.6) amplifies it.
    **{f"{mode}_b{b}": ["sweep.beta=[" + b + "]", f"sim.compile={mode == 'compiled'}", "sim.record_dtype=float64",
                        f"sim.steps={steps}", "sweep.seeds=8", *NOPLOT]
       for mode in ("eager", "compiled") for b, steps in (("0.5", 200), ("0.8", 1000))},
    "arm_case2": ["experiment=arm_case2"],  # the Franka Panda (robots beyond the paper)
    "arm_case2_nlms": ["experiment=arm_case2", "rnn=nlms", *NOPLOT],
    # MuJoCo as the true robot (sim-to-sim): its damping, armature, integrator and limits
    "arm_sim2sim": ["experiment=arm_sim2sim"],
    "arm_sim2sim_nlms": ["experiment=arm_sim2sim", "rnn=nlms", *NOPLOT],
    "arm_sim2sim_nofaults": ["experiment=arm_sim2sim", "faults=none", *NOPLOT],  # the mismatch alone
    # plant.exact=true against the torch plant with the same damping, angles in float64
    **{f"exact_{p}": ["experiment=arm_case2", "robot.damping=true", "sweep.seeds=4", "sim.record_dtype=float64",
                      *(["plant=mujoco", "plant.exact=true"] if p == "mujoco" else []), *NOPLOT]
       for p in ("torch", "mujoco")},
}


def time_default_run(n: int = 3) -> list[float]:
    """Wall times (s) of n plain ``python train_sim.py`` runs, each into a fresh temporary dir."""
    import tempfile

    env = dict(os.environ, MPLBACKEND="Agg")
    out = []
    for _ in range(n):
        with tempfile.TemporaryDirectory() as d:
            t = time.perf_counter()
            p = subprocess.run([sys.executable, "train_sim.py", f"hydra.run.dir={d}/run", "sim.progress=false"],
                               cwd=ROOT, env=env, capture_output=True, text=True)
            out.append(time.perf_counter() - t)
            if p.returncode != 0:
                sys.exit(f"the default run failed:\n{p.stderr[-3000:]}")
    print(f"default run: {', '.join(f'{x:.1f}' for x in out)} s", flush=True)
    return out


def run_jobs(names: list[str]) -> dict[str, float]:
    env = dict(os.environ, MPLBACKEND="Agg")
    times = {}
    for name in names:
        cmd = [sys.executable, "train_sim.py", *JOBS[name], f"hydra.run.dir=outputs/reference/{name}",
               "sim.progress=false", "overwrite=true"]
        print("$ python", " ".join(cmd[1:]), flush=True)
        t = time.perf_counter()
        p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
        times[name] = time.perf_counter() - t
        if p.returncode != 0:
            sys.exit(f"job {name} failed:\n{p.stderr[-3000:]}")
        print("\n".join(p.stdout.strip().splitlines()[1:]), flush=True)
    return times


# ------------------------------------------------------------------------- tables
def groups(name: str) -> list[dict]:
    return json.loads((OUT / name / "metrics.json").read_text())["summary"]["groups"]


def rows(name: str) -> list[dict]:
    return json.loads((OUT / name / "metrics.json").read_text())["rollouts"]


def f(x) -> str:
    return "–" if x is None else f"{x:.2e}"


def spread(med, p10, p90, n) -> str:
    if med is None:
        return "–"
    return f(med) if n == 1 else f"{f(med)} [{f(p10)}, {f(p90)}]"


def fails(g: dict) -> str:
    kinds = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in g["failures"].items() if v)
    return f"{g['n_failed']}/{g['n']}" + (f" ({kinds})" if kinds else "")


def mse(g: dict) -> str:
    return spread(g["mse_median"], g["mse_p10"], g["mse_p90"], g["n"])


def pick(gs, controller, beta=None):
    return next(g for g in gs if g["controller"] == controller and (beta is None or g["beta"] == beta))


def table(head: list[str], lines: list[list[str]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(l) + " |" for l in lines]
    return "\n".join(out)


def seg_cells(g):
    return [spread(s["mse_median"], s["mse_p10"], s["mse_p90"], g["n"]) for s in g["segments"]]


def arm_lines(job: str) -> list[list[str]]:
    """The rows of an arm experiment's table: PD, then the conic law of ``job`` and the nlms
    law of ``job``_nlms at beta 0.8 and 0.5, with the whole run and its segments."""
    conic, nlms = groups(job), groups(f"{job}_nlms")
    lines = [["PD", "1", mse(pick(conic, "pd")), *seg_cells(pick(conic, "pd")), fails(pick(conic, "pd"))]]
    for law, gs in (("conic", conic), ("nlms", nlms)):
        for beta in (0.8, 0.5):
            g = pick(gs, "pd_rnn", beta)
            lines.append([f"PD+RNN, {law}, beta = {beta:g}", str(g["n"]), mse(g), *seg_cells(g), fails(g)])
    return lines


def make_tables(times: dict[str, float]) -> str:
    import torch

    parts = []
    c2 = groups("paper_case2")
    laws = {k: groups(f"law_{k}") for k in ("conic", "nlms", "fixed", "truncated")}
    lines = [["PD", "1", mse(pick(c2, "pd")), *seg_cells(pick(c2, "pd")), fails(pick(c2, "pd"))]]
    for label, g in (("PD+RNN, conic, beta = 0.8 (the paper's)", pick(c2, "pd_rnn")),
                     ("PD+RNN, conic, beta = 0.5", pick(laws["conic"], "pd_rnn", 0.5)),
                     ("PD+RNN, nlms, beta = 0.8", pick(laws["nlms"], "pd_rnn", 0.8))):
        lines.append([label, str(g["n"]), mse(g), *seg_cells(g), fails(g)])
    parts.append("**Case 2** (`python train_sim.py`; friction, mass fault at 1.7 s, F at 3.6 s). MSE of the true "
                 "tracking error (rad^2):\n\n" + table(
                     ["rollouts", "n", "whole run", "0-1.7 s", "1.7-3.6 s (mass fault)", "3.6-5 s (+ F)", "failed"], lines))

    c1 = groups("paper_case1")
    lines = [[lab, str(g["n"]), mse(g), fails(g)]
             for lab, g in (("PD", pick(c1, "pd")), ("PD+RNN, beta = 0.8", pick(c1, "pd_rnn")))]
    parts.append("**Case 1** (`experiment=paper_case1`, friction only):\n\n" + table(["rollouts", "n", "MSE", "failed"], lines))

    b2, b1 = groups("beta_sweep"), groups("beta_sweep_c1")
    lines = []
    for beta in sorted({g["beta"] for g in b2 if g["controller"] == "pd_rnn"}):
        cells = [f"{beta:g}"]
        for gs in (b2, b1):
            g = pick(gs, "pd_rnn", beta)
            cells += [spread(g["mse_first20_median"], g["mse_first20_p10"], g["mse_first20_p90"], g["n"]), fails(g)]
        lines.append(cells)
    parts.append("**Fig. 11**: first-20-step MSE (rad^2) against beta, under the printed constant c = 2 of Eq. 23 "
                 "(`experiment=beta_sweep`) and under c = 1 (`experiment=beta_sweep rnn.rate_scale=1`); failures are "
                 "over the whole 5 s run:\n\n" + table(
                     ["beta", "c = 2: first-20 MSE", "c = 2: failed", "c = 1: first-20 MSE", "c = 1: failed"], lines))

    lines = []
    for k, gs in laws.items():
        cells = [k]
        for beta in (0.5, 0.8):
            g = pick(gs, "pd_rnn", beta)
            cells += [mse(g), fails(g)]
        lines.append(cells)
    parts.append("**Training laws**, case 2 (`rnn.law=conic|nlms|fixed`, truncated: `rnn.truncate=true`), whole-run "
                 "MSE:\n\n" + table(["law", "beta = 0.5", "failed", "beta = 0.8", "failed"], lines))

    lines = []
    for w, name in ((10, "omega10"), (20, "paper_case2"), (40, "omega40")):
        gs = groups(name)
        pd, rn = pick(gs, "pd"), pick(gs, "pd_rnn")
        lines.append([f"{w}", f(pd["mse_median"]), mse(rn),
                      f"{pd['mse_median'] / rn['mse_median']:.0f}" if rn["mse_median"] else "–", fails(rn)])
    parts.append("**PD gains**, case 2, beta = 0.8 (`controller.omega_n=10|20|40` rad/s, zeta = 1):\n\n" + table(
        ["omega_n", "PD MSE", "PD+RNN MSE", "PD / PD+RNN (medians)", "PD+RNN failed"], lines))

    lines = [["none (the paper)", mse(pick(c2, "pd_rnn")), fails(pick(c2, "pd_rnn"))]]
    for b in ("1.0", "1.2", "1.5", "2.0"):
        g = pick(groups(f"bracket{b}"), "pd_rnn")
        lines.append([b, mse(g), fails(g)])
    g = pick(laws["nlms"], "pd_rnn", 0.8)
    lines.append(["law = nlms (bracket = 1 always)", mse(g), fails(g)])
    parts.append("**Bounded bracket** (beyond the paper: `rnn.bracket_max`), case 2, beta = 0.8, whole-run MSE:\n\n"
                 + table(["bracket_max", "PD+RNN MSE", "failed"], lines))

    g64, g32 = pick(c2, "pd_rnn"), pick(groups("float32"), "pd_rnn")
    lines = [[name, *seg_cells(g), fails(g)] for name, g in (("float64", g64), ("float32", g32))]
    parts.append("**float32** (`sim.dtype=float32`), case 2, PD+RNN beta = 0.8, MSE by segment:\n\n" + table(
        ["dtype", "0-1.7 s", "1.7-3.6 s", "3.6-5 s", "failed"], lines))

    pr = rows("paper_init")
    lines = []
    for beta in sorted({r["beta"] for r in pr if r["controller"] == "pd_rnn"}):
        rs = [r for r in pr if r["beta"] == beta]
        steps = sorted(r["diverged_step"] for r in rs if r["diverged"])
        med = steps[len(steps) // 2] if steps else None
        lines.append([f"{beta:g}", f"{len(steps)}/{len(rs)}", "–" if med is None else str(med)])
    parts.append("**The paper's initialization** (`rnn.init=paper`: V, W ~ U(-1, 1)), case 2, 200 steps:\n\n" + table(
        ["beta", "diverged", "median step of divergence"], lines))

    cmp = compiled_vs_eager()
    if cmp:
        parts.append("**Compiled against eager** (`sim.compile=true|false`, 8 seeds, case 2, angles recorded in "
                     "float64): " + "; ".join(
                         f"beta = {b} over {c['steps']} steps: theta within {c['theta']:.1e} rad, per-rollout MSE "
                         f"within {c['mse_rel']:.1e} relative (largest), {c['div']} diverged compiled / {c['div_e']} eager"
                         for b, c in cmp.items()) + ". The two sum in different orders (ulps); below c beta = 1 "
                     "that stays at rounding, at the paper's beta the chaotic regime amplifies it.")

    ch = chatter("paper_case2")
    if ch:
        parts.append("**The chatter at the paper's beta** (default run, `outputs/reference/paper_case2/rollout.npz`): "
                     f"with c beta = 1.6 > 1 the output error r(k) of every PD+RNN rollout that did not diverge "
                     f"changes sign at {ch['flip_median']:.1%} of steps (median over {ch['n']} rollouts; min "
                     f"{ch['flip_min']:.1%}), and the network's torque tauc on the trunk (joint 3) peaks at "
                     f"{ch['trunk_med']:.0f} [{ch['trunk_p10']:.0f}, {ch['trunk_p90']:.0f}] N m against PD's "
                     f"{ch['pd_trunk']:.1f} N m peak tau0 there (median [p10, p90] over those rollouts).")

    lines = arm_lines("arm_case2")
    t_arm = times.get("arm_case2")
    parts.append("**A 7-joint arm** (`experiment=arm_case2`: the Franka Panda, friction on every joint, its last link "
                 "twice as heavy from 1.7 s, F of Eq. 36 on joints 4 and 6 from 3.6 s; nlms: `rnn=nlms`). MSE of the "
                 "true tracking error (rad^2)" + (f"; the conic job ran in {t_arm:.0f} s" if t_arm else "") + ":\n\n"
                 + table(["rollouts", "n", "whole run", "0-1.7 s", "1.7-3.6 s (mass fault)", "3.6-5 s (+ F)", "failed"],
                         lines))

    lines, s2s_none = arm_lines("arm_sim2sim"), groups("arm_sim2sim_nofaults")
    none = [[label, str(g["n"]), mse(g), fails(g)] for label, g in (
        ("PD", pick(s2s_none, "pd")), ("PD+RNN, conic, beta = 0.8", pick(s2s_none, "pd_rnn", 0.8)),
        ("PD+RNN, conic, beta = 0.5", pick(s2s_none, "pd_rnn", 0.5)))]
    t_s2s = times.get("arm_sim2sim")
    ex = exact_agreement()
    parts.append("**MuJoCo as the true robot** (`experiment=arm_sim2sim`: the Panda stepped by MuJoCo, implicitfast, "
                 "with the file's joint damping of 1 N m s/rad, armature, joint and torque limits; the controller's "
                 "model leaves the damping out; the faults of `arm_case2` as applied torques and a model edit). MSE of "
                 "the true tracking error (rad^2)" + (f"; the conic job ran in {t_s2s:.0f} s" if t_s2s else "") + ":\n\n"
                 + table(["rollouts", "n", "whole run", "0-1.7 s", "1.7-3.6 s (mass fault)", "3.6-5 s (+ F)",
                          "failed"], lines)
                 + "\n\nThe mismatch alone (`faults=none`: only the unmodelled damping and MuJoCo's integrator):\n\n"
                 + table(["rollouts", "n", "whole run", "failed"], none)
                 + ("" if ex is None else
                    f"\n\n`plant.exact=true` (Euler, eulerdamp, constraints and springs off) against the torch plant "
                    f"with the same damping (`experiment=arm_case2 robot.damping=true`, {ex['n']} rollouts x 1000 steps "
                    f"with the RNN learning and all three faults): theta within {ex['theta']:.1e} rad, per-rollout MSE "
                    f"within {ex['mse_rel']:.1e} relative."))

    runs = sorted(times.get("default_runs") or [])
    threads = json.loads((OUT / "paper_case2" / "timing.json").read_text()).get("torch_threads")
    machine = (f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
               f"{threads} torch thread(s) by sim.threads=auto")
    parts.append(f"Measured by `scripts/make_reference.sh` on {time.strftime('%Y-%m-%d')} ({machine})"
                 + (f"; the default run (`python train_sim.py`, 33 rollouts x 1000 steps, figures included) took "
                    f"{runs[len(runs) // 2]:.1f} s end to end (median of {len(runs)}: {runs[0]:.1f}-{runs[-1]:.1f} s)"
                    if runs else "") + ".")
    return "\n\n".join(parts) + "\n"


def compiled_vs_eager() -> dict | None:
    """Largest |theta| and relative per-rollout MSE differences, compiled against eager."""
    out = {}
    for b, steps in (("0.5", 200), ("0.8", 1000)):
        fe, fc = OUT / f"eager_b{b}" / "rollout.npz", OUT / f"compiled_b{b}" / "rollout.npz"
        if not (fe.is_file() and fc.is_file()):
            return None
        me, mc = rows(f"eager_b{b}"), rows(f"compiled_b{b}")
        out[b] = {"steps": steps, **run_difference(fe, fc, me, mc),
                  "div": sum(1 for y in mc if y["diverged"]), "div_e": sum(1 for x in me if x["diverged"])}
    return out


def run_difference(npz_a: Path, npz_b: Path, rows_a: list[dict], rows_b: list[dict]) -> dict:
    """Largest |theta| difference (rad) between two jobs' rollout.npz, and the largest relative
    difference of their per-rollout MSEs (over the rollouts that did not diverge in either)."""
    import numpy as np

    ta, tb = np.load(npz_a)["theta"], np.load(npz_b)["theta"]
    both = [(x["mse"], y["mse"]) for x, y in zip(rows_a, rows_b) if x["mse"] is not None and y["mse"] is not None]
    return {"theta": float(np.abs(ta - tb).max()),
            "mse_rel": max(abs(y / x - 1) for x, y in both) if both else float("nan")}


def exact_agreement() -> dict | None:
    """Largest |theta| and relative MSE differences, MuJoCo in exact mode against the torch plant."""
    ft, fm = OUT / "exact_torch" / "rollout.npz", OUT / "exact_mujoco" / "rollout.npz"
    saved = OUT / "exact_agreement.json"  # rollout.npz stays out of git; the agreement does not
    if not (ft.is_file() and fm.is_file()):
        return json.loads(saved.read_text()) if saved.is_file() else None
    mt = rows("exact_torch")
    out = {"n": len(mt), **run_difference(ft, fm, mt, rows("exact_mujoco"))}
    saved.write_text(json.dumps(out, indent=1))
    return out


def chatter(name: str) -> dict | None:
    """Sign changes of r(k) and the trunk's peak network torque over the PD+RNN rollouts of a
    job that did not diverge (from its rollout.npz; None where it is not there)."""
    import numpy as np

    f = OUT / name / "rollout.npz"
    if not f.is_file():
        return None
    z = np.load(f)
    rs = rows(name)
    ok = [i for i, r in enumerate(rs) if r["controller"] == "pd_rnn" and not r["diverged"]]
    pd = [i for i, r in enumerate(rs) if r["controller"] == "pd"]
    r = z["r"][:, ok]  # (T, B', n)
    flips = (np.sign(r[1:]) != np.sign(r[:-1])).mean(axis=(0, 2))
    trunk = np.abs(z["tauc"][:, ok, 2]).max(0)
    return {"n": len(ok), "flip_median": float(np.median(flips)), "flip_min": float(flips.min()),
            "trunk_med": float(np.median(trunk)), "trunk_p10": float(np.percentile(trunk, 10)),
            "trunk_p90": float(np.percentile(trunk, 90)), "pd_trunk": float(np.abs(z["tau0"][:, pd[0], 2]).max())}


def fig11_readings(path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sys.path.insert(0, str(ROOT))
    from rnnctl.experiments.plots import beta_curves, draw_beta_panel

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, color, label in (("beta_sweep", "tab:blue", "c = 2 (printed)"), ("beta_sweep_c1", "tab:orange",
                                                                                 "c = 1 (the proof)")):
        draw_beta_panel(ax, beta_curves(groups(name)), color, label)
    ax.legend(fontsize=8)
    ax.set_title("Fig. 11 under both readings of Eq. 23: 32 seeds per beta, case 2", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def paste_into_readme(text: str) -> None:
    readme = ROOT / "README.md"
    s = readme.read_text()
    a, b = "<!-- reference:begin -->", "<!-- reference:end -->"
    if a not in s or b not in s:
        sys.exit("README.md lacks the reference:begin / reference:end markers")
    head, rest = s.split(a, 1)
    _, tail = rest.split(b, 1)
    readme.write_text(head + a + "\n" + text + b + tail)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tables", action="store_true", help="only rebuild the tables from the runs already there")
    ap.add_argument("--jobs", nargs="+", choices=list(JOBS), help="run only these jobs")
    a = ap.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    tfile = OUT / "job_times.json"
    times = json.loads(tfile.read_text()) if tfile.is_file() else {}
    if a.tables and "default_runs" not in times:
        times["default_runs"] = time_default_run()
        tfile.write_text(json.dumps(times, indent=1))
    if not a.tables:
        times.update(run_jobs(a.jobs or list(JOBS)))
        times["default_runs"] = time_default_run()
        tfile.write_text(json.dumps(times, indent=1))
    text = make_tables(times)
    (OUT / "tables.md").write_text(text)
    fig11_readings(OUT / "fig11_readings.png")
    paste_into_readme(text)
    print(f"wrote {OUT / 'tables.md'}, {OUT / 'fig11_readings.png'} and the README's reference block")
    return 0


if __name__ == "__main__":
    sys.exit(main())
