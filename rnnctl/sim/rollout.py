"""Batched closed-loop rollouts: the driver around :class:`rnnctl.sim.loop.ClosedLoop`.

Shape legend: B batch (rollouts), T recorded samples, n joints.

:func:`simulate` builds a :class:`~rnnctl.sim.loop.ClosedLoop`, steps it ``steps`` times, and does
around it what a run needs: recording signals, accumulating the metrics, checkpoints, a
progress bar, packing the result. The step itself (the paper's Steps 1-6) is in loop.py.

Each rollout is independent: PD-only rollouts share the batch with PD+RNN ones (their tauc is
zero and their network never trains); a rollout that goes non-finite or leaves the bounds is
frozen at its last sane state and flagged with its step, and the others go on.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from typing import Callable, Iterable

import torch
from torch import Tensor

from ..control.compensator import RNNCompensator
from ..control.controller import ComputedTorquePD
from ..robots.base import RobotModel
from .compiled import NoCompiler, Stepper, first_line, normalize_setting, plan_run, warn
from .faults import FaultSet
from .loop import ClosedLoop, LoopState, StepSignals
from .metrics import TrackingMetrics
from .scan import check_replay, check_unroll, default_chunk, make_scan
from .trajectory import Trajectory

SIGNALS = ("theta", "theta_d", "e", "tau0", "tauc", "y_hat", "r", "d", "alpha", "guard_count", "theta_meas")
DEFAULT_RECORD = ("theta", "theta_d", "e", "tau0", "tauc", "y_hat", "r", "d", "alpha", "guard_count")


@dataclass
class RolloutResult:
    """What :func:`simulate` returns.

    times: (T,) s, the time of each recorded sample (k Ts for the recorded k).
    signals: name -> (T, B, n) tensors (alpha, guard_count: (T, B)); see SIGNALS and
        :class:`~rnnctl.sim.loop.StepSignals` for their meaning and units.
    diverged: (B,) bool; diverged_step: (B,) int64, the step k whose theta(k+1) broke (-1: none).
    metrics: one dict per rollout (see rnnctl.sim.metrics), diverged and diverged_step included.
    guard_count: (B,) Eq. 23 guard fallbacks per rollout.
    wall_time: s spent in the loop (with compile_s when compiled).
    final_state: the LoopState after the last step (theta(steps), ...).
    dt: Ts (s); record_every: the recording stride (samples are k = 0, every, 2 every, ...).
    compiled: whether the step ran compiled (sim.compile); compile_s: s spent on compiling
        (importing inductor, finding a C++ compiler, and the first call, which traces and
        compiles; part of wall_time; 0 eager); compile_steps: the steps that first call ran
        (1 for the compiled step, a block of the scan's; 0 eager), so that the rate after the
        compile is (steps - compile_steps) / (wall_time - compile_s).
    threads: torch's intra-op threads during the run (read back); with the scan, the threads
        that took its chunks (each chunk's kernels on one).
    scan_chunk: the scan's rollouts per call of its compiled program (the batch when it
        ran in one piece; with chunks, their size, at most the scan_chunk asked for); None
        without the scan.
    scan_replayed: whether the scan's blocks were replayed (``scan_replay``; False without the
        scan); scan_replay_refused: why not, where the replay was asked for (True or "auto") and
        refused (None otherwise); scan_replay_loaded: the replay came from the tape a run of
        the same configuration kept on disk (rnnctl.sim.replay.load: nothing traced or compiled).
    scan_kept: where the compiled scan (not replayed) ran, how its program came
        (rnnctl.sim.kept): "loaded" from the one a run of the same configuration kept on disk
        (not traced), "held" from this process's, "stored" compiled and kept now, "compiled"
        compiled but not kept; None where no compiled scan ran or it could not be kept.
    """

    times: Tensor
    signals: dict[str, Tensor]
    diverged: Tensor
    diverged_step: Tensor
    metrics: list[dict]
    guard_count: Tensor
    wall_time: float
    final_state: LoopState
    dt: float = 0.005
    record_every: int = 1
    compiled: bool = False
    compile_s: float = 0.0
    threads: int = 1
    scan_chunk: int | None = None
    compile_steps: int = 0
    scan_replayed: bool = False
    scan_replay_refused: str | None = None
    scan_replay_loaded: bool = False
    scan_kept: str | None = None


class _Recorder:
    """Preallocated (T, B, ...) buffers for the recorded signals, every ``every``-th step."""

    def __init__(self, names: tuple[str, ...], steps: int, every: int, batch: int, fk: dict, joints: int = 6,
                 dtype: torch.dtype | None = None):
        self.every, self.count = every, 0
        n = (steps + every - 1) // every
        self.buf = {}
        for name in names:
            shape = (n, batch) if name in ("alpha", "guard_count") else (n, batch, joints)
            dt_ = torch.int64 if name == "guard_count" else (dtype or fk["dtype"])
            self.buf[name] = torch.zeros(shape, dtype=dt_, device=fk["device"])

    def __call__(self, k: int, sig: StepSignals, compensator: RNNCompensator | None) -> None:
        if k % self.every or not self.buf:
            return
        i = k // self.every
        for name, b in self.buf.items():
            if name == "guard_count":
                v = compensator.guard_count if compensator is not None else None
            else:
                v = getattr(sig, name)
            if v is not None:
                b[i] = v
        self.count = i + 1

    def block(self, k: int, ys: dict[str, Tensor]) -> None:
        """Record steps k .. k + K - 1 from a scanned block's stacked signals (K, B, ...)."""
        if not self.buf:
            return
        K = next(iter(ys.values())).shape[0]
        first = -k % self.every  # the block's first recorded step, k + first
        if first >= K:
            return
        i0, m = (k + first) // self.every, (K - first + self.every - 1) // self.every
        for name, b in self.buf.items():
            if name in ys:  # what the loop does not produce (alpha of PD alone) stays zero, as eagerly
                v = ys[name][first::self.every]
                b[i0:i0 + m] = v[:, None] if v.ndim < b.ndim else v  # theta_d is one row for all rollouts
        self.count = i0 + m

    def state_dict(self) -> dict:
        """The samples recorded so far (not the whole preallocated buffers)."""
        return {name: b[: self.count].clone() for name, b in self.buf.items()}

    def load_state_dict(self, state: dict, k: int) -> None:
        self.count = (k + self.every - 1) // self.every
        for name, b in self.buf.items():
            got = state.get(name)
            want = (self.count, *b.shape[1:])
            if not isinstance(got, Tensor) or tuple(got.shape) != want:
                raise ValueError(f"the checkpoint does not hold the recorded signal {name!r} in shape {want}")
            b[: self.count] = got.to(b.device)


