"""The closed-loop step compiled by ``torch.compile`` (``sim.compile``), and when to use it.

:class:`CompiledStep` wraps a :class:`~rnnctl.sim.loop.ClosedLoop` and runs the same code,
``ClosedLoop.advance``, traced once into one graph by dynamo and compiled by inductor's CPU
backend (C++). Nothing in the step depends on a Python number but the static configuration:

* the step k enters as a 0-d int64 tensor and the reference rows theta_d(k-1..k+1) as a
  (3, n) slice; the time t = k Ts is a float64 tensor, and every fault is applied in its
  gated form (``Fault.phase`` is "mixed" for a tensor t; a gate of 1 or 0 is exact, so this
  is the eager loop's arithmetic);
* the small matrix products, the 6 x 6 Cholesky solve and the RTRL recursion switch to the
  fusable forms of :mod:`rnnctl.ops` while being traced.

The compiled loop's theta equals the eager loop's to 9e-16 rad over 200 steps with the
case-2 faults (tests/test_compiled.py asserts 1e-12), and to 5e-7 rad in float32; summation order differs by a few ulps,
which a chaotic setting (beta = 0.8, c = 2) amplifies like any other rounding.

What it costs and gains, measured on this project's 2-core VM (``benchmarks/speed_table.py``,
``benchmarks/auto_costs.py``, ``benchmarks/compile_times.py``; the README's speed section and
outputs/reference/ have the numbers): a compile takes tens of seconds with an empty inductor
cache and a few seconds once the cache holds it (the graph does not depend on the run's length,
so any later run of the same batch size and configuration hits it). The compiled program is kept
on disk as well (rnnctl.sim.kept, :data:`KEEP_STEPS`), so that a later process of the same
configuration loads it without dynamo's trace, which is most of a warm compile. The compiled step removes the
eager step's per-operation cost but is called once per step; the scan (rnnctl.sim.scan) also
removes most of that per-call cost, and compiles about as long. So ``sim.compile=auto``
estimates each path's run time (:func:`estimate_step_s`, on the threads the run would get) and
cold compile (:func:`cold_compile_s`, by robot), and takes the compiled path that ends soonest
among those whose estimated saving over eager is at least AUTO_MARGIN cold compiles
(:func:`choose_mode`, :func:`plan_run`): long runs. Every standard run of this project (33 to 448
rollouts of 1000 steps) stays eager under ``auto``, the default ``python train_sim.py`` included.
"""
from __future__ import annotations

import contextlib
import copy
import functools
import sys
import threading
import time
import types
import warnings
from dataclasses import fields
from typing import NamedTuple

import torch

from . import strides
from .loop import ClosedLoop, LoopState, StepSignals
from .threads import choose_threads, usable_cores

COMPILE_SETTINGS = ("auto", "true", "false", "scan")  # scan: rnnctl.sim.scan (experimental)
# The compiled step's program kept on disk (rnnctl.sim.kept, as the compiled scan's): a later
# process loads it without dynamo's trace. A switch for A/B measurements.
KEEP_STEPS = True
STEP_OPTIONS = {"cpp_wrapper": True}  # one C++ call per step instead of a Python wrapper around the kernels

