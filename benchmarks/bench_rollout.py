"""Throughput and memory of the batched closed loop, the plant alone, and two baselines.

    python benchmarks/bench_rollout.py                        # the full table
    python benchmarks/bench_rollout.py --batch 1 1024 --steps 200 --dtype float32 --json
    python benchmarks/bench_rollout.py --robot panda --what closed_loop --dtype float64

Each measurement runs in a fresh subprocess, so ``peak_rss_mb`` is that measurement's own
peak resident memory. What is measured:

* closed_loop: rnnctl.simulate, paper case 2 (friction, mass fault, F), PD+RNN on every
  rollout (RNN with its recursive sensitivity and the conic rate, beta = 0.5 so that no seed
  diverges), metrics only (nothing recorded), eager (compile=False). ``--robot`` picks the
  robot (default the biped in closed form; e.g. panda: the rigid-body model, with the case-2
  faults carried over as in faults/arm_case2.yaml, around its home posture).
* closed_loop_compiled: the same with compile=True (rnnctl/sim/compiled.py). ``compile_s`` is the
  first step's time (tracing and compiling); the rate is over the other steps. ``--cold``
  gives each measurement an empty inductor cache (what a first run on a machine pays);
  otherwise the user's cache serves what an earlier run compiled, and the step's program kept
  on disk by an earlier run (rnnctl.sim.kept) is loaded untraced (``--no-keep-programs``: not).
* plant: Eq. 11 alone (rnnctl.control.plant.plant_step), zero torque.
* closed_loop_scan: the same with compile="scan", one compiled scan per block of 100 steps
  (rnnctl.sim.scan, experimental); ``compile_s`` is the first block (compile + its 100 steps),
  the rate is over the rest.
* closed_loop_mujoco, plant_mujoco: the closed loop, and the plant alone, with MuJoCo as the
  true robot (rnnctl.MujocoPlant, implicitfast, the file's damping; MJCF robots only, e.g.
  ``--robot panda``), stepped on ``--plant-threads`` MuJoCo threads (default 1); torch's
  threads are ``--threads`` as for the other rows.
* numpy_baseline: the same closed loop written as a per-rollout NumPy loop, the way a
  straightforward reproduction would (full P tensor, np.linalg.solve, one rollout at a time).
* autograd_baseline: the closed loop with the sensitivity computed by torch.func (vmap of
  jacrev of the one-step map) at every step, as one would check or prototype it (run beside
  the recursion, which costs little next to it).

Baselines are timed on fewer rollouts or steps (their cost is linear in both) and reported in
rollout-steps per second like the rest.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

STEPS_DEFAULT = 1000
BATCHES_DEFAULT = (1, 16, 256, 1024, 4096)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


ROBOT = "biped"  # set by --robot (passed on to each worker)
# set by --repeats: timed runs after one warm-up run in the worker, the best reported (the XLA
# anchor's method: its bench.py, best of 3 after a warm-up); None: one run, no warm-up
REPEATS = None
PLANT_THREADS = 1  # set by --plant-threads (MuJoCo's threads in the mujoco rows)
SCAN_CHUNK = None  # set by --scan-chunk (the scan row's rollouts per chunk; None: rnnctl's default)
SCAN_UNROLL = None  # set by --scan-unroll (the scan's steps per iteration; None: rnnctl's default)
SCAN_POOL = True  # --no-scan-pool: the scan's buffers from torch's allocator, not rnnctl.sim.pool's
SCAN_PACKAGE = False  # --scan-package: the scan's program from an AOTInductor package (rnnctl.sim.package)
SCAN_REPLAY = False  # --scan-replay: the scan's blocks replayed from fixed buffers (rnnctl.sim.replay)
KEEP_PROGRAMS = True  # --no-keep-programs: the compiled scan and step traced in every process, not kept (rnnctl.sim.kept)
HAND_SCAN = True  # --no-hand-scan: the compiled scan traces the robot's terms, the solve and the nest (scan.HAND_SCAN)


def _setup(B, dtype_name, threads):
    import torch

    torch.set_num_threads(threads)
    dtype = getattr(torch, dtype_name)
    from rnnctl import (ComputedTorquePD, FaultSet, Friction, GaitTrajectory, MassFault, NonlinearFault,
                        RNNCompensator, gains_from_frequency)
    from rnnctl.robots import make_robot

    model = make_robot(ROBOT, dtype=dtype)
    kp, kd = gains_from_frequency(20.0, 1.0, 0.005)
    ctl = ComputedTorquePD(model, 0.005, kp, kd)
    n = model.n
    if ROBOT in ("biped", "paper"):
        faults, traj = FaultSet.paper_case(2, B, dtype=dtype), GaitTrajectory()
    else:
        joints = (4, 6) if n >= 6 else (n - 1, n) if n >= 2 else None
        items = [Friction(), MassFault(links=(-1,), factor=2.0)] + ([NonlinearFault(joints=joints)] if joints else [])
        faults = FaultSet(items, B, dtype=dtype, robot=model)
        traj = GaitTrajectory(tuple(model.home().tolist()), (0.3,) * n)
    comp = RNNCompensator(n, n, 50, batch=B, beta=0.5, dtype=dtype,
                          generator=[torch.Generator().manual_seed(i) for i in range(B)])
    return torch, model, ctl, faults, comp, traj


def bench_closed_loop(B, steps, dtype_name, threads):
    torch, model, ctl, faults, comp, traj = _setup(B, dtype_name, threads)
    from rnnctl import simulate

    t = time.perf_counter()
    res = simulate(model, ctl, traj, steps, B, faults, comp, record=(), compile=False, threads=threads)
    el = time.perf_counter() - t
    return el, B * steps, {"diverged": int(res.diverged.sum()), "threads": res.threads}


def bench_closed_loop_compiled(B, steps, dtype_name, threads):
    torch, model, ctl, faults, comp, traj = _setup(B, dtype_name, threads)
    from rnnctl import simulate
    from rnnctl.sim import compiled

    compiled.KEEP_STEPS = KEEP_PROGRAMS
    res = simulate(model, ctl, traj, steps, B, faults, comp, record=(), compile=True, threads=threads)
    if not res.compiled:
        raise RuntimeError("the compiled loop fell back to eager (see the warning above)")
    # The rate over the steps after the first; compile_s: the rest (inductor's import, the
    # compiler check, the first step, which traces and compiles).
    return res.wall_time - res.compile_s, B * (steps - 1), {"diverged": int(res.diverged.sum()),
                                                           "compile_s": res.compile_s, "threads": res.threads}


def bench_closed_loop_scan(B, steps, dtype_name, threads):
    """The same run with compile="scan" (rnnctl.sim.scan: one compiled scan per block of 100
    steps, experimental): compile_s is the first block (tracing, compiling and its 100 steps),
    the rate is over the other steps; metrics as in closed_loop, nothing recorded."""
    torch, model, ctl, faults, comp, traj = _setup(B, dtype_name, threads)
    from rnnctl import simulate
    from rnnctl.sim import scan
    from rnnctl.sim.scan import SCAN_BLOCK

    scan.SCAN_POOL, scan.KEEP_PROGRAMS, scan.HAND_SCAN = SCAN_POOL, KEEP_PROGRAMS, HAND_SCAN
    if steps <= SCAN_BLOCK:
        raise RuntimeError(f"closed_loop_scan needs more than one block of steps (--steps > {SCAN_BLOCK})")
    res = simulate(model, ctl, traj, steps, B, faults, comp, record=(), compile="scan", threads=threads,
                   scan_chunk=SCAN_CHUNK, scan_unroll=SCAN_UNROLL, scan_package=SCAN_PACKAGE,
                   scan_replay=SCAN_REPLAY)
    if not res.compiled:
        raise RuntimeError("the scan fell back to eager (see the warning above)")
    return res.wall_time - res.compile_s, B * (steps - SCAN_BLOCK), {
        "diverged": int(res.diverged.sum()), "compile_s": res.compile_s, "threads": res.threads,
        "scan_chunk": res.scan_chunk, "scan_unroll": scan.check_unroll(SCAN_UNROLL), "scan_pool": SCAN_POOL,
        "scan_package": SCAN_PACKAGE, "scan_replay": SCAN_REPLAY, "scan_replayed": res.scan_replayed,
        "scan_kept": res.scan_kept, "hand_scan": HAND_SCAN and not res.scan_replayed}  # (the packages' too, since 2026-12-25)




def _mujoco_plant(B, dtype):
    from rnnctl import MujocoPlant
    from rnnctl.robots import robot_source

    return MujocoPlant(robot_source(ROBOT), B, 0.005, integrator="implicitfast", threads=PLANT_THREADS, dtype=dtype)


def bench_closed_loop_mujoco(B, steps, dtype_name, threads):
    torch, model, ctl, faults, comp, traj = _setup(B, dtype_name, threads)
    from rnnctl import simulate

    plant = _mujoco_plant(B, model.dtype)
    t = time.perf_counter()
    res = simulate(model, ctl, traj, steps, B, faults, comp, record=(), compile=False, plant=plant, threads=threads)
    el = time.perf_counter() - t
    return el, B * steps, {"diverged": int(res.diverged.sum()), "plant_threads": PLANT_THREADS}


def bench_plant_mujoco(B, steps, dtype_name, threads):
    torch, model, *_ = _setup(1, dtype_name, threads)
    plant = _mujoco_plant(B, model.dtype)
    plant.reset(model.home().expand(B, model.n))
    tau = torch.zeros(B, model.n, dtype=model.dtype)
    t = time.perf_counter()
    for _ in range(steps):
        plant.step(tau)
        plant.commit()
    el = time.perf_counter() - t
    return el, B * steps, {"plant_threads": PLANT_THREADS}


def bench_plant(B, steps, dtype_name, threads):
    torch, model, *_ = _setup(1, dtype_name, threads)
    from rnnctl.control.plant import plant_step

    theta = model.home().expand(B, model.n).clone()
    prev = theta.clone()
    tau = torch.zeros(B, model.n, dtype=model.dtype)
    t = time.perf_counter()
    for _ in range(steps):
        prev, theta = theta, plant_step(model, theta, prev, tau, 0.005)
    el = time.perf_counter() - t
    return el, B * steps, {}


def bench_numpy(B, steps, dtype_name, threads):
    """A per-rollout NumPy reproduction of the same loop (straightforward, not optimized)."""
    import numpy as np

    if ROBOT not in ("biped", "paper"):
        raise ValueError("numpy_baseline is written for the biped only (--robot biped)")
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    torch, model, ctl, faults, comp, traj = _setup(1, dtype_name, threads)
    dt_ = np.float64 if dtype_name == "float64" else np.float32
    c0, h0 = model.c.numpy().astype(dt_), model.h.numpy().astype(dt_)
    C_k, h_k = (x.numpy().astype(dt_) for x in model.link_terms())
    ref = traj.table(steps, 0.005).numpy().astype(dt_)
    Ts, kp, kd, lam, beta = 0.005, float(ctl.kp), float(ctl.kd), 1.0, 0.8
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _b in range(B):
        W = rng.uniform(-1, 1, (50, 24)).astype(dt_)
        V = np.zeros((6, 50), dt_)
        P1 = np.zeros((6, 6, 50), dt_)
        P2 = np.zeros((6, 6, 50), dt_)
        u_prev, y1, y2 = np.zeros(6, dt_), np.zeros(6, dt_), np.zeros(6, dt_)
        th = ref[1].copy()
        th_prev = th.copy()
        e = ref[1] - th
        e_prev = e.copy()
        for k in range(steps):
            t = k * Ts
            scale = np.ones(6, dt_)
            if t >= 1.7 - 1e-9:
                scale[[1, 3]] = 1.5
            c = np.einsum("k,kij->ij", scale, C_k)
            h = np.einsum("k,ki->i", scale, h_k)
            x = np.concatenate((th, u_prev, y1, y2))
            hid = 1 / (1 + np.exp(-lam * W @ x))
            y = V @ hid
            A = V @ np.diag(lam * hid * (1 - hid)) @ W
            P = np.zeros((6, 6, 50), dt_)
            for n in range(6):
                P[n, n] = hid
            P += np.einsum("nm,mij->nij", A[:, 12:18], P1) + np.einsum("nm,mij->nij", A[:, 18:], P2)
            thd = (th - th_prev) / Ts
            d = th[:, None] - th[None, :]
            Mn = c0 * np.cos(d)
            incr = ref[k + 2] - 2 * ref[k + 1] + ref[k] + kp * e + kd * (e - e_prev)
            tau = Mn @ (incr + y) / Ts**2 + (c0 * np.sin(d)) @ thd**2 - h0 * np.sin(th)
            M = c * np.cos(d)
            f = np.zeros(6, dt_)
            if t >= 3.6 - 1e-9:
                f[3] = 0.6 * th[3] ** 2 * thd[4] ** 2
                f[4] = 0.5 * thd[3] * th[4]
            ext = 0.5 * np.sign(thd) + 2 * thd + M @ f
            rhs = tau - (c * np.sin(d)) @ thd**2 + h * np.sin(th) - ext
            th_next = 2 * th - th_prev + Ts**2 * np.linalg.solve(M, rhs)
            e_next = ref[k + 2] - th_next
            r = e_next + (kp + kd - 2) * e + (1 - kd) * e_prev
            Q = P.copy()
            for n in range(6):
                Q[n, n] -= hid
            den = hid @ hid + (Q**2).sum()
            s = sum(Q[n, n] @ hid for n in range(6))
            SS = (Q.sum(1) ** 2).sum()
            alpha = 2 * (1 + SS / s) / den if abs(s) > 1e-3 * np.sqrt((Q**2).sum() * (hid @ hid)) else 2 / den
            alpha = alpha if np.isfinite(alpha) and alpha > 0 else 2 / den
            V = V + beta * alpha * np.einsum("n,nij->ij", r, P)
            P2, P1 = P1, P
            u_prev, y2, y1 = th, y1, y
            th_prev, th = th, th_next
            e_prev, e = e, e_next
    el = time.perf_counter() - t0
    return el, B * steps, {}


def bench_autograd(B, steps, dtype_name, threads):
    """The closed loop with the sensitivity also computed by torch.func (vmap of jacrev of the
    one-step map) at every step: RNNCompensator(check_autograd=True), which runs it beside the
    recursion and compares the two. An upper bound on an autograd-only loop by the (small) cost
    of the recursion."""
    torch, model, ctl, faults, comp, traj = _setup(B, dtype_name, threads)
    from rnnctl import simulate

    comp.check_autograd = True
    t = time.perf_counter()
    simulate(model, ctl, traj, steps, B, faults, comp, record=(), compile=False, threads=threads)
    return time.perf_counter() - t, B * steps, {}


KINDS = {
    "closed_loop": bench_closed_loop,
    "closed_loop_compiled": bench_closed_loop_compiled,
    "closed_loop_scan": bench_closed_loop_scan,
    "plant": bench_plant,
    "closed_loop_mujoco": bench_closed_loop_mujoco,
    "plant_mujoco": bench_plant_mujoco,
    "numpy_baseline": bench_numpy,
    "autograd_baseline": bench_autograd,
}


def _worker(what, B, steps, dtype, threads):
    runs = [KINDS[what](B, steps, dtype, threads) for _ in range(1 + REPEATS if REPEATS else 1)]
    timed = runs[1:] if REPEATS else runs  # (the warm-up run dropped)
    el, n, extras = min(timed, key=lambda r: r[0] / r[1])  # the fastest per rollout-step
    if REPEATS:
        extras = {**extras, "repeats": REPEATS, "all_seconds": [r[0] for r in timed]}
        if "compile_s" in extras:  # the process's own compile: the warm-up run's (later runs find it in memory)
            extras["compile_s"] = runs[0][2]["compile_s"]
    import torch

    out = {"what": what, "robot": ROBOT, "batch": B, "steps": steps, "dtype": dtype,
           "threads": torch.get_num_threads(),  # read back; the simulate rows report what the run had
           "seconds": el, "rollout_steps_per_s": n / el, "peak_rss_mb": _peak_rss_mb()}
    out.update(extras)  # diverged (frozen rollouts cost the same; reported for honesty), compile_s
    return out


def _run_isolated(what, B, steps, dtype, threads, timeout, cold=False, cache_dir=None):
    """One measurement in a fresh process. cold: an empty inductor cache; cache_dir: this
    inductor cache (to measure a second run against the first's); else the user's."""
    cmd = [sys.executable, os.path.abspath(__file__), "--_worker", what, str(B), str(steps), dtype, str(threads),
           "--robot", ROBOT, "--plant-threads", str(PLANT_THREADS)] + \
        (["--repeats", str(REPEATS)] if REPEATS else []) + \
        (["--scan-chunk", str(SCAN_CHUNK)] if SCAN_CHUNK is not None else []) + \
        (["--scan-unroll", str(SCAN_UNROLL)] if SCAN_UNROLL is not None else []) + \
        ([] if SCAN_POOL else ["--no-scan-pool"]) + (["--scan-package"] if SCAN_PACKAGE else []) + \
        (["--scan-replay"] if SCAN_REPLAY else []) + ([] if KEEP_PROGRAMS else ["--no-keep-programs"]) + \
        ([] if HAND_SCAN else ["--no-hand-scan"])
    env = dict(os.environ)
    with tempfile.TemporaryDirectory(prefix="rnnctl-inductor-") as empty:
        if cold or cache_dir:
            env["TORCHINDUCTOR_CACHE_DIR"] = str(cache_dir or empty)
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    if p.returncode != 0:
        return {"what": what, "robot": ROBOT, "batch": B, "steps": steps, "dtype": dtype,
                "error": p.stderr.strip().splitlines()[-1:]}
    out = json.loads(p.stdout.strip().splitlines()[-1])
    said = [x for x in p.stderr.splitlines() if x.startswith("rnnctl: warning")]  # what explains a number
    if said:
        out["warnings"] = said
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, nargs="+", default=list(BATCHES_DEFAULT), help="batch sizes B")
    ap.add_argument("--steps", type=int, default=STEPS_DEFAULT, help="steps per rollout (default 1000)")
    ap.add_argument("--dtype", choices=("float64", "float32"), nargs="+", default=["float64", "float32"])
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch threads (default: all cores)")
    ap.add_argument("--what", nargs="+", choices=list(KINDS), default=list(KINDS))
    ap.add_argument("--json", action="store_true", help="one JSON object per measurement, one per line")
    ap.add_argument("--timeout", type=float, default=900, help="seconds per measurement")
    ap.add_argument("--busy", type=int, default=0,
                    help="keep this many other processes spinning during each measurement (a busy machine)")
    ap.add_argument("--cold", action="store_true",
                    help="compiled rows: an empty inductor cache for each measurement (a first run)")
    ap.add_argument("--robot", default="biped",
                    help="robot: biped (default, closed form), two_link, panda, iiwa14, biped_mjcf (rigid-body models)")
    ap.add_argument("--plant-threads", type=int, default=1, help="MuJoCo threads of the mujoco rows (default 1)")
    ap.add_argument("--scan-chunk", type=int, default=None,
                    help="closed_loop_scan: rollouts per chunk (default rnnctl's SCAN_CHUNK; 0: the whole batch)")
    ap.add_argument("--scan-unroll", type=int, default=None,
                    help="closed_loop_scan: steps per iteration of the scan (default: rnnctl's, scan.SCAN_UNROLL)")
    ap.add_argument("--no-scan-pool", action="store_true",
                    help="closed_loop_scan: its buffers from torch's allocator, not rnnctl.sim.pool's")
    ap.add_argument("--scan-package", action="store_true",
                    help="closed_loop_scan: its program from an AOTInductor package kept on disk (rnnctl.sim.package; "
                         "with --cold, an empty cache of packages too)")
    ap.add_argument("--scan-replay", action="store_true",
                    help="closed_loop_scan: its blocks as the recorded kernels of one compiled iteration, replayed "
                         "from a C++ loop with fixed buffers (rnnctl.sim.replay)")
    ap.add_argument("--no-keep-programs", action="store_true",
                    help="closed_loop_scan and closed_loop_compiled: their compiled programs not kept on disk, so "
                         "that each process traces them again (rnnctl.sim.kept; the replay's and the package's own "
                         "files are kept either way)")
    ap.add_argument("--no-hand-scan", action="store_true",
                    help="closed_loop_scan, not replayed: the robot's terms, the solve and the sensitivity nest "
                         "traced and compiled by inductor, not rnnctl's hand-written kernels (rnnctl.sim.scan.HAND_SCAN)")
    ap.add_argument("--repeats", type=int, default=None,
                    help="timed runs per measurement after one warm-up run in the same process, the best reported "
                         "(the XLA anchor's bench.py: 3); default: one run without a warm-up")
    ap.add_argument("--_worker", nargs=5, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    global ROBOT, PLANT_THREADS, SCAN_CHUNK, SCAN_UNROLL, SCAN_POOL, SCAN_PACKAGE, SCAN_REPLAY, REPEATS, KEEP_PROGRAMS, \
        HAND_SCAN
    ROBOT, PLANT_THREADS, SCAN_CHUNK, SCAN_UNROLL = a.robot, a.plant_threads, a.scan_chunk, a.scan_unroll
    if a.repeats is not None and a.repeats < 1:
        ap.error("--repeats must be a positive integer")
    REPEATS = a.repeats
    SCAN_POOL, SCAN_PACKAGE, SCAN_REPLAY = not a.no_scan_pool, a.scan_package, a.scan_replay
    KEEP_PROGRAMS, HAND_SCAN = not a.no_keep_programs, not a.no_hand_scan
    if a.scan_unroll is not None:
        from rnnctl.sim.scan import check_unroll

        try:
            check_unroll(a.scan_unroll)
        except ValueError as exc:
            ap.error(f"--scan-unroll: {exc}")
    if a._worker:
        what, B, steps, dtype, threads = a._worker
        print(json.dumps(_worker(what, int(B), int(steps), dtype, int(threads))))
        return 0
    if any(b < 1 for b in a.batch) or a.steps < 1:
        ap.error("--batch values and --steps must be positive")
    if not a.json:
        print(f"# robot {a.robot}; {os.cpu_count()} CPU cores, torch threads {a.threads}, MuJoCo threads "
              f"{a.plant_threads} (mujoco rows), {a.busy} busy process(es), "
              f"{'cold' if a.cold else 'warm'} inductor cache; rollout-steps/s (higher is better)")
        print(f"{'what':<20} {'dtype':<8} {'batch':>6} {'steps':>6} {'threads':>7} {'seconds':>9} {'steps/s':>12} "
              f"{'peak MB':>9} {'compile s':>9}")
    with busy(a.busy):
        _measure_all(a)
    return 0


@contextlib.contextmanager
def busy(n: int):
    """n other processes spinning while the block runs (a busy machine, as users' are)."""
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for p in spinners:
            p.kill()
            p.wait()


def _measure_all(a):
    for dtype in a.dtype:
        for what in a.what:
            if what.endswith("mujoco") and a.robot in ("biped", "paper"):
                if what in sys.argv:  # asked for by name: say why it is not there
                    print(f"{what:<20} skipped: the MuJoCo plant needs an MJCF robot (--robot panda, biped_mjcf, ...)")
                continue
            for B in a.batch:
                steps = a.steps
                if what == "numpy_baseline":  # a Python loop per rollout: time a slice, cost is linear
                    B_run, steps = min(B, 4), min(a.steps, 300)
                elif what == "autograd_baseline":
                    B_run, steps = min(B, 256), min(a.steps, 100)
                else:
                    B_run = B
                r = _run_isolated(what, B_run, steps, dtype, a.threads, a.timeout, a.cold)
                r["batch_requested"] = B
                if a.json:
                    print(json.dumps(r), flush=True)
                elif "error" in r:
                    print(f"{what:<20} {dtype:<8} {B:>6} {steps:>6}  failed: {r['error']}", flush=True)
                else:
                    note = f"  (timed at B={B_run})" if B_run != B else ""
                    comp = f"{r['compile_s']:>9.1f}" if "compile_s" in r else f"{'':>9}"
                    print(f"{what:<20} {dtype:<8} {B:>6} {steps:>6} {r['threads']:>7} {r['seconds']:>9.3f} "
                          f"{r['rollout_steps_per_s']:>12,.0f} {r['peak_rss_mb']:>9.0f} {comp}{note}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
