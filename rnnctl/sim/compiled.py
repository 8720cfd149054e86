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
paper case 2, one thread; the README's speed section has the table): a compile takes 22-25 s
with an empty inductor cache and about 5 s once the cache holds it (the graph does not depend
on the run's length, so any later run of the same batch size and configuration hits it). In
float64 the compiled step is 4.2 times as fast as the eager one at B = 1 (5,919 against 1,405
rollout-steps/s) and 2.2 times at B = 16, but from B = 256 two eager threads beat it and at
B = 4096 it is slower than one eager thread: from about 64 rollouts it is bound by its own
kernel's arithmetic. The scan (rnnctl.sim.scan) removes most of the per-call cost but
compiles for longer. So ``sim.compile=auto`` takes the compiled step or the scan only where
the estimated time saved is more than twice that path's cold compile, the faster of the two
where both pay (:func:`choose_mode`, on the constants below): long runs of small batches.
Every standard run of this project (33 to 448 rollouts of 1000 steps) stays eager under
``auto``, the default ``python train_sim.py`` included.
"""
from __future__ import annotations

import contextlib
import copy
import sys
import threading
import time
import types
import warnings
from dataclasses import fields

import torch

from .loop import ClosedLoop, LoopState, StepSignals

COMPILE_SETTINGS = ("auto", "true", "false", "scan")  # scan: rnnctl.sim.scan (experimental)

# Measured (module docstring), float64, 1 thread: eager and compiled seconds per step as
# a + b B (rollouts) up to AUTO_MAX_BATCH, past which the compiled step is no faster; and
# the cold compile time. Used only by choose_mode's estimate.
EAGER_STEP_S = (6.5e-4, 1.6e-5)
COMPILED_STEP_S = (1.5e-4, 1.4e-5)
AUTO_MAX_BATCH = 64
COLD_COMPILE_S = 22.0
# The scan (rnnctl.sim.scan), measured the same way (benchmarks/bench_rollout.py, closed_loop_scan,
# B = 1 to 1024, one thread): seconds per step a + b B, with b past SCAN_L2_BATCH rollouts that of
# a batch in chunks of SCAN_CHUNK (outputs/reference/scan_chunks.md: 15 us per rollout-step, where
# the batch in one piece took 22 us once its sensitivity buffers left L2); and its cold compile
# (the first block). One thread: where threads take the chunks the scan is faster than this.
SCAN_STEP_S = (6.0e-5, 1.4e-5)
SCAN_L2_BATCH, SCAN_STEP_S_PAST_L2 = 256, 1.5e-5
SCAN_COLD_COMPILE_S = 40.0

# How inductor builds the scan (rnnctl.sim.scan adds its cache mark). cpp_wrapper: the wrapper
# around the kernels (the scan's loop over a block's steps, the buffers, the kernel calls) in C++.
# By default inductor compiles that wrapper and the kernels as one file at -O3, and GCC at -O3
# on the wrapper (long straight-line code of tensor handles) took most of the Panda scan's cold
# compile. Built as two files, the wrapper at -O2 and the kernels at -O3, the scan compiles in
# well under half the time for the Panda, a little less for the biped, and runs within a few
# per cent as fast (at -O1, inductor's default for a separate wrapper, the Panda's ran slower;
# at -O3 the compile took as long as the one file): benchmarks/compile_times.py,
# outputs/reference/compile_times.md, README (Speed). Not for the compiled step, one call per
# step: two files cut its cold compile by a tenth and lowered the Panda's rate by several per
# cent (README, Speed).
BUILD_OPTIONS = {"cpp_wrapper": True, "cpp_wrapper_build_separate": True,
                 "aot_inductor.compile_wrapper_opt_level": "O2"}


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


def loop_problem(loop: ClosedLoop) -> str | None:
    """Why this loop cannot run compiled, as the step or as the scan (the MuJoCo plant, no C++
    compiler, check_autograd), or None."""
    if loop.plant is not None:
        return "the MuJoCo plant steps outside torch"
    problem = compiler_problem() if loop.model.device.type == "cpu" else None  # imports inductor: seconds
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


def choose_mode(setting: str | bool, batch: int, steps: int, device: str = "cpu") -> tuple[str, str]:
    """How to run ``batch`` rollouts x ``steps`` steps: "eager", "step" (the compiled step) or
    "scan" (rnnctl.sim.scan), and why (one phrase).

    "true", "false" and "scan" are obeyed (they still fall back to eager where compiling
    cannot work, see :func:`simulate`'s ``compile``); "auto" takes, on the CPU, the faster of the
    two compiled paths by the measured costs above, and only where the time it saves over
    eager is more than twice its cold compile.
    """
    s = normalize_setting(setting)
    if s != "auto":
        return {"true": "step", "false": "eager", "scan": "scan"}[s], f"sim.compile={s}"
    if str(device).split(":")[0] != "cpu":
        return "eager", "auto: compiled loop measured on the CPU only"
    eager = steps * (EAGER_STEP_S[0] + EAGER_STEP_S[1] * batch)
    per_rollout = SCAN_STEP_S[1] * min(batch, SCAN_L2_BATCH) + SCAN_STEP_S_PAST_L2 * max(0, batch - SCAN_L2_BATCH)
    options = {"scan": (steps * (SCAN_STEP_S[0] + per_rollout), SCAN_COLD_COMPILE_S)}
    if batch <= AUTO_MAX_BATCH:  # above, the compiled step is no faster than eager
        options["step"] = (steps * (COMPILED_STEP_S[0] + COMPILED_STEP_S[1] * batch), COLD_COMPILE_S)
    paying = {m: run + cold for m, (run, cold) in options.items() if eager - run > 2 * cold}
    if paying:
        mode = min(paying, key=paying.get)
        return mode, f"auto: the compiled {mode} saves about {eager - options[mode][0]:.0f} s of {eager:.0f} s"
    return "eager", f"auto: a compile (~{COLD_COMPILE_S:.0f} s cold or more) would not pay for {batch} x {steps} steps"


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
            prefetch_vec_isa()  # (its imports are part of compiling: in compile_s)
        self.loop = loop
        self.compile_s = 0.0
        self._k = torch.arange(loop.steps + 1, device=loop.model.device)
        # Without sensor faults theta_m is theta and e_true is e: pass each tensor once
        # (dynamo guards on aliasing between inputs).
        self._aliases = {} if loop.sensed else _UNSENSED_ALIASES
        self._names = [f.name for f in fields(LoopState) if f.name != "k" and f.name not in self._aliases]

        sig_names = [f.name for f in fields(StepSignals)]

        # The reference rows come in as a (3, n) slice rather than gathered from the whole
        # table, so the graph does not depend on the run's length: inductor's on-disk cache
        # then serves any later run of the same batch size and configuration.
        traced = _traceable(loop)  # the same loop (the same compensator), its shared gains as rows

        def body(tensors, k_t, rows):
            loop_ = traced
            s = self._unpack(tensors)
            new, sig = loop_.advance(s, k_t, loop_.phase_at(loop_.time_of(k_t)), rows)
            return tuple(getattr(new, n) for n in self._names), tuple(getattr(sig, n) for n in sig_names)

        # cpp_wrapper: one C++ call per step instead of a Python wrapper around the kernels.
        self._fn = torch.compile(_fresh_function(body), fullgraph=True, dynamic=False,
                                 options={"cpp_wrapper": True})
        self.warm, self._skip = False, True
        self._setup_s = time.perf_counter() - t_setup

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
                out = self._fn(*args)
            self.compile_s, self.warm = self._setup_s + time.perf_counter() - t0, True
        elif self._skip:
            try:
                with _skip_guards():
                    out = self._fn(*args)
            except RuntimeError as exc:  # a recompile was due after all: raised before running
                if "skip_guard_eval_unsafe" not in str(exc):
                    raise
                self._skip = False
                out = self._fn(*args)
        else:
            out = self._fn(*args)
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

    def __init__(self, loop: ClosedLoop, setting: str | bool, steps: int, verbose: bool = False):
        t0 = time.perf_counter()
        self.loop, self._compiled, self._setup_s = loop, None, 0.0
        device = loop.model.device.type
        mode, why = choose_mode(setting, loop.batch, steps, device)
        if mode != "step":  # eager, or the driver scans blocks (rnnctl.sim.scan) and steps the rest eagerly
            return
        problem = loop_problem(loop)
        if problem is not None:  # (auto stays eager with MuJoCo without a word: nothing to compile around it)
            if loop.plant is None or normalize_setting(setting) == "true":
                warn(f"sim.compile: {problem}; running eagerly")
            return
        if verbose:
            print(f"rnnctl: compiling the closed-loop step with torch.compile ({why}; about 20 s with a cold "
                  "inductor cache, a few s with a warm one)", file=sys.stderr, flush=True)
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
            first_line = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else ""
            warn(f"torch.compile failed ({type(exc).__name__}: {first_line}); running eagerly "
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