def _progress_bar(total: int, start: int, enabled: bool | None):
    """A tqdm bar on stderr (None: only when stderr is a terminal)."""
    from tqdm.auto import tqdm

    on = sys.stderr.isatty() if enabled is None else bool(enabled)
    return tqdm(total=total, initial=start, desc="simulating", unit="step", disable=not on, file=sys.stderr,
                dynamic_ncols=True, leave=True, mininterval=0.25)


def simulate(
    model: RobotModel | ClosedLoop,
    controller: ComputedTorquePD | None = None,
    trajectory: Trajectory | Tensor | None = None,
    steps: int | None = None,
    batch: int = 1,
    faults: FaultSet | None = None,
    compensator: RNNCompensator | None = None,
    *,
    theta0: Tensor | None = None,
    record: Iterable[str] = DEFAULT_RECORD,
    record_every: int = 1,
    record_dtype: torch.dtype | None = None,
    recovery_tol: float = 0.01,
    progress: bool | None = False,
    checkpoint_every: int = 0,
    on_checkpoint: Callable[[int, dict], None] | None = None,
    start_state: dict | None = None,
    compile: str | bool = "auto",
    threads: str | int | None = "auto",
    scan_chunk: int | None = None,
    scan_unroll: int | None = None,
    scan_package: bool = False,
    scan_replay: bool | str = "auto",
    concurrent_jobs: int = 1,
    **loop_options,
) -> RolloutResult:
    """Run B closed-loop rollouts for ``steps`` steps of ``controller.dt``.

    ``simulate(model, controller, trajectory, steps, batch, faults, compensator, **options)``
    builds the :class:`~rnnctl.sim.loop.ClosedLoop` of these parts and the loop's keyword
    options (``use_rnn``, ``plant_model``, ``seeds``, ``rnn_input``, ``angle_bound``,
    ``velocity_bound``: see ClosedLoop, where they are documented once); ``simulate(loop)``
    runs a loop built already (its reference table fixes the steps).

    Args:
        model: the nominal robot (any RobotModel of n joints), or a ClosedLoop.
        controller, faults, compensator, batch: the loop's parts (see ClosedLoop). The
            compensator's histories and sensitivities (not its weights) are reset at the start,
            with u(-1) = u(0), since the robot starts at rest: a compensator reused for a second
            episode starts clean and keeps what it learned.
        trajectory: a Trajectory, or a (steps + 2, n) table of theta_d at k = -1..steps (rad).
        steps: the number of steps.
        theta0: (n,) or (B, n) initial angles (rad), at rest; default: the trajectory's start.
        record: names from SIGNALS to keep; record_every: keep every k-th step; record_dtype:
            the recorded signals' dtype (None: the run's; the app records float32, sim.record_dtype).
        recovery_tol: rad, for the recovery time metric.
        progress: draw a progress bar (None: when stderr is a terminal).
        checkpoint_every: every this many steps, and after the last (0: never), call
            ``on_checkpoint(k, state)`` with the run's state after k steps: the loop state, the
            compensator, the MuJoCo plant's state (where there is one), the metrics and the samples recorded so far (tensors, numbers and
            lists only, so that ``torch.save`` / ``torch.load(weights_only=True)`` round-trip it).
        start_state: such a state: continue from it (same arguments otherwise) to ``steps``,
            which may be more than the run it came from had (extending a finished run); the
            result equals the uninterrupted run's bit for bit.
        compile: "auto" (default), "true"/True or "false"/False: run the step compiled by
            torch.compile (rnnctl.sim.compiled); "scan" (experimental): blocks of 100 steps as
            one compiled scan each (rnnctl.sim.scan), single eager steps where a block does not
            fit before the next checkpoint or the end; "auto": the compiled step or the scan
            only where one is estimated to pay (choose_mode; the runs of this project's configs
            stay eager). Where it cannot compile (no C++ compiler, a failing compile,
            ``check_autograd``) the run goes on eagerly after a one-line warning on stderr.
        threads: torch's intra-op threads for the run, restored afterwards: "auto" (default:
            one below 256 rollouts, else the free cores; rnnctl.sim.threads, where the
            measurements are: many threads on small tensors slow the loop down, and collapse
            it on a busy machine), an integer (0: all cores) or None (leave torch's setting).
            With the scan, the threads take whole chunks of rollouts (below) and each
            chunk's kernels run on one intra-op thread; "auto" then takes one thread per free
            core from two chunks on.
        scan_chunk: the most rollouts per call of the compiled scan (rnnctl.sim.scan): a
            larger batch runs in as few chunks as that allows, of equal size, through one
            compiled program (None: rnnctl.sim.scan.default_chunk, the measured best for the
            dtype; 0: the whole batch at once). Only with the scan.
        scan_unroll: steps per iteration of the compiled scan, a divisor of its block of 100
            (None: rnnctl.sim.scan.SCAN_UNROLL, 1). Two run the biped faster and compile
            longer (docs/speed.md). Only with the scan.
        scan_package: take the scan's compiled program from an AOTInductor package on disk, made
            the first time a configuration runs (rnnctl.sim.package: a warm start without
            torch.compile's trace; each package is checked against the eager scan over its
            first steps). Only with the scan; False (default): torch.compile's program.
        scan_replay: run the scan's blocks as the recorded kernels of one compiled iteration,
            called from a C++ loop with fixed buffers (rnnctl.sim.replay: much faster at small
            batches; checked against the compiled iteration on the first block, the compiled
            scan where it cannot be replayed, after one line on stderr). "auto" (default): so,
            where the step has no matrix products (the biped; the rigid-body robots have them:
            they run the compiled scan without a word); True: try it in any case; False: the
            compiled scan. Each configuration's replay is kept on disk (rnnctl.sim.replay.store)
            and a later run replays from it without tracing or compiling
            (``scan_replay_loaded``). Only with the scan (and after scan_package's program,
            where that loads). The compiled scan is kept on disk too (rnnctl.sim.kept), and a
            later run loads it without dynamo's trace (``scan_kept``).
        concurrent_jobs: runs going on beside this one on the machine (a launcher's jobs), among
            which "auto" threads share the cores.
    """
    if not isinstance(concurrent_jobs, int) or isinstance(concurrent_jobs, bool) or concurrent_jobs < 1:
        raise ValueError(f"concurrent_jobs must be a positive integer, got {concurrent_jobs!r}")
    if scan_chunk is not None and not (isinstance(scan_chunk, int) and not isinstance(scan_chunk, bool)
                                       and scan_chunk >= 0):
        raise ValueError(f"scan_chunk must be an integer >= 0 (0: the whole batch at once) or None, got {scan_chunk!r}")
    scan_unroll = check_unroll(scan_unroll)
    if not isinstance(scan_package, bool):
        raise ValueError(f"scan_package must be True or False, got {scan_package!r}")
    check_replay(scan_replay)
    if threads is not None and not (threads == "auto" or str(threads).isdigit()):
        raise ValueError(f"threads must be 'auto', an integer >= 0 (0: all cores) or None, got {threads!r}")
    if not isinstance(record_every, int) or record_every < 1:
        raise ValueError(f"record_every must be a positive integer, got {record_every!r}")
    normalize_setting(compile)  # a bad value fails here, before any work
    record = tuple(record)
    unknown = set(record) - set(SIGNALS)
    if unknown:
        raise ValueError(f"unknown signal(s) {sorted(unknown)} in record; choose from {SIGNALS}")
    if isinstance(model, ClosedLoop):
        loop = model
        given = [name for name, v in (("controller", controller), ("trajectory", trajectory), ("faults", faults),
                                      ("compensator", compensator)) if v is not None] + sorted(loop_options)
        if given or batch not in (1, loop.batch):
            raise ValueError(f"simulate(loop) takes the loop's own parts; pass {given or ['batch']} to ClosedLoop instead")
        if steps not in (None, loop.steps):
            raise ValueError(f"the loop's reference table has {loop.steps} steps, got steps={steps}")
        steps = loop.steps
        loop.need_d = loop.need_d or "d" in record
    else:
        if not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps must be a positive integer, got {steps!r}")
        if not isinstance(model, RobotModel):
            raise ValueError(f"model must be a RobotModel (rnnctl.BipedModel, rnnctl.load_mjcf(...), or a subclass of "
                             f"rnnctl.RobotModel) or a ClosedLoop, got {type(model).__name__}")
        if controller is None or trajectory is None:
            raise ValueError("simulate(model, controller, trajectory, steps, ...) needs a controller and a trajectory")
        fk = {"dtype": model.dtype, "device": model.device}
        ref = trajectory.table(steps, controller.dt, **fk) if isinstance(trajectory, Trajectory) else \
            torch.as_tensor(trajectory, **fk)
        if ref.shape != (steps + 2, model.n):
            raise ValueError(f"the reference table must have shape (steps + 2, n) = ({steps + 2}, {model.n}) for "
                             f"{model.name}, got {tuple(ref.shape)}")
        seeds = loop_options.get("seeds")
        if seeds is not None and not isinstance(seeds, Tensor):
            loop_options["seeds"] = list(seeds)
        loop = ClosedLoop(model, controller, ref, batch, faults, compensator, need_d="d" in record, **loop_options)
    B = loop.batch
    scan_chunk = default_chunk(loop.model.dtype) if scan_chunk is None else scan_chunk
    k0 = int(start_state.get("k", 0)) if isinstance(start_state, dict) else 0
    plan = plan_run(compile, threads, B, max(1, steps - k0), loop.model.device.type, loop.model, scan_chunk,
                    concurrent_jobs, mujoco=loop.plant is not None, unroll=scan_unroll, replay=scan_replay)
    caller_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(plan.eager_threads)
    try:
        return _drive(loop, steps, theta0, record, record_every, recovery_tol, progress, checkpoint_every,
                      on_checkpoint, start_state, compile, record_dtype, plan, scan_chunk, scan_unroll, scan_package,
                      scan_replay)
    finally:
        torch.set_num_threads(caller_threads)