# What choose_mode estimates with: seconds per step of the biped's closed loop (paper case 2,
# PD+RNN, float64), fitted by benchmarks/auto_costs.py to bench_rollout.py's rows and rounded
# (outputs/reference/auto_costs.md has the fit against each measurement), and cold compile times.
# Eager and the compiled step: a + b B on one thread up to L2_BATCH rollouts, b_past per
# rollout beyond (their buffers leave L2).
EAGER_STEP_S = (8.2e-4, 1.26e-5)
COMPILED_STEP_S = (1.6e-4, 1.22e-5)
L2_BATCH, EAGER_STEP_S_PAST_L2, COMPILED_STEP_S_PAST_L2 = 256, 2.0e-5, 1.65e-5
# The scan: a + c b per chunk of b rollouts on one thread (a batch runs as scan_chunks chunks of
# scan_chunk_size), c_past per rollout of a chunk beyond L2_BATCH (a chunk that large: only
# with sim.scan_chunk=0 or a large sim.scan_chunk).
SCAN_STEP_S = (2.9e-5, 9.7e-6)
SCAN_STEP_S_PAST_L2 = 2.2e-5
# The scan replayed (sim.scan_replay, rnnctl.sim.replay; the biped's step has no matrix
# products, so auto replays it): a + c b per chunk as the scan's, fitted to five runs on the
# Zen 1 VM of 2026-12-22, three before and two after the hand-written solve, those two in a
# slower hour (outputs/reference/auto_costs_zen1_vm_2026-12-22.md). The eager, compiled-step and
# scan step costs above stay those of 2026-12-15's VM, whose eager step was the fastest
# measured (on the Zen 1 VM it ran 3-4 times as slow): so auto's savings are the smallest any
# measured VM gave.
REPLAY_STEP_S = (2.8e-6, 8.8e-6)
# n threads run the eager step (from 256 rollouts: rnnctl/sim/threads.py) or the scan's chunks
# (from two chunks) 1 + THREAD_GAIN (n - 1) times as fast: fitted to 2 threads on the 2-core VM;
# more threads are extrapolated (unmeasured). The replay's chunks: REPLAY_THREAD_GAIN.
THREAD_GAIN = 0.65
REPLAY_THREAD_GAIN = 0.45
# Cold compiles (s). The biped's closed form; any other robot as the rigid-body model, measured
# with the Panda (7 joints) and, past 7 joints, scaled by (n / 7)^2 (unmeasured: its code grows
# with the joint pairs).
# Measured on the Zen 1 VM of 2026-12-21/22 (the three modes in turns at B = 1 and 16, and
# compile_times.py's configurations; docs/speed.md, eleventh session), the largest rounded up:
# the compiled step 30-36 s; the compiled scan (torch.compile's, not replayed) 43-53 s, 63.5 s
# at B = 1024; the replay (one iteration compiled, its tape recorded and checked per chunk)
# 25-39 s, and once 44.5 s at B = 1024 (where the saving is so large that AUTO_MARGIN covers
# it: 40 s, so that for one rollout the replay pays before the compiled step, as it runs
# faster from its first block). One step an iteration (sim.scan_unroll's default).
COLD_COMPILE_S = 36.0
SCAN_COLD_COMPILE_S = 64.0
REPLAY_COLD_COMPILE_S = 40.0
# Each further step an iteration of the scan's body adds this share of its cold compile (two:
# 1.28 times measured, four: 2.5 times, docs/speed.md; fitted to four, so it overestimates two).
UNROLL_COMPILE_GROWTH = 0.5
# The rigid-body model's traced products are broadcasts and sums (so that its scan replays), a
# larger graph than its library products were: on the AVX2 VM its compiled step took 67 s cold
# and its compiled scan up to 72 s (docs/speed.md, sixth session). Its replay computes M, the
# bias and the solve by hand (rnnctl.sim.rigid, .solve): RIGID_REPLAY_COLD_COMPILE_S, the
# Panda's largest at B = 16 on the Zen 1 VM of 2026-12-22 (28.8-33.0 s), rounded up.
RIGID_COLD_COMPILE_S, RIGID_SCAN_COLD_COMPILE_S = 70.0, 75.0
RIGID_REPLAY_COLD_COMPILE_S = 35.0
# auto compiles where the estimated time saved is at least this many cold compiles: the margin
# for the estimate's error (the fit's residuals, this VM's 10-20 % run-to-run noise). A warm
# inductor cache makes a compile a few seconds, so a run that compiles gains more than estimated.
AUTO_MARGIN = 1.5

# How inductor builds the scan (rnnctl.sim.scan adds its cache mark). cpp_wrapper: the wrapper
# around the kernels (the scan's loop over a block's steps, the buffers, the kernel calls) in C++.
# By default inductor compiles that wrapper and the kernels as one file at -O3, and GCC at -O3
# on the wrapper (long straight-line code of tensor handles) took most of the Panda scan's cold
# compile. Built as two files, the wrapper at -O2 and the kernels at -O3, the scan compiles in
# well under half the time for the Panda, a little less for the biped, and runs within a few
# per cent as fast (at -O1, inductor's default for a separate wrapper, the Panda's ran slower;
# at -O3 the compile took as long as the one file): benchmarks/compile_times.py,
# outputs/reference/compile_times.md, docs/speed.md. Not for the compiled step, one call per
# step: two files cut its cold compile by a tenth and lowered the Panda's rate by several per
# cent (docs/speed.md).
BUILD_OPTIONS = {"cpp_wrapper": True, "cpp_wrapper_build_separate": True,
                 "aot_inductor.compile_wrapper_opt_level": "O2"}


@contextlib.contextmanager
def parallel_cpp_build():
    """While inductor builds a program as two C++ files (BUILD_OPTIONS): compile both at once,
    then link, instead of one after the other (inductor's own worker, torch 2.13). GCC on the
    wrapper and on the kernels takes most of a cold compile, a good part of it on each file, so
    on two cores this shortens the build by the shorter one's time (docs/speed.md). Does
    nothing where inductor's worker is not there (another torch) or only one core is usable.
    Process-wide while it lasts: the scan's first call, which runs alone (ScanBlock)."""
    try:
        from torch._inductor import codecache

        original = codecache._worker_compile_cpp
        codecache.LOCK_TIMEOUT  # noqa: B018  (what _compile_two_then_link reads)
    except (ImportError, AttributeError):
        original = None
    if original is None or usable_cores() < 2:
        yield
        return
    codecache._worker_compile_cpp = _compile_two_then_link
    try:
        yield
    finally:
        codecache._worker_compile_cpp = original


