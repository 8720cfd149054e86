"""What sim.threads=auto picks, and what it then runs at, where the machine's recent past and
its present differ: the load now (rnnctl.sim.threads.other_load, the policy) against the
1-minute load average (the policy before 2026-12-25), alternating.

    python benchmarks/thread_policy.py                      # both scenarios, two rounds
    python benchmarks/thread_policy.py --scenario spinner --rounds 1 --json

Scenarios, each policy in its own process (eager closed loop, paper case 2 as bench_rollout's
closed_loop, float64, threads="auto"):

* sequential: ``--jobs`` runs of ``--batch`` rollouts x ``--steps`` steps one after another in
  one process, as Hydra's basic launcher runs a multirun's jobs; on a quiet machine each job
  should get the free cores.
* spinner: one run, ``--wait`` s after another process started spinning (a competitor that
  has just started); the run should keep off the busy core. With ``--settle`` the machine is
  first left quiet until its load average is low, where the average and the present differ
  most.

Prints one row a job: the policy, the 1-minute load average as the job started, the threads it
ran on, and its rollout-steps/s (wall time of simulate, which includes the policy's 0.1 s
sample once every few seconds).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

POLICIES = ("now", "loadavg")
QUIET_LOAD = 0.25  # --settle waits for the 1-minute load average to fall under this


def child(a) -> None:
    from bench_rollout import _setup  # (the closed_loop row's parts)
    from rnnctl import simulate
    from rnnctl.sim import threads

    if a.policy == "loadavg":  # the policy as it was: the whole machine's 1-minute load average
        threads.other_load = lambda interval=None: os.getloadavg()[0]
    for job in range(a.jobs):
        torch, model, ctl, faults, net, traj = _setup(a.batch, "float64", 1)
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        res = simulate(model, ctl, traj, a.steps, a.batch, faults, net, record=(), compile=False, threads="auto")
        wall = time.perf_counter() - t0
        print(json.dumps({"scenario": a.scenario, "policy": a.policy, "job": job, "batch": a.batch, "steps": a.steps,
                          "loadavg": round(load, 2),
                          "threads": res.threads, "rate": a.batch * a.steps / wall, "wall_s": wall,
                          "torch": torch.__version__}), flush=True)


def run_child(a, scenario: str, policy: str, jobs: int, steps: int) -> list[dict]:
    cmd = [sys.executable, __file__, "--child", "--scenario", scenario, "--policy", policy, "--jobs", str(jobs),
           "--batch", str(a.batch), "--steps", str(steps)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", nargs="+", choices=("sequential", "spinner"), default=["sequential", "spinner"])
    p.add_argument("--rounds", type=int, default=2, help="rounds of both policies, alternating (default 2)")
    p.add_argument("--jobs", type=int, default=4, help="sequential: jobs in the process (default 4)")
    p.add_argument("--batch", type=int, default=1024, help="rollouts (default 1024: two threads pay from 256)")
    p.add_argument("--steps", type=int, default=300, help="steps a job (the spinner's run: a third as many)")
    p.add_argument("--wait", type=float, default=3.0, help="spinner: s between its start and the run (default 3)")
    p.add_argument("--settle", type=float, default=0.0,
                   help=f"before each process, wait up to this many s for the 1-minute load average to fall "
                        f"under {QUIET_LOAD}, as on a machine left quiet for a while (default 0: no wait)")
    p.add_argument("--json", action="store_true", help="one JSON line a job instead of the table")
    p.add_argument("--from-json", nargs="+", metavar="FILE", help="print the table of saved --json lines")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--policy", choices=POLICIES, default="now", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        a.scenario = a.scenario[0]
        return child(a)
    if a.rounds < 1 or a.jobs < 1 or a.batch < 1 or a.steps < 3 or a.wait < 0 or a.settle < 0:
        p.error("--rounds, --jobs and --batch must be positive, --steps at least 3, --wait and --settle not negative")
    if a.from_json:
        return table([json.loads(line) for f in a.from_json for line in Path(f).read_text().splitlines()
                      if line.startswith("{")], a.batch)
    from bench_rollout import busy

    rows = []
    for r in range(a.rounds):
        for scenario in a.scenario:
            for policy in (POLICIES if r % 2 == 0 else POLICIES[::-1]):
                settle = time.monotonic() + a.settle
                while os.getloadavg()[0] >= QUIET_LOAD and time.monotonic() < settle:
                    time.sleep(5)
                if scenario == "sequential":
                    got = run_child(a, scenario, policy, a.jobs, a.steps)
                else:
                    with busy(1):
                        time.sleep(a.wait)
                        got = run_child(a, scenario, policy, 1, max(3, a.steps // 3))
                for row in got:
                    row["round"] = r + 1
                    rows.append(row)
                    if a.json:
                        print(json.dumps(row), flush=True)
    if not a.json:
        from rnnctl.sim.threads import usable_cores

        print(f"{os.cpu_count()} CPUs, {usable_cores()} usable")
        table(rows, a.batch)


def table(rows: list[dict], batch: int) -> None:
    print(f"float64, eager, threads=auto; torch {rows[0]['torch'] if rows else '?'}")
    print("| round | scenario | policy | job | B x steps | load average at its start | threads | rollout-steps/s |")
    print("|---|---|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['round']} | {row['scenario']} | {row['policy']} | {row['job'] + 1} | "
              f"{row.get('batch', batch)} x {row.get('steps', '?')} | {row['loadavg']:.2f} | {row['threads']} | "
              f"{row['rate']:,.0f} |")


if __name__ == "__main__":
    main()