def _drive(loop: ClosedLoop, steps: int, theta0, record, record_every, recovery_tol, progress, checkpoint_every,
           on_checkpoint, start_state, compile, record_dtype, plan, scan_chunk, scan_unroll,
           scan_package=False, scan_replay="auto") -> RolloutResult:
    """simulate's loop over the steps, with the eager thread count set; plan: plan_run's."""
    B, n, dt, compensator = loop.batch, loop.n, loop.dt, loop.compensator
    fk = loop.fk
    state = loop.init_state(theta0)
    rec = _Recorder(record, steps, record_every, B, fk, n, record_dtype)
    metrics = TrackingMetrics(loop.faults.onsets(steps * dt), dt, steps * dt, steps, recovery_tol, n=n)
    k0, wall0 = 0, 0.0
    if start_state is not None:
        k0, wall0 = _resume(start_state, B, steps, state, rec, metrics, compensator, loop.plant)
    elif compensator is not None:
        compensator.reset(u_prev=loop.rnn_input_of(state))

    def checkpoint(k: int) -> dict:
        return {"k": k, "batch": B, "steps_total": steps, "wall_time": wall0 + time.perf_counter() - t_start,
                "loop": state.state_dict(), "signals": rec.state_dict(), "metrics": metrics.state_dict(),
                "compensator": {n: v.detach().clone() for n, v in compensator.state_dict().items()}
                if compensator is not None else {},
                "plant": loop.plant.state_dict() if loop.plant is not None else {}}

    bar = _progress_bar(steps, k0, progress)
    t_start = time.perf_counter()
    mode, why, plan_threads, _ = plan
    step = Stepper(loop, compile, steps - k0, verbose=not bar.disable, plan=(mode, why))
    checkpointing = bool(checkpoint_every) and on_checkpoint is not None
    scan = None
    if mode == "scan":
        # Threads over the chunks, each chunk's kernels on one intra-op thread (set before the
        # compile: inductor writes its kernels for the thread count it sees).
        workers = plan_threads
        eager_threads = torch.get_num_threads()
        torch.set_num_threads(1)
        scan = make_scan(loop, tuple(rec.buf), normalize_setting(compile), chunk=scan_chunk, workers=workers,
                         unroll=scan_unroll, package=scan_package, replay=scan_replay,
                         metrics=metrics)  # (the metrics' sums in the scan's carry)
        if scan is None:  # eager after all (make_scan said why)
            torch.set_num_threads(eager_threads)
        elif not bar.disable:  # (a terminal: the bar would stand still through the compile without a word)
            def notice(package: bool) -> None:
                what, cold = ("building the closed-loop scan's AOTInductor package", 40) if package else \
                    ("compiling the closed-loop scan", 20)
                bar.write(f"rnnctl: {what} ({why}; about {cold} s with a cold inductor cache, less with a warm one; a "
                          "later run of this configuration loads it from disk)", file=sys.stderr)  # (bar cleared first)

            scan.on_compile = notice
    k = k0
    while k < steps:
        # A block of the scan where one fits before the next checkpoint (so that a resumed run
        # scans the same blocks) and the end; single eager steps elsewhere.
        bound = min(steps, (k // checkpoint_every + 1) * checkpoint_every) if checkpointing else steps
        done = 0
        run = scan.steps_from(k, bound) if scan is not None else 0
        if run:
            try:
                state, ys = scan(state, k, run)
                done = run
            except Exception as exc:  # the first call compiles; torch.compile's failures are many
                if scan.warm:
                    raise
                first = first_line(exc)
                if isinstance(exc, NoCompiler):  # (the scan checks the compiler as it starts compiling)
                    warn(f"sim.compile={normalize_setting(compile)}: {first}; running eagerly")
                else:
                    warn(f"sim.compile={normalize_setting(compile)}: torch.compile failed ({type(exc).__name__}: "
                         f"{first}); running eagerly")
                scan = None
                torch.set_num_threads(eager_threads)
        if done:  # the block's samples in one go (its stacked signals; the scan took the metrics' share)
            rec.block(k, ys)
        else:
            state, sig = step(state, k)
            rec(k, sig, compensator)
            metrics.update((k + 1) * dt, sig.e_next)  # diverged rollouts: frozen, finite, reported as None
            done = 1
        k += done
        if not bar.disable:
            bar.update(done)
            if k % 50 < done:
                bar.set_postfix(diverged=int((~state.alive).sum()), refresh=False)
        if checkpointing and (k % checkpoint_every == 0 or k == steps):
            on_checkpoint(k, checkpoint(k))  # and at the end: a finished run can be extended
    bar.close()
    wall = wall0 + time.perf_counter() - t_start

    diverged = ~state.alive
    guard = compensator.guard_count.clone() if compensator is not None else torch.zeros(B, dtype=torch.int64)
    per = metrics.results(diverged.cpu())
    div_cpu, step_cpu, guard_cpu = diverged.cpu(), state.div_step.cpu(), guard.cpu()
    for b, m in enumerate(per):
        m["diverged"] = bool(div_cpu[b])
        m["diverged_step"] = int(step_cpu[b]) if m["diverged"] else None
        m["guard_count"] = int(guard_cpu[b])
    times = torch.arange(0, steps, record_every, dtype=fk["dtype"]) * dt
    compiled = step.compiled or (scan is not None and scan.warm)
    compile_s = step.compile_s + (scan.compile_s if scan is not None else 0.0)
    return RolloutResult(times, rec.buf, diverged, state.div_step, per, guard, wall, state, dt, record_every,
                         compiled, compile_s, scan.workers if scan is not None else torch.get_num_threads(),
                         scan.chunk if scan is not None else None,
                         int(step.compiled) + (scan.block if scan is not None and scan.warm else 0),
                         scan is not None and scan.replaying, scan.replay_refused if scan is not None else None,
                         scan is not None and scan.replay_loaded,
                         scan.kept if scan is not None and not scan.replaying else None)


def _resume(st: dict, B: int, steps: int, state: LoopState, rec: _Recorder, metrics: TrackingMetrics,
            compensator: RNNCompensator | None, plant=None) -> tuple[int, float]:
    """Load a checkpoint dict into the run's pieces; returns (k, wall time so far)."""
    if st.get("batch") != B or not 0 < st.get("k", -1) < steps:
        raise ValueError(f"start_state is for batch {st.get('batch')} at step {st.get('k')}; this run has batch {B} "
                         f"and {steps} steps (more than the state's step: a longer run extends it)")
    k = int(st["k"])
    state.load_state_dict(st["loop"])
    rec.load_state_dict(st["signals"], k)
    metrics.load_state_dict(st["metrics"])
    if compensator is not None:
        compensator.load_state_dict(st["compensator"])
    if plant is not None:  # MuJoCo's own state (velocities, warm starts) is not in the loop state
        if not st.get("plant"):
            raise ValueError("start_state holds no MuJoCo plant state: it comes from a run on the torch plant")
        plant.load_state_dict(st["plant"])
    return k, float(st["wall_time"])