def _compile_two_then_link(lock_path: str, builders) -> None:
    """inductor's build worker (the lock, then each builder whose output is not there yet),
    with the two compiles of a (wrapper, kernels, linker) build in two threads (GCC runs as
    child processes: the threads only wait)."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    from torch._inductor.codecache import LOCK_TIMEOUT
    from torch.utils._filelock import FileLock

    def build(builder) -> None:
        if not os.path.exists(builder.get_target_file_path()):
            builder.build()

    with FileLock(lock_path, timeout=LOCK_TIMEOUT):
        if len(builders) == 3:
            with ThreadPoolExecutor(2, thread_name_prefix="rnnctl-cxx") as pool:
                list(pool.map(build, builders[:2]))  # (re-raises a failed compile)
            build(builders[2])
        else:
            for builder in builders:
                build(builder)


@contextlib.contextmanager
def parallel_object_builds():
    """While AOTInductor builds a package (rnnctl.sim.package): each C++ object (the wrapper,
    the kernels) is compiled in a thread of its own as it is asked for, and the next build
    of anything else (the constants' object, the link) waits for them all; inductor asks for them one
    after the other (AotCodeCompiler.compile, torch 2.13), and the wrapper and the kernels each
    take GCC several seconds. Only the builds of the thread that entered; every object is done,
    or its failure raised, when this exits. Does nothing where inductor's CppBuilder is not
    there (another torch) or only one core is usable."""
    try:
        from torch._inductor.cpp_builder import CppBuilder

        original = CppBuilder.build
    except (ImportError, AttributeError):
        original = None
    if original is None or usable_cores() < 2:
        yield
        return
    from concurrent.futures import ThreadPoolExecutor

    me, pending = threading.get_ident(), []
    pool = ThreadPoolExecutor(2, thread_name_prefix="rnnctl-cxx")  # GCC runs as a child: the threads wait

    def wait_all() -> None:
        done, pending[:] = list(pending), []
        for f in done:
            f.result()  # (re-raises a failed compile)

    def build(self, *a, **k):
        if threading.get_ident() != me:
            return original(self, *a, **k)
        sources = str(getattr(self, "_sources_args", "")).split()  # (CppBuilder's own: the sources, joined)
        if getattr(self, "_compile_only", None) is True and sources and all(x.endswith(".cpp") for x in sources):
            # an object of C++ that stays where it is (the constants' .S is removed once it is built)
            pending.append(pool.submit(original, self, *a, **k))
            return None
        wait_all()
        return original(self, *a, **k)

    CppBuilder.build = build
    try:
        yield
        wait_all()
    finally:
        CppBuilder.build = original
        pool.shutdown(wait=True)


def inductor_options(wanted: dict) -> dict:
    """wanted, less the keys this torch's inductor does not have (an unknown key would fail the
    compile, and torch>=2.4 is allowed: the two-file build came later than cpp_wrapper)."""
    from torch._inductor import config

    have = config.get_config_copy()
    return {k: v for k, v in wanted.items() if k in have}


def prefetch_vec_isa() -> threading.Thread | None:
    """Start inductor's probe of this CPU's vector instruction sets in a background thread.

    The probe runs once per process, at the first compile of a C++ kernel (a warm compile
    included): it builds and loads a test library per instruction set in child processes,
    mostly waiting on them (about a second). Started when a compiled program is set up, it
    overlaps dynamo's tracing of that program instead of following it. Inductor keeps the
    result (functools.cache); if the compile needs it before the thread is done, inductor
    probes again itself, which costs the overlap and nothing else. Returns the thread, or None
    where the probe has already run (or inductor's module is missing or changed: then nothing
    is done here, and inductor probes as it would have).

    What the probe imports is imported here first, on the caller's thread, so that the thread
    imports nothing: two threads importing torch's modules at once can fail (seen as a
    ModuleNotFoundError for torch._dynamo.debug_utils in the compile that raced the thread).
    tests/test_compiled.py checks that the thread imports no module.
    """
    try:
        import torch.utils._filelock  # noqa: F401  (the probe's imports: see above)
        import torch.utils.cpp_extension  # noqa: F401
        import torch.utils.file_baton  # noqa: F401
        from torch._inductor import codecache, cpp_builder, cpu_vec_isa  # noqa: F401

        probe = cpu_vec_isa.valid_vec_isa_list
        if probe.cache_info().currsize:  # (functools.cache's own record: already probed)
            return None
    except Exception:
        return None

    def run() -> None:
        try:
            probe()
        except Exception:  # inductor will meet the same failure and report it itself
            pass

    thread = threading.Thread(target=run, name="rnnctl-vec-isa-probe", daemon=True)
    thread.start()
    return thread


def compiler_problem() -> str | None:
    """Why torch.compile cannot build CPU kernels here (no C++ compiler), or None."""
    try:
        from torch._inductor.cpp_builder import get_cpp_compiler

        get_cpp_compiler()
    except Exception as exc:  # inductor raises its own InvalidCxxCompiler; any failure means no
        return f"no usable C++ compiler ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
    return None


class NoCompiler(RuntimeError):
    """No usable C++ compiler, found as a compile was about to start (the scan checks only then
    where a replay kept on disk may spare the compile: rnnctl.sim.scan). The message says why."""


def loop_problem(loop: ClosedLoop, compiler: bool = True) -> str | None:
    """Why this loop cannot run compiled, as the step or as the scan (the MuJoCo plant, no C++
    compiler, check_autograd), or None. compiler: False to leave the compiler out (checked
    later)."""
    if loop.plant is not None:
        return "the MuJoCo plant steps outside torch"
    problem = compiler_problem() if compiler and loop.model.device.type == "cpu" else None  # imports inductor
    if problem is None and loop.compensator is not None and loop.compensator.check_autograd:
        problem = "check_autograd reads the sensitivity back every step"
    return problem


def normalize_setting(setting: str | bool) -> str:
    """"auto", "true", "false" or "scan" from a config value (YAML may give a bool)."""
    if isinstance(setting, bool):
        return "true" if setting else "false"
    s = str(setting).lower()
    if s not in COMPILE_SETTINGS:
        raise ValueError(f"compile must be one of {COMPILE_SETTINGS} (or a bool), got {setting!r}")
    return s


def estimate_step_s(mode: str, batch: int, threads: int = 1, chunk: int | None = None) -> float:
    """Estimated seconds per step of ``batch`` biped rollouts (float64) in ``mode`` ("eager",
    "step", "scan" or "replay": the scan replayed) on ``threads`` threads (for the scan: the
    threads taking its chunks, of at most ``chunk`` rollouts, default SCAN_CHUNK), from the
    fitted constants above."""
    from .scan import SCAN_CHUNK, scan_chunk_size, scan_chunks  # (scan imports this module)

    def gain(n: int, by: float = THREAD_GAIN) -> float:
        return 1.0 + by * (max(1, n) - 1)

    def linear(a: float, b: float, b_past: float, rollouts: int) -> float:
        return a + b * min(rollouts, L2_BATCH) + b_past * max(0, rollouts - L2_BATCH)

    if mode == "eager":
        return linear(*EAGER_STEP_S, EAGER_STEP_S_PAST_L2, batch) / gain(threads)
    if mode == "step":
        return linear(*COMPILED_STEP_S, COMPILED_STEP_S_PAST_L2, batch)  # one thread (two were slower)
    if mode in ("scan", "replay"):  # per chunk, the chunks over the threads
        step_s, by = (SCAN_STEP_S, THREAD_GAIN) if mode == "scan" else (REPLAY_STEP_S, REPLAY_THREAD_GAIN)
        chunk = SCAN_CHUNK if chunk is None else chunk
        n = scan_chunks(batch, chunk, threads)
        per_chunk = linear(*step_s, SCAN_STEP_S_PAST_L2, scan_chunk_size(batch, chunk, threads))
        return n * per_chunk / gain(min(threads, n), by)
    raise ValueError(f"mode must be eager, step, scan or replay, got {mode!r}")


def cold_compile_s(mode: str, robot=None, unroll: int = 1, replay: bool = False) -> float:
    """The estimated cold compile (s) of the compiled ``mode`` ("step" or "scan") for ``robot``
    (a RobotModel; None: the biped); unroll: the scan's steps an iteration; replay: the scan
    replayed (:func:`replay_expected`)."""
    from ..robots.biped import BipedModel

    grow = 1.0 + UNROLL_COMPILE_GROWTH * (unroll - 1) if mode == "scan" else 1.0
    replayed = replay and mode == "scan"
    if robot is None or isinstance(robot, BipedModel):
        return grow * (REPLAY_COLD_COMPILE_S if replayed else SCAN_COLD_COMPILE_S if mode == "scan" else COLD_COMPILE_S)
    base = RIGID_REPLAY_COLD_COMPILE_S if replayed else RIGID_SCAN_COLD_COMPILE_S if mode == "scan" else \
        RIGID_COLD_COMPILE_S
    return grow * base * max(1.0, (int(getattr(robot, "n", 7)) / 7) ** 2)


def replay_expected(setting: bool | str, robot=None) -> bool:
    """Whether the scan would run replayed under sim.scan_replay = ``setting`` (True, False or
    "auto"): yes unless it is False, since neither the biped's closed form nor the rigid-body
    model (rnnctl.ops' traced forms) has a matrix product that inductor leaves to a library. A
    robot model of a user's own that has one is refused before compiling and runs the
    compiled scan, at a cost auto has then underestimated."""
    return setting is not False


def choose_mode(setting: str | bool, batch: int, steps: int, device: str = "cpu", threads: int = 1,
                scan_threads: int | None = None, robot=None, chunk: int | None = None,
                unroll: int = 1, replay: bool = False) -> tuple[str, str]:
    """How to run ``batch`` rollouts x ``steps`` steps: "eager", "step" (the compiled step) or
    "scan" (rnnctl.sim.scan), and why (one phrase).

    "true", "false" and "scan" are obeyed (they still fall back to eager where compiling
    cannot work, see :func:`simulate`'s ``compile``). "auto" takes, on the CPU, the compiled
    path that ends soonest, its cold compile included, among those whose estimated saving over
    eager is at least AUTO_MARGIN cold compiles (:func:`estimate_step_s`, :func:`cold_compile_s`).
    threads: the eager run's intra-op threads; scan_threads: the threads that would take the
    scan's chunks (default: threads); robot: the RobotModel (its cold compile); chunk: the
    scan's sim.scan_chunk (None: SCAN_CHUNK); unroll: its sim.scan_unroll (a longer compile;
    the run is estimated as with one step an iteration, which is at most slower); replay: the
    scan would run replayed (:func:`replay_expected`; its costs, "replay" in estimate_step_s,
    and its own cold compile, REPLAY_COLD_COMPILE_S). The step
    costs are the biped's: for a heavier robot both eager and compiled steps cost more, so its
    saving is underestimated (auto is then only more careful).
    """
    s = normalize_setting(setting)
    if s != "auto":
        return {"true": "step", "false": "eager", "scan": "scan"}[s], f"sim.compile={s}"
    if str(device).split(":")[0] != "cpu":
        return "eager", "auto: compiled loop measured on the CPU only"
    eager = steps * estimate_step_s("eager", batch, threads)
    options = {"scan": steps * estimate_step_s("replay" if replay else "scan", batch,
                                               threads if scan_threads is None else scan_threads, chunk),
               "step": steps * estimate_step_s("step", batch)}
    if threads > 1:  # the compiled step is measured on one thread (on two it was slower: docs/speed.md)
        del options["step"]
    cold = {m: cold_compile_s(m, robot, unroll, replay) for m in options}
    paying = {m: run + cold[m] for m, run in options.items() if eager - run >= AUTO_MARGIN * cold[m]}
    if paying:
        mode = min(paying, key=paying.get)
        return mode, f"auto: the compiled {mode} saves about {eager - options[mode]:.0f} s of {eager:.0f} s"
    return "eager", (f"auto: a compile (~{min(cold.values()):.0f} s cold or more) would not pay for "
                     f"{batch} x {steps} steps")


class RunPlan(NamedTuple):
    """plan_run's answer: the mode and why (choose_mode's), the run's threads (the eager step's
    intra-op threads or, for the scan, the threads taking its chunks) and the eager threads
    (what eager steps run on either way: a scan's fallback and the steps between its blocks)."""

    mode: str
    why: str
    threads: int
    eager_threads: int


def plan_run(compile: str | bool, threads: str | int | None, batch: int, steps: int, device: str = "cpu",
             robot=None, chunk: int | None = None, concurrent_jobs: int = 1, mujoco: bool = False,
             unroll: int | None = None, replay: bool | str = False) -> RunPlan:
    """How simulate runs (:class:`RunPlan`), by :func:`choose_mode` and
    rnnctl.sim.threads.choose_threads under the ``threads`` setting (None: torch's own count).
    mujoco: MuJoCo is the plant, which steps outside torch: eager under auto (true and scan
    are obeyed, and fall back with a word). The app calls it for its header with what it passes
    to simulate, so both agree. unroll: the scan's sim.scan_unroll (None: its default);
    replay: its sim.scan_replay (True, False or "auto": :func:`replay_expected`)."""
    from .scan import check_unroll, default_chunk, scan_chunks

    if mujoco and normalize_setting(compile) == "auto":
        compile = "false"
    if chunk is None:
        chunk = default_chunk(robot.dtype if robot is not None else torch.float64)
    unroll = check_unroll(unroll)
    setting = normalize_setting(compile)
    eager_threads = torch.get_num_threads() if threads is None else choose_threads(threads, batch, concurrent_jobs)

    def plan(load: float | None) -> RunPlan:
        """The plan with the scan's threads under ``load`` (None: the machine's, as choose_threads reads it)."""
        if threads is None:
            cores = torch.get_num_threads()
        elif setting in ("false", "true"):  # (no scan to run: its threads are not asked for)
            cores = eager_threads
        else:  # the scan's, at most one a rollout
            cores = choose_threads(threads, batch, concurrent_jobs, chunks=batch, load=load)
        scan_threads = min(cores, scan_chunks(batch, chunk, cores))  # no more threads than chunks
        mode, why = choose_mode(compile, batch, steps, device, threads=eager_threads, scan_threads=scan_threads,
                                robot=robot, chunk=chunk, unroll=unroll, replay=replay_expected(replay, robot))
        return RunPlan(mode, why, scan_threads if mode == "scan" else eager_threads, eager_threads)

    if setting != "auto" or threads is None:
        return plan(None)
    # auto: first as if every core were free (a look at the load costs rnnctl.sim.threads.
    # LOAD_SAMPLE_S); a scan that does not pay on free cores pays on none, and only a plan that
    # takes the scan needs the cores really free
    best_case = plan(0.0)
    return best_case if best_case.mode != "scan" else plan(None)


def choose_compile(setting: str | bool, batch: int, steps: int, device: str = "cpu") -> tuple[bool, str]:
    """Whether :func:`choose_mode` compiles (the step or the scan), and why."""
    mode, why = choose_mode(setting, batch, steps, device)
    return mode != "eager", why


# LoopState fields that are the same tensor as another when no sensor fault acts.
_UNSENSED_ALIASES = {"theta_m": "theta", "theta_m_prev": "theta_prev", "e_true": "e", "e_true_prev": "e_prev"}


def pack_state(s: LoopState, names: list[str]) -> tuple:
    """The fields ``names`` of a loop state as a tuple of distinct tensors, the compiled
    programs' input. The eager initial state may alias (theta_m is theta before a sensor fault
    acts); the compiled outputs never do. Aliases are copied so that every call sees one layout."""
    out, seen = [], set()
    for n in names:
        t = getattr(s, n)
        if id(t) in seen:
            t = t.clone()
        seen.add(id(t))
        out.append(t)
    return tuple(out)


def unpack_state(tensors, names: list[str], aliases: dict[str, str]) -> LoopState:
    """pack_state's inverse at k = 0 (the caller sets k): the aliased fields point at their twins."""
    d = dict(zip(names, tensors))
    d.update({alias: d[name] for alias, name in aliases.items()})
    return LoopState(**d, k=0)


def _fresh_function(fn):
    """A copy of fn with its own code object, so that dynamo keeps this loop's compiled
    graphs in their own cache (released with it) instead of piling up entries under one
    code object across loops until its recompile limit."""
    return types.FunctionType(fn.__code__.replace(), fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__)


def _traceable(loop: ClosedLoop) -> ClosedLoop:
    """A shallow copy of the loop whose shared (0-d) PD gains are (1, n) rows of the same values.

    Dynamo turns a 0-d tensor input into a Python float symbol, which inductor's scalar pass
    then gives up on, restarting the whole trace with it specialized: a second trace of the
    step, a quarter of the compile (the compiled step's and the scan's alike). A row multiplies
    as the scalar does, element by element.
    """
    ctl = loop.controller
    if ctl.kp.ndim and ctl.kd.ndim:
        return loop
    ctl = copy.copy(ctl)
    for name in ("kp", "kd"):
        g = getattr(ctl, name)
        if g.ndim == 0:
            setattr(ctl, name, g.expand(1, loop.n).clone())
    out = copy.copy(loop)
    out.controller = ctl
    return out


def _step_compiled(body):
    """torch.compile's program of a CompiledStep's ``body`` (a function of the body alone, not of
    the step: a program held for later steps, rnnctl.sim.kept.PROGRAMS, must not hold its loop)."""
    return torch.compile(_fresh_function(body), fullgraph=True, dynamic=False, options=dict(STEP_OPTIONS))


class CompiledStep:
    """``ClosedLoop.step`` compiled: ``state, sig = CompiledStep(loop)(state, k)``.

    The first call traces and compiles (seconds, see the module docstring; ``warm`` says it
    has, ``compile_s`` holds how long). Raises whatever torch.compile raises; :class:`Stepper`,
    what simulate steps with, catches it and goes on eagerly. Pass it the states of this loop only (``init_state`` and
    what it returns): after the first call it skips dynamo's guards, which would otherwise
    check every call that the inputs still have the shapes it was compiled for.
    """

    def __init__(self, loop: ClosedLoop):
        t_setup = time.perf_counter()
        if loop.model.device.type == "cpu":
            strides.install()  # (an exact shortcut for inductor's stride analysis: rnnctl.sim.strides)
            prefetch_vec_isa()  # (its imports are part of compiling: in compile_s)
        self.loop = loop
        self.compile_s = 0.0
        self._k = torch.arange(loop.steps + 1, device=loop.model.device)
        # Without sensor faults theta_m is theta and e_true is e: pass each tensor once
        # (dynamo guards on aliasing between inputs).
        self._aliases = {} if loop.sensed else _UNSENSED_ALIASES
        self._names = [f.name for f in fields(LoopState) if f.name != "k" and f.name not in self._aliases]

        names, aliases = self._names, self._aliases
        sig_names = self._sig_names = [f.name for f in fields(StepSignals)]

        # The reference rows come in as a (3, n) slice rather than gathered from the whole
        # table, so the graph does not depend on the run's length: inductor's on-disk cache
        # then serves any later run of the same batch size and configuration. The loop comes
        # in as an argument, read through it (a kept program, rnnctl.sim.kept, holds no object).
        self._traced = _traceable(loop)  # the same loop (the same compensator), its shared gains as rows

        def body(loop_, tensors, k_t, rows):
            s = unpack_state(tensors, names, aliases)
            new, sig = loop_.advance(s, k_t, loop_.phase_at(loop_.time_of(k_t)), rows)
            return tuple(getattr(new, n) for n in names), tuple(getattr(sig, n) for n in sig_names)

        self._body = body
        self._fn = None  # torch.compile's program, or the kept one (made by the first call)
        # how the program came: "loaded" (kept on disk), "held" (kept earlier in this process),
        # "stored" (compiled and kept now), "compiled" (compiled, not kept), None (not yet)
        self.kept: str | None = None
        self.warm, self._skip = False, True
        self._setup_s = time.perf_counter() - t_setup

    def _torch_compiled(self):
        """torch.compile's program of the step (as without a kept one)."""
        return _step_compiled(self._body)

    def _open_kept(self, args: tuple):
        """The step's program kept on disk for this configuration (rnnctl.sim.kept: its key,
        rnnctl.sim.package.configuration, of the loop, the arguments' layouts and the
        environment), checked on this first step against the eager step, each on a copy of the
        loop; or compiled ahead of time now and kept there. None where there can be none (torch
        before 2.10, not the CPU, an unkeyable loop, a loop that cannot be copied for the
        check): torch.compile's program runs as before."""
        from . import kept
        from .package import agree, configuration, keyed

        if self.loop.model.device.type != "cpu" or not kept.available():
            return None
        conf = keyed(lambda: configuration(
            [(self._traced, None, args)],
            [f"kept_step={kept.KEPT_FORMAT}", f"options={sorted(STEP_OPTIONS.items())!r}", f"state={self._names}",
             f"aliases={sorted(self._aliases.items())}", f"signals={self._sig_names}"]),
            "sim.compile: the compiled step")
        if conf is None or conf.key is None:
            return None
        program, path = kept.PROGRAMS.take(conf.key), kept.path_of(conf.key)
        if program is not None:
            self.kept = "held"
            return program
        if path.exists():
            # the check's two copies of the loop and the step's arguments (a step changes its
            # loop's network; nothing of the run's own may change before the check has passed)
            try:
                (a, a_args), (b, b_args) = (copy.deepcopy((self._traced, args)) for _ in range(2))
            except Exception:  # (a loop of a user's own that cannot be copied: no check, not kept)
                return None

            def first(loaded) -> None:
                got, want = loaded(a, *a_args), self._body(b, *b_args)  # (the body, run eagerly)
                got, want = (torch.utils._pytree.tree_leaves(out) for out in (got, want))
                if [g is None for g in got] != [w is None for w in want]:  # (signals a loop does not make)
                    raise RuntimeError("its first step returned other signals than the eager step")
                excess = agree([g for g in got if g is not None], [w for w in want if w is not None])
                if excess is not None:
                    raise RuntimeError(f"its first step missed the eager step's by {excess:.3g} past the tolerance")

            got = kept.load_checked(path, STEP_OPTIONS, first, "sim.compile", "step", "compiling the step again")
            if got is not None:
                program = kept.Guarded(got[0], functools.partial(_step_compiled, self._body))
                kept.PROGRAMS.keep(conf.key, program)
                self.kept = "loaded"
                return program
        ahead, self.kept = kept.compile_and_store(_fresh_function(self._body), STEP_OPTIONS, (self._traced, *args),
                                                  path, conf.lines, "sim.compile", "compiled step")
        if ahead is None:
            return None
        program = kept.Guarded(ahead, functools.partial(_step_compiled, self._body))
        kept.PROGRAMS.keep(conf.key, program)
        return program

    def _unpack(self, tensors) -> LoopState:
        return unpack_state(tensors, self._names, self._aliases)

    def _pack(self, s: LoopState) -> tuple:
        return pack_state(s, self._names)

    def __call__(self, s: LoopState, k: int) -> tuple[LoopState, StepSignals]:
        B, dtype, steps = self.loop.batch, self.loop.fk["dtype"], self.loop.steps
        if s.theta.shape != (B, self.loop.n) or s.theta.dtype != dtype or not 0 <= k < steps:
            raise ValueError(f"CompiledStep: a state of this loop ({B} rollouts, {dtype}) and 0 <= k < {steps} "
                             f"are needed; got theta {tuple(s.theta.shape)} {s.theta.dtype} at k = {k}")
        args = (self._pack(s), self._k[k], self.loop.ref[k:k + 3])
        if not self.warm:
            t0 = time.perf_counter()
            with warnings.catch_warnings():  # torch's own deprecation notices while compiling
                warnings.filterwarnings("ignore", category=FutureWarning, module=r"torch\.")
                warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.")
                if self._fn is None:
                    self._fn = (self._open_kept(args) if KEEP_STEPS else None) or self._torch_compiled()
                    self.kept = self.kept or "compiled"  # (torch.compile's: not kept)
                out = self._fn(self._traced, *args)
            self.compile_s, self.warm = self._setup_s + time.perf_counter() - t0, True
        elif self._skip:
            try:
                with _skip_guards():
                    out = self._fn(self._traced, *args)
            except RuntimeError as exc:  # a recompile was due after all: raised before running
                if "skip_guard_eval_unsafe" not in str(exc):
                    raise
                self._skip = False
                out = self._fn(self._traced, *args)
        else:
            out = self._fn(self._traced, *args)
        tensors, sig = out
        new = self._unpack(tensors)
        new.k = k + 1
        return new, StepSignals(*sig)


class Stepper:
    """The step :func:`rnnctl.sim.rollout.simulate` calls: ``loop.step``, or the compiled step
    where ``setting`` asks for it (:func:`choose_mode`) and it can work. Where it cannot
    (no C++ compiler, ``check_autograd``, or a first, compiling call that raises: nothing has
    run then, the state is unchanged) one line on stderr says so and the run goes on eagerly.

    compiled: whether the steps ran compiled; compile_s: s spent on it (importing inductor,
    finding a compiler, the first call), 0 eager.
    """

    def __init__(self, loop: ClosedLoop, setting: str | bool, steps: int, verbose: bool = False,
                 plan: tuple[str, str] | None = None):
        """plan: (mode, why) decided already (simulate's plan_run); None: choose_mode's, on one thread."""
        t0 = time.perf_counter()
        self.loop, self._compiled, self._setup_s = loop, None, 0.0
        device = loop.model.device.type
        mode, why = plan if plan is not None else choose_mode(setting, loop.batch, steps, device, robot=loop.model)
        if mode != "step":  # eager, or the driver scans blocks (rnnctl.sim.scan) and steps the rest eagerly
            return
        problem = loop_problem(loop)
        if problem is not None:  # (auto stays eager with MuJoCo without a word: nothing to compile around it)
            if loop.plant is None or normalize_setting(setting) == "true":
                warn(f"sim.compile: {problem}; running eagerly")
            return
        if verbose:  # (tqdm's write: a progress bar on stderr is cleared for the line, not run into)
            from tqdm.auto import tqdm

            tqdm.write(f"rnnctl: compiling the closed-loop step with torch.compile ({why}; about 20 s with a cold "
                       "inductor cache, a few s with a warm one)", file=sys.stderr)
        self._setup_s = time.perf_counter() - t0  # (CompiledStep counts its own setup in its compile_s)
        self._compiled = CompiledStep(loop)

    @property
    def compiled(self) -> bool:
        return self._compiled is not None

    @property
    def compile_s(self) -> float:
        return self._setup_s + self._compiled.compile_s if self._compiled is not None else 0.0

    def __call__(self, state: LoopState, k: int) -> tuple[LoopState, StepSignals]:
        step = self._compiled
        if step is None:
            return self.loop.step(state, k)
        if step.warm:  # compiled already
            return step(state, k)
        try:
            return step(state, k)
        except Exception as exc:  # torch.compile's failures are many and version-dependent
            warn(f"torch.compile failed ({type(exc).__name__}: {first_line(exc)}); running eagerly "
                 "(sim.compile=false skips the attempt)")
            self._compiled = None
            return self.loop.step(state, k)


def _skip_guards():
    """Skip dynamo's guard checks after the first call (torch >= 2.6): between two steps of
    one loop nothing a guard tests can change (same tensors' shapes, dtypes, devices)."""
    stance = getattr(torch.compiler, "set_stance", None)
    if stance is None:
        return contextlib.nullcontext()
    try:
        return stance(skip_guard_eval_unsafe=True)
    except TypeError:  # a torch without that option
        return contextlib.nullcontext()


def warn(message: str) -> None:
    """One line on stderr, as the rest of rnnctl's run-time warnings."""
    print(f"rnnctl: warning: {message}", file=sys.stderr, flush=True)


def first_line(exc: BaseException) -> str:
    """An exception's message as a warning quotes it: its first line, at most 160 characters
    (torch.compile's failures run to pages)."""
    text = str(exc).strip()
    return text.splitlines()[0][:160] if text else ""
