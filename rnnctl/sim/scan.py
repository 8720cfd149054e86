"""The closed loop as one compiled program per block of K steps: a torch scan over steps.

Experimental (issue 18; ``simulate(compile="scan")``, ``sim.compile=scan``):
:class:`ScanBlock` runs K steps of ``ClosedLoop.advance`` inside one
``torch._higher_order_ops.scan`` compiled by inductor, so the per-call cost of the compiled
step (dynamo's frame, the wrapper, the driver; most of a step at small B) is paid once per
block. The carry is the loop state, the compensator's changing tensors and the metrics' sums
(rnnctl.sim.metrics.accumulate: per-segment and first-20 squared errors, which the run's
TrackingMetrics takes over after each block); the stacked outputs are the step signals the
driver records (one slice assignment per signal) and each sample's max_j |e_j| for the
recovery times. The eager step stays the reference: tests/test_scan.py checks
the scan against it; ``sim.compile=auto`` chooses it where the measured costs say it pays
(rnnctl.sim.compiled.choose_mode). With ``unroll`` (``sim.scan_unroll``) of two or more, the
body runs that many steps, so that what a step shifts (P(k-1) <- P(k), ...) is not copied out
of its carried input (:data:`SCAN_UNROLL`).

A batch of more than ``chunk`` rollouts (``sim.scan_chunk``, default :func:`default_chunk`) runs in
chunks: each chunk a :meth:`ClosedLoop.select` of its rollouts, all through the same compiled
program (the loop is its argument, so one compile serves every chunk), so that a chunk's
sensitivity buffers stay in cache; threads (``sim.threads``) take the chunks in turn, since
inductor's kernels release the GIL and the chunks share nothing but the end of the block.
SCAN_CHUNK is 16 rollouts in float64 and, in float32, the same bytes, 32 rollouts: the replay
at B = 1024 on two threads ran 1.21 and 1.32 times as fast as in chunks of 32 and 64 on a VM
with 512 KiB of L2 a core, and within the noise of them with 1 MiB (docs/speed.md, eighth
session; the earlier compiled scan's best of 8 to 128 was 32: outputs/reference/scan_chunks.md). A
configuration compiled once is loaded from inductor's on-disk cache the next time
(:data:`CACHE_SCAN`); the first time, it is built as two C++ files (:data:`SCAN_OPTIONS`,
rnnctl.sim.compiled.BUILD_OPTIONS), compiled at once
(rnnctl.sim.compiled.parallel_cpp_build). Cold and warm compile times:
benchmarks/compile_times.py, outputs/reference/compile_times.md. Within a process, the blocks of
one configuration share one program (:data:`SHARED_PROGRAMS`), so a later run does not trace
the scan again; across processes, the program compiled ahead of time is kept on disk under the
configuration's key and a later process loads it without dynamo's trace (:data:`KEEP_PROGRAMS`,
rnnctl.sim.kept: the warm compile's largest part was that trace).

Not yet done (issue 18): a batch-minor layout inside the compiled body (the batch still leads,
so the 6-wide joint loops vectorize poorly). Making only the compensator's carried state
batch-last gained nothing (docs/speed.md): inductor reads the loop's batch-first values into
the batch-last loops as strided loads, so the whole step would have to change layout. At small
B most of a scanned step is not arithmetic but the buffers the compiled body allocates in every
step (about 50 at B = 1, half of them one number per rollout: the reductions; inductor's
``memory_planning``, which would pool them, gives wrong results inside a scan in torch 2.13, and
with ``cpp_wrapper`` the scan does not compile with it); so the compiled calls take them from
a pool of their own (rnnctl.sim.pool, :data:`SCAN_POOL`).
Packing the carry into one tensor per dtype takes only the carry's share away and adds a copy:
it was slower, and is not done. What does remove it is ``replay`` (``sim.scan_replay``,
rnnctl.sim.replay): one iteration of the body compiled with inductor's Python wrapper, its
kernel calls recorded once, and the blocks run as those calls from a C++ loop with fixed
buffers, bit for bit the compiled iteration's (checked on the first block); a call then runs
as many steps as fit before the next checkpoint (:meth:`ScanBlock.steps_from`).

A scan body may not change objects made outside it, and the compensator is a stateful
``nn.Module``; so the body runs the compensator's own methods on a stand-in
(:class:`_CompensatorView`), a plain object holding its constants and, as attributes, the
carried tensors, which the body reads back at its end. What no step changes it reads as fixed
arguments (:func:`fixed_names`): W unless ``train_w``, once as itself and once laid out column
by column for the forward's product (:data:`COLUMN_COPIES`).
"""
from __future__ import annotations

import copy
import functools
import time
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import fields

import torch
from torch import Tensor

from .. import ops
from ..control.compensator import RNNCompensator
from . import handwritten, nest, rigid, strides
from .compiled import (_UNSENSED_ALIASES, BUILD_OPTIONS, _fresh_function, _traceable, first_line, inductor_options,
                       pack_state, parallel_cpp_build, prefetch_vec_isa, unpack_state)
from .kept import HeldPrograms
from .loop import ClosedLoop, LoopState, StepSignals
from .metrics import TrackingMetrics, accumulate
from .pool import pooled_buffers, prefetch as prefetch_pool
from .replay import prefetch as prefetch_replay

SCAN_BLOCK = 100  # steps per scan call in simulate(compile="scan"): any run length reuses one graph
# Steps per iteration of the scan's loop by default (sim.scan_unroll: null). With two, the values
# a step shifts (P(k-1) <- P(k), theta(k-1) <- theta(k), ...) leave the body as tensors it
# computed, where with one each is a copy of its carried input (a scan's carry may not alias its
# inputs): for the biped's paper network, 1800 numbers per rollout and step. Two ran the biped
# faster from 32 rollouts but compiled longer, taking its first compile to or past the issue's
# 30 s, and nearly doubled the Panda's (docs/speed.md, "Two steps per iteration"); so one by
# default, two on request.
SCAN_UNROLL = 1
# The compiled calls take their small buffers from rnnctl.sim.pool (much of a step at small
# batches was allocating them; it pays with two steps an iteration: docs/speed.md); False:
# torch's allocator.
SCAN_POOL = True
# Keep each configuration's replay tape on disk, and replay a later run of it from there
# without tracing or compiling (rnnctl.sim.replay.store and load; each chunk's first iteration
# checked against the eager body's). False: every run compiles its iteration (inductor's cache
# helps).
REPLAY_TAPES = True
# Keep each configuration's compiled scan (torch.compile's, where the replay does not run) on
# disk, and load a later run of it from there without dynamo's trace (rnnctl.sim.kept; its first
# block checked against the eager body's). False: every run traces the scan (inductor's cache
# spares the rest of the compile).
KEEP_PROGRAMS = True
# The replay's longest call (ScanBlock.steps_from), in bytes of the signals it stacks (the
# whole batch's): its length is free (no compile depends on it), and longer calls spread the
# per-call cost (the Python, and gathering the batch's state into chunks and joining it back,
# three sensitivity buffers a rollout) over more steps. A cap on the stacked bytes, not on
# rollout-steps: a run recording only the metrics' emax (one number a rollout-step) takes its
# 1000 steps in one call at B = 1024, where a cap of 32,768 rollout-steps held it to calls of
# a block (docs/speed.md, twelfth session: 1.2 times the rate, float32).
REPLAY_CALL_BYTES = 16 * 2 ** 20
SCAN_CHUNK = 16  # float64 rollouts per call of the compiled program: the best measured (module docstring)
# A batch of fewer chunks than free cores is cut further, down to chunks of this many rollouts,
# so that every core takes one (docs/speed.md: on two threads, 16 to 32 rollouts ran 1.1 to 1.7
# times as fast as one chunk on one thread; the gain grows with the chunk).
SCAN_SPLIT_MIN = 8
# Inductor's on-disk graph cache passes over any graph holding a scan ("Can't cache
# HigherOrderOperator: scan", torch 2.13) unless the scan is marked cacheable, so every run
# compiled again from scratch. The mark is safe here: a graph's cache key holds the code of its
# subgraphs (the scan's body), so a changed body misses as any changed graph does, and the mark
# is keyed by torch's version. tests/test_scan.py checks that a second compile hits the cache.
CACHE_SCAN = {"torch.ops.higher_order.scan": torch.__version__}
# GCC may fuse a multiply and the add that follows it into one instruction (-ffp-contract=fast;
# inductor's default is off). Inductor writes its products as separate multiplies and adds of
# vectors, so the Q nest (Q = A1 P(k-1) + A2 P(k-2), most of the kernel) issued twice the
# floating-point instructions it needs. Fused, the replay and the compiled scan ran faster in
# float64 (the replay no slower in float32); the compiled step (one call per step) gained
# nothing, so it is built as before (docs/speed.md, ninth session, has the pairs). The rounding
# differs from unfused products by an ulp a multiply-add: a replay is still checked bit for bit
# against its own program, and both against the eager loop to 1e-12 rad in theta
# (tests/test_replay.py, tests/test_scan.py).
FUSED_MULTIPLY_ADDS = {"cpp.enable_floating_point_contract_flag": "fast"}
# Inductor's options for the scan: its build (compiled.BUILD_OPTIONS: the loop over a block's
# steps in C++, built as two files), the fused multiply-adds and the cache mark.
SCAN_OPTIONS = {**BUILD_OPTIONS, **FUSED_MULTIPLY_ADDS, "unsafe_marked_cacheable_functions": CACHE_SCAN}
# Inductor's options for the replay's one-iteration program (sim.scan_replay; inductor's
# Python wrapper, whose kernel calls the replay records), beside its library check.
REPLAY_OPTIONS = dict(FUSED_MULTIPLY_ADDS)
# The compensator's tensors that a step changes (RNNCompensator.forward and adapt; W only
# with train_w: carried_names).
CARRIED = ("u_last", "y_last", "y_last2", "dy_dV", "dy_dV_prev", "h_last", "x_last", "S_hist", "q_terms", "V", "W",
           "guard_count")
# torch.compile's programs of the scan, shared by the ScanBlocks of one configuration in this
# process, so that a later run of a sweep or a benchmark in the same process does not trace the
# scan with dynamo again (about 2 s a run at B = 1, against 0.01 s; docs/speed.md). The key is
# what the body closes over (ScanBlock._share_key: the block, steps an iteration, signals,
# carried and state tensors) and the thread count; what it reads from its arguments (the loop,
# the network's constants and tensors) dynamo guards as it does for the chunks of one block,
# and a program that had to compile again for a new block is shared no more. At most
# SHARED_MAX programs, the least recently taken dropped first; SHARED_PROGRAMS.clear() drops all.
# (Its lock: blocks may be set up on several threads of a process.)
SHARED_MAX = 8
SHARED_PROGRAMS = HeldPrograms(SHARED_MAX)
# Its settings the methods read (plain Python values).
SETTINGS = ("n_u", "n_y", "n_hidden", "batch", "n_x", "lam", "law", "init_kind", "lr", "truncate", "train_w", "lr_w",
            "guard_tol", "check_autograd", "rate_scale", "guard", "bracket_max")


class _CompensatorView:
    """RNNCompensator's methods on plain attributes (see the module docstring)."""

    def __call__(self, u: Tensor) -> Tensor:
        return self.forward(u)


for _name, _fn in vars(RNNCompensator).items():
    if callable(_fn) and not _name.startswith("__") and _name not in ("select", "reset", "extra_repr"):
        # undecorated (adapt's no_grad wrapper is not traceable here; nothing in the scan needs grad)
        setattr(_CompensatorView, _name, getattr(_fn, "__wrapped__", _fn))


def _hidden_input(self, x: Tensor) -> Tensor:
    """W x (B, H) as RNNCompensator._hidden_input, traced from W_columns where the scan reads
    a fixed W (COLUMN_COPIES): the traced product sums W's columns times x's entries, and
    from W itself a column's 50 numbers lie 24 apart, which inductor gathered into vectors
    eight rollouts at a time. Eager (the scan's fallback), W itself: the eager loop's product."""
    W = getattr(self, "W_columns", None)
    return ops.matvec(W if W is not None and ops.tracing() else self.W, x)


_CompensatorView._hidden_input = _hidden_input

# The replay's iteration computes the sensitivity recursion's costliest nests (the recurrent
# columns A, Q, P(k), S and the rate's terms; Eq. 20) by rnnctl's hand-written kernel
# (rnnctl.sim.nest), not inductor's loops (the A/B pairs: docs/speed.md, tenth session). The
# eager loop keeps inductor's form; the compiled scan and its packages take the kernels where
# HAND_SCAN says so. A switch for A/B measurements (the replay's kept tapes and the kept
# programs are keyed by it, as by every plain module value: rnnctl.sim.package.module_values).
HAND_NEST = True
# And the rigid-body model's M and bias (the Panda's, any MJCF robot's: RigidBodyModel) by
# rnnctl.sim.rigid's kernel, not its broadcasts and sums, which were half of the Panda's step's
# graph and so of its cold compile (docs/speed.md, eleventh session). As HAND_NEST; a switch
# for A/B measurements.
HAND_RIGID = True
# And the plant's solve M^-1 rhs (Eq. 11; any robot) by rnnctl.sim.solve's kernel, not the
# unrolled Cholesky factorization and solves (two fifths of the biped's traced step). As
# HAND_NEST; a switch for A/B measurements.
HAND_SOLVE = True
# The compiled scan (not replayed: sim.scan_replay=false, or a step with a library product)
# takes the same kernels as the replay's iteration (each as its switch above says), called by
# inductor's C++ loop through the dispatcher: inductor then compiles half the Panda's graph,
# whose cold compile was over the 30 s target (docs/speed.md, fourteenth session). A switch
# for A/B measurements.
HAND_SCAN = True


def _sensitivity_fused(self, h: Tensor) -> Tensor:
    """RNNCompensator._sensitivity_fused, or the same through rnnctl.sim.nest's op where the
    view is the replay's (``hand_nest``) and the op takes the dtype."""
    if self.hand_nest and not self.truncate and nest.supported(h.dtype, h.device):
        return nest.sensitivity(self, h)
    return RNNCompensator._sensitivity_fused(self, h)


_CompensatorView._sensitivity_fused = _sensitivity_fused


class _Constants:
    """What the compensator's methods read and a step does not change: its settings (plain
    Python values) and beta (the rollouts' own). A plain object, not the module, so that the
    compiled scan's guards hang on nothing the step replaces (the module's buffers)."""

    def __init__(self, comp: RNNCompensator, index: Tensor | None = None):
        for name in SETTINGS:
            setattr(self, name, getattr(comp, name))
        self.beta = comp.beta if index is None else comp.beta[index]
        if index is not None:
            self.batch = int(index.numel())


# Copies of fixed tensors that the scan reads laid out otherwise, by the tensor they copy: W
# column by column (per rollout, its (X, H) transpose contiguous), for the forward's product
# (_hidden_input); the recurrent columns A_r still read W itself, along its rows.
COLUMN_COPIES = {"W_columns": "W"}


def columns(t: Tensor) -> Tensor:
    """t (B, m, k) with the same values, laid out so that each column of each rollout is
    contiguous (strides (m k, 1, m))."""
    return t.transpose(1, 2).contiguous().transpose(1, 2)


def fixed_names(comp: RNNCompensator) -> tuple[str, ...]:
    """The compensator's tensors the scan reads and no step changes: CARRIED's that
    carried_names leaves out, and their COLUMN_COPIES."""
    fixed = tuple(n for n in CARRIED if n not in carried_names(comp))
    return fixed + tuple(c for c, of in COLUMN_COPIES.items() if of in fixed)


def fixed_tensors(comp: RNNCompensator, names: tuple[str, ...]) -> tuple[Tensor, ...]:
    """The network's own tensors of ``names`` (fixed_names(comp)), a COLUMN_COPIES name as the
    tensor it copies: ScanBlock._chunk_args lays out each chunk's copy (:func:`laid_out`)."""
    return tuple(getattr(comp, COLUMN_COPIES.get(n, n)) for n in names)


def laid_out(names: tuple[str, ...], tensors: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
    """``tensors`` (fixed_tensors' for ``names``, or a chunk's rows of them) with each
    COLUMN_COPIES name's laid out by columns: what a program call reads."""
    return tuple(columns(t) if n in COLUMN_COPIES else t for n, t in zip(names, tensors))


def carried_names(comp: RNNCompensator) -> tuple[str, ...]:
    """The compensator's tensors the scan carries: CARRIED, without W unless train_w changes it
    (a W that no step changes is read, not copied into a new carry every step: 1200 numbers
    per rollout and step for the paper's network)."""
    return tuple(n for n in CARRIED if n != "W" or comp.train_w)


def _view(consts: _Constants, names: tuple[str, ...], tensors: tuple[Tensor, ...]) -> _CompensatorView:
    v = _CompensatorView()
    for name in SETTINGS:
        setattr(v, name, getattr(consts, name))
    v.beta = consts.beta
    for name, t in zip(names, tensors):
        setattr(v, name, t.clone() if name == "guard_count" else t)  # adapt adds into it in place
    v._pending = False
    v.pending = torch.zeros((), dtype=torch.bool, device=tensors[0].device)
    v._P_spare = None  # the fused recursion (the traced one) does not use it
    v.hand_nest, v.nest_kernel = False, None
    return v


def _signal(sig: StepSignals, view, name: str, like: Tensor) -> Tensor:
    """A stacked output of the scan body (outputs may not alias one another: clones)."""
    if name == "guard_count":  # the compensator's count after this step, as the eager recorder reads it
        return view.guard_count.clone() if view is not None else torch.zeros(like.shape[0], dtype=torch.int64,
                                                                               device=like.device)
    if name == "emax":  # max_j |e_j(k + 1)| (B,), the metrics' per-sample buffer (TrackingMetrics.emax)
        return sig.e_next.abs().amax(-1)
    return getattr(sig, name).clone()


def _distinct(t: Tensor, taken: list) -> Tensor:
    """t, or a copy of it where it is one of ``taken`` (then added to them)."""
    if any(t is x for x in taken):
        t = t.clone()
    taken.append(t)
    return t


def _unshared(tensors: list, n_state: int) -> tuple[list, list]:
    """The block's carried outputs, with a copy of any that shares memory with one before it.
    The body's carries are distinct tensors (:func:`_distinct`), but inductor may still merge
    two equal ones (seen with copies of one value, torch 2.13), and the next call must not get
    aliased inputs (dynamo compiles again for them, and a scan refuses them)."""
    seen = set()
    for i, t in enumerate(tensors):
        ptr = t.untyped_storage().data_ptr()
        if ptr in seen:
            tensors[i] = t.clone()
        seen.add(ptr)
    return tensors[:n_state], tensors[n_state:]


def _torch_compiled(run, options: dict):
    """torch.compile's program of a block's function ``run`` (ScanBlock._run) under inductor's
    ``options``: whole, with static shapes."""
    return torch.compile(run, fullgraph=True, dynamic=False, options=options)


def _shared_program(key: tuple, make):
    """(program, shared): the program SHARED_PROGRAMS holds for ``key`` (shared: True), else
    ``make()``'s, kept there; past SHARED_MAX, the least recently taken is dropped."""
    with SHARED_PROGRAMS.lock:
        program = SHARED_PROGRAMS.take(key)
        if program is not None:
            return program, True
        program = make()
        SHARED_PROGRAMS.keep(key, program)
        return program, False


def _flat(out) -> list:
    (state_t, comp_t), ys = out
    return [*state_t, *comp_t, *ys]


def _same(a: Tensor, b: Tensor) -> bool:
    """a and b bit for bit, NaN where the other has NaN."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.is_floating_point():
        nan = a.isnan()
        return torch.equal(nan, b.isnan()) and torch.equal(a.masked_fill(nan, 0), b.masked_fill(nan, 0))
    return torch.equal(a, b)


def default_chunk(dtype: torch.dtype) -> int:
    """The scan's rollouts per chunk by default (``sim.scan_chunk: null``) for a run in ``dtype``:
    SCAN_CHUNK in float64, and as many rollouts as fill the same bytes in a narrower dtype (32
    in float32), since what a chunk must keep in L2 is its sensitivity buffers (docs/speed.md:
    float32 in chunks of 32 against 64, on two L2 sizes)."""
    return max(1, SCAN_CHUNK * 8 // dtype.itemsize)


def scan_chunks(batch: int, chunk: int, cores: int = 1) -> int:
    """How many chunks ScanBlock cuts a batch into: as few as chunks of at most ``chunk``
    allow (chunk 0: the whole batch at once, whatever the cores), and, where that leaves
    ``cores`` threads without a chunk, more, down to chunks of SCAN_SPLIT_MIN rollouts (so that
    32 rollouts on two free cores run as two chunks of 16, one a thread); on several cores, a
    multiple of them where the chunks stay that large (65 rollouts on two: four chunks of 17,
    not three of 22, of which the last would run alone)."""
    if not chunk:
        return 1
    n = max(1 if chunk >= batch else -(-batch // chunk), min(cores, batch // SCAN_SPLIT_MIN))
    even = -(-n // cores) * cores  # a multiple of the cores: no core idles in the last round
    return even if cores > 1 and batch // even >= SCAN_SPLIT_MIN else n


def scan_chunk_size(batch: int, chunk: int, cores: int = 1) -> int:
    """The rollouts in each of those chunks, as even as the count allows (33 rollouts in chunks
    of at most 32: two of 17, the second padded by one rollout, rather than 32 and 1 padded to
    32, which would compute 64)."""
    return -(-batch // scan_chunks(batch, chunk, cores))


def check_unroll(unroll, block: int = SCAN_BLOCK) -> int:
    """A scan's steps per iteration (None: SCAN_UNROLL); ValueError unless a positive integer
    that divides the block."""
    unroll = SCAN_UNROLL if unroll is None else unroll
    if not isinstance(unroll, int) or isinstance(unroll, bool) or unroll < 1 or block % unroll:
        raise ValueError(f"scan_unroll must be a positive integer that divides the scan's block of {block} steps "
                         f"(1, 2, 4, 5, ...) or None (the default, {SCAN_UNROLL}), got {unroll!r}")
    return unroll


def _tape_first(loop: ClosedLoop, package: bool, replay) -> bool:
    """Whether a scan of ``loop`` first looks for a replay tape kept on disk (and so needs no
    compiler, nor inductor, until that fails): the replay asked for (True or "auto"), tapes
    on, no package, the CPU."""
    return bool(replay) and REPLAY_TAPES and not package and loop.model.device.type == "cpu"


def check_replay(replay) -> bool | str:
    """sim.scan_replay's value: True, False or "auto" (the replay where the step has no matrix
    products; rnnctl.sim.replay); ValueError otherwise."""
    if isinstance(replay, bool) or replay == "auto":
        return replay
    raise ValueError(f"scan_replay must be true, false or 'auto', got {replay!r}")


def make_scan(loop: ClosedLoop, signals: tuple[str, ...], setting: str = "scan", chunk: int = 0,
              workers: int = 1, unroll: int | None = None, package: bool = False,
              replay: bool | str = False, metrics: TrackingMetrics | None = None) -> "ScanBlock | None":
    """The ScanBlock simulate uses (``setting``: "scan", or "auto" where it chose the scan), or
    None (after one line on stderr) where it cannot work: no C++ compiler, the MuJoCo plant
    (silently under auto, as the compiled step), check_autograd."""
    from .compiled import loop_problem, warn

    t0 = time.perf_counter()
    # (where a kept replay tape may spare the compile, the compiler is checked when one starts)
    problem = loop_problem(loop, compiler=not _tape_first(loop, package, replay))
    check_s = time.perf_counter() - t0
    if problem is not None:  # (auto stays eager with MuJoCo without a word, as the compiled step)
        if loop.plant is None or setting == "scan":
            warn(f"sim.compile={setting}: {problem}; running eagerly")
        return None
    scan = ScanBlock(loop, SCAN_BLOCK, signals=signals, chunk=chunk, workers=workers, unroll=unroll, package=package,
                     replay=replay, metrics=metrics)
    scan._setup_s += check_s  # the compiler check is part of compiling, as in Stepper
    return scan


class ScanBlock:
    """``state, signals = ScanBlock(loop, K)(state, k0)``: steps k0 .. k0 + K - 1 in one call.

    signals: name -> (K, B, ...) stacked StepSignals fields (those that are tensors, or the
    ``signals`` asked for at construction: fewer outputs, less memory traffic). The
    loop's compensator is updated in place after the block (so that an eager step, a
    checkpoint or another block can follow). The first call compiles (``compile_s``: that call,
    its K steps included, and setting up dynamo).

    chunk: the most rollouts per call of the compiled program (0: the whole batch at once). A
    batch of more is cut into as few chunks as that allows, and a batch of fewer chunks than
    ``workers`` into more, down to SCAN_SPLIT_MIN rollouts each, of equal size
    (:func:`scan_chunks`, :func:`scan_chunk_size`; ``self.chunk``), each its own
    :meth:`ClosedLoop.select` and carry slice, all through the same compiled program (the loop
    is an argument of it, not a constant: one compile); the last chunk is padded with copies
    of its last rollout, whose results are dropped. workers: threads taking the chunks in turn
    (inductor's kernels release the GIL), each kernel on one intra-op thread. unroll: steps per
    iteration of the scan's loop, a divisor of ``block`` (None: SCAN_UNROLL). replay: True or
    "auto": run the blocks after the first as the recorded kernels of one compiled iteration
    (rnnctl.sim.replay; ``replay`` is then chunk 0's Tape), and the compiled scan where the
    iteration cannot be replayed (``replay_refused`` says why), after one line on stderr; under
    "auto" without that line where the check before compiling refuses it (matrix products in the
    step, as the rigid-body model's: rnnctl.sim.replay.library_products). package: take the
    compiled program from an AOTInductor package kept on disk (rnnctl.sim.package), built there
    the first time; ``package`` is then its ScanPackage (``loaded``: it came from the disk;
    ``built``: this call made it), and None where torch.compile's program runs. Where neither
    the replay nor a package runs, torch.compile's program is kept on disk (KEEP_PROGRAMS,
    rnnctl.sim.kept; ``kept`` says how it came: :meth:`_open_kept`).

    metrics: the run's TrackingMetrics, whose sums the blocks then accumulate in their carry
    (rnnctl.sim.metrics.accumulate) and take over after each block, with the per-sample
    max_j |e_j| (the stacked signal "emax", which the block then returns too); a block must
    start at the step the metrics have reached (TrackingMetrics.carry). None: the caller adds
    the samples (the signal "e_next", TrackingMetrics.update_block).
    """

    def __init__(self, loop: ClosedLoop, block: int, signals: tuple[str, ...] | None = None, chunk: int = 0,
                 workers: int = 1, unroll: int | None = None, package: bool = False,
                 replay: bool | str = False, metrics: TrackingMetrics | None = None):
        t_setup = time.perf_counter()
        if not isinstance(block, int) or block < 1:
            raise ValueError(f"block must be a positive integer, got {block!r}")
        unroll = check_unroll(unroll, block)
        for name, v in (("chunk", chunk), ("workers", workers)):
            if not isinstance(v, int) or isinstance(v, bool) or v < (0 if name == "chunk" else 1):
                raise ValueError(f"{name} must be an integer >= {0 if name == 'chunk' else 1}, got {v!r}")
        if loop.plant is not None:
            raise ValueError("the MuJoCo plant steps outside torch: nothing to scan")
        if metrics is not None and (metrics.emax.shape[1] != loop.batch or metrics.sum_first.shape[1] != loop.n):
            raise ValueError(f"metrics are for {metrics.emax.shape[1]} rollouts of {metrics.sum_first.shape[1]} joints, "
                             f"the loop has {loop.batch} of {loop.n}: build them for this loop")
        # _lazy: a replay kept on disk may spare the compile, so what only a compile needs
        # (inductor's import, its ISA probe, a C++ compiler) waits for one (_before_compiling)
        self._lazy = _tape_first(loop, package, replay)
        if loop.model.device.type == "cpu":
            if not self._lazy:
                strides.install()  # an exact shortcut for inductor's stride analysis
                prefetch_vec_isa()  # inductor's ISA probe, meanwhile the first call traces
            if SCAN_POOL:
                prefetch_pool()  # the pool's library too (built once: a few seconds)
            if replay:
                prefetch_replay()
        self.loop, self.block, self.compile_s, self.warm = loop, block, 0.0, False
        self._want_package, self.package, self._program = bool(package), None, None
        # replay: the block as the recorded kernels of one compiled iteration (rnnctl.sim.replay);
        # ``replay`` is then its Tape, ``_replays`` each chunk's Replay
        self._want_replay, self.replay, self._replays = check_replay(replay), None, []
        self.replay_refused: str | None = None
        # the replay's tape from disk (rnnctl.sim.replay.load: no trace, no compile), or kept there
        self.replay_loaded = self.replay_stored = False
        # the compiled scan kept on disk (rnnctl.sim.kept; _open_kept): how it came, or None
        self.kept: str | None = None
        # called once, as the first compile of this block starts (not where a kept tape, program
        # or package spares it), with whether it builds a package: simulate's word to a terminal
        # that the first block takes a while
        self.on_compile: Callable[[bool], None] | None = None
        # bytes of the signals one step stacks, the whole batch's (steps_from; known after a call)
        self.step_bytes: int | None = None
        comp = loop.compensator
        self._aliases = {} if loop.sensed else _UNSENSED_ALIASES
        self._names = [f.name for f in fields(LoopState) if f.name != "k" and f.name not in self._aliases]
        # theta_d(k-1..k+1) of every step, so that a block slices its rows: (steps, 3, n)
        self._rows = loop.ref.unfold(0, 3, 1).transpose(1, 2).contiguous()[: loop.steps]
        self._ks = torch.arange(loop.steps, device=loop.model.device)
        sig_names = [f.name for f in fields(StepSignals)]
        have = [n for n in sig_names if n not in ("d", "alpha")] + (["d"] if loop.need_d else []) + \
               (["alpha"] if comp is not None else []) + ["guard_count"]
        unknown = set(signals or ()) - set(sig_names) - {"guard_count", "emax"}
        if unknown:
            raise ValueError(f"unknown signals {sorted(unknown)}; choose from {have + ['emax']}")
        # What this loop does not produce (d unless asked for, alpha without a compensator) is
        # None, as in the eager StepSignals.
        self._sig = [n for n in (have if signals is None else signals) if n in have or n == "emax"]
        if metrics is not None:
            if "emax" not in self._sig:
                self._sig.append("emax")
        self._metrics = metrics
        first_n = metrics.first_n if metrics is not None else None
        self._n_sums = 3 if metrics is not None else 0  # TrackingMetrics.carry's sums, after the loop state
        self._parts = self._split(loop, chunk, workers, metrics.onsets if metrics is not None else None)
        self.chunk, self.workers = self._parts[0][2], max(1, min(workers, len(self._parts)))

        names, sig, aliases = self._names, self._sig, dict(self._aliases)
        n_loop = len(names)

        def unpack(tensors) -> LoopState:  # (a closure, not a method: a shared program must not hold this block)
            return unpack_state(tensors[:n_loop], names, aliases)

        self._unpack = unpack
        from torch._higher_order_ops.scan import scan

        carried = self._carried = carried_names(comp) if comp is not None else ()
        fixed = self._fixed = fixed_names(comp) if comp is not None else ()  # read

        U = self.unroll = unroll

        def body_of(loop, consts, fixed_t, passthrough=False):
            """The scan's body. passthrough: a carry that is one of the body's inputs unchanged
            (P(k-2) <- P(k-1), theta(k-1) <- theta(k), ...) is returned as that input, not as a
            copy: the replay's iteration (rnnctl.sim.replay rotates its buffers instead of
            copying them); a scan's carry may not alias its inputs."""

            def body(carry, xs):
                state_t, comp_t = carry
                k_t, rows = xs  # (U,), (U, 3, n)
                s = unpack(state_t)
                sums = state_t[n_loop:]  # the metrics' (with metrics)
                view = _view(consts, carried + fixed, comp_t + fixed_t) if consts is not None else None
                if view is not None:  # (the replay's iteration's and the compiled scan's: rigid.hand_written_loops)
                    view.hand_nest = getattr(loop, "hand_nest", False)
                    view.nest_kernel = getattr(loop, "nest_kernel", None)
                outs = []
                for j in range(U):
                    s, out = loop.advance(s, k_t[j], loop.phase_at(loop.time_of(k_t[j])), rows[j], comp=view)
                    if first_n is not None:  # sample k of the metrics: the true error at k + 1
                        sums = accumulate(sums, k_t[j], loop.time_of(k_t[j] + 1), out.e_next, loop.metric_onsets,
                                          first_n)
                    outs.append(tuple(_signal(out, view, n, s.theta) for n in sig))
                # A carry may not alias the body's inputs (unless passed through) nor another
                # carry: copy only those (after U >= 2 steps, P(k-1) is a tensor of this body,
                # not the carried one).
                taken = [] if passthrough else list(state_t) + list(comp_t) + list(fixed_t)
                out_state = tuple(_distinct(getattr(s, n), taken) for n in names) + tuple(sums)
                out_comp = tuple(_distinct(getattr(view, n), taken) for n in carried) if view is not None else ()
                ys = outs[0] if U == 1 else tuple(torch.stack(col) for col in zip(*outs))
                return (out_state, out_comp), ys

            return body

        def run(loop, consts, state_t, comp_t, fixed_t, ks, rows):
            return scan(body_of(loop, consts, fixed_t), (state_t, comp_t), (ks, rows))

        def stepped(passthrough: bool):
            def run_eager(loop, consts, state_t, comp_t, fixed_t, ks, rows):
                """run without the scan (whose eager call compiles the body): the steps in Python."""
                body, carry, ys = body_of(loop, consts, fixed_t, passthrough), (state_t, comp_t), []
                for i in range(ks.shape[0]):
                    carry, y = body(carry, (ks[i], rows[i]))
                    ys.append(y)
                return carry, tuple(torch.stack(col) for col in zip(*ys))

            return run_eager

        self._run_eager = stepped(False)
        # what the replay compiles: one iteration whose unchanged carries are its inputs
        # (rnnctl.sim.replay.Tape notes them as such and rotates its buffers)
        self._run_iteration = stepped(True)
        self._run = _fresh_function(run)  # (the package exports it as it is)
        self._compiled = None  # torch.compile's program of run (made or shared at its first use: _fn)
        self._kernels_built = False  # (_kernels_ready)
        # (the batch, its chunks, the robot and the dtype only sort out what dynamo's guards would refuse)
        # (with _options, made at first use: inductor_options imports inductor, which a replay
        # from a kept tape does without)
        self._share_parts = (block, U, tuple(sig), carried, fixed, tuple(names), tuple(sorted(aliases.items())),
                             first_n)
        self.shared = False  # its program is one that an earlier block of this configuration compiled
        self._setup_s = time.perf_counter() - t_setup  # importing the scan and dynamo: part of compiling

    def _block_args(self, s: LoopState, k0: int, K: int | None = None) -> tuple:
        """The compiled program's arguments for the block of K steps (default: ``block``) from
        k0, the whole batch's."""
        comp, U = self.loop.compensator, self.unroll
        K = self.block if K is None else K
        state_t = pack_state(s, self._names)
        if self._metrics is not None:
            state_t += self._metrics.carry(k0)
        comp_t = tuple(getattr(comp, n) for n in self._carried) if comp is not None else ()
        fixed_t = fixed_tensors(comp, self._fixed) if comp is not None else ()  # read, not carried (laid out per chunk)
        # Fresh tensors, not views at an offset into the run's tables: dynamo would guard on the
        # offset and compile again for every block (then, past its cache limit, run eagerly).
        ks = self._ks[k0:k0 + K].reshape(K // U, U).clone()
        rows = self._rows[k0:k0 + K].reshape(K // U, U, *self._rows.shape[1:]).clone()
        return state_t, comp_t, fixed_t, ks, rows

    def _chunk_args(self, i: int, block_args: tuple) -> tuple:
        """Chunk i's share of the block's arguments, its fixed tensors laid out (``laid_out``):
        what the program is called with."""
        idx = self._parts[i][0]
        state_t, comp_t, fixed_t, ks, rows = block_args
        if idx is not None:
            state_t, comp_t, fixed_t = (tuple(t[idx] for t in g) for g in (state_t, comp_t, fixed_t))
        return state_t, comp_t, laid_out(self._fixed, fixed_t), ks, rows

    def make_package(self, s: LoopState, k0: int):
        """The rnnctl.sim.package.ScanPackage of this block's configuration, its key computed
        from the block at k0 (nothing loaded or built: its ``key``, ``path``, ``lines``)."""
        return self._package_of(self._block_args(s, k0))

    def _package_of(self, block_args: tuple):
        """make_package, from a block's arguments (_block_args)."""
        from .package import ScanPackage

        outputs = (len(self._names) + self._n_sums, len(self._carried), len(self._sig))
        # the package traces the compiled scan's loops (the hand-written kernels through their C
        # shims: rnnctl.sim.handwritten.AOTI_SHIMS), keyed and fed from those loops' objects
        calls = getattr(self._scan_loops[0], "hand_calls", False)
        return ScanPackage(self._run, self._run_eager, self._configured_parts(block_args, self._scan_loops),
                           self._settings(), outputs, self.workers, kernels=self._kernels_ready if calls else None)

    @functools.cached_property
    def _options(self) -> dict:
        """Inductor's options for the scan's compile (and its share key)."""
        return inductor_options(SCAN_OPTIONS)

    @functools.cached_property
    def _share_key(self) -> tuple:
        """What a program this block's configuration compiled is shared by (SHARED_PROGRAMS)."""
        loop = self.loop
        return (*self._share_parts, repr(sorted(self._options.items())), str(loop.model.device),
                str(loop.model.dtype), type(loop.model).__name__, loop.n, loop.batch, self.chunk, len(self._parts),
                HAND_SCAN, HAND_NEST, HAND_RIGID, HAND_SOLVE)

    def _settings(self) -> list[str]:
        """The block's own settings, as a stored program's key holds them (rnnctl.sim.package)."""
        return [f"block={self.block}", f"unroll={self.unroll}", f"signals={self._sig}",
                f"carried={self._carried}", f"fixed={self._fixed}", f"state={self._names}",
                f"metrics={self._metrics.first_n if self._metrics is not None else None}"]

    def _configured_parts(self, block_args: tuple, loops: list | None = None) -> list:
        """(loop, constants, block arguments) per chunk: what rnnctl.sim.package keys; loops: the
        chunks' loops to take (default: their own)."""
        return [(p[1] if loops is None else loops[i], p[3], self._chunk_args(i, block_args))
                for i, p in enumerate(self._parts)]

    @property
    def _fn(self):
        """torch.compile's program of the block (made when first needed: with a package, never,
        which spares importing dynamo's frontend)."""
        if self._compiled is None:
            key = self._share_key + (torch.get_num_threads(),)  # (inductor's kernels are built for it)
            program, self.shared = _shared_program(key, functools.partial(_torch_compiled, self._run, self._options))
            self._compiled, self._key = program, key
        return self._compiled

    def _open_package(self, block_args: tuple):
        """Load or build the package's program (rnnctl.sim.package: ``self._program``) and return
        chunk 0's outputs of this first block (``block_args``), which its check ran; None (after
        one line on stderr) where there is none, and torch.compile's program runs instead."""
        from .compiled import warn

        if self.loop.model.device.type != "cpu":
            warn(f"sim.scan_package: packages are built for the CPU here, the run is on {self.loop.model.device}; "
                 f"compiling with torch.compile instead")
            return None
        from .package import FAILED_BUILDS

        pkg = None
        try:
            pkg = self._package_of(block_args)
            if pkg.key is None:
                warn(f"sim.scan_package: {pkg.why}; compiling with torch.compile instead")
                return None
            if pkg.key in FAILED_BUILDS:  # not tried again in this process: a failed build costs a cold compile
                warn(f"sim.scan_package: no package ({FAILED_BUILDS[pkg.key]}; its build failed earlier in this "
                     f"process); compiling with torch.compile instead")
                return None
            program, out = pkg.program(self._scan_loops[0], self._parts[0][3], self._chunk_args(0, block_args),
                                       on_build=functools.partial(self._compiling, package=True))
        except Exception as exc:  # export's and AOTInductor's failures are many
            msg = first_line(exc)
            if pkg is not None and pkg.key is not None:
                FAILED_BUILDS[pkg.key] = f"{type(exc).__name__}: {msg}"
            warn(f"sim.scan_package: no package ({type(exc).__name__}: {msg}); compiling with torch.compile instead")
            return None
        self._program, self.package = program, pkg
        return out

    def _open_replay(self, block_args: tuple):
        """Compile one iteration of the body (torch.compile, inductor's Python wrapper), record
        its kernels (rnnctl.sim.replay.Tape), make each chunk's Replay and check chunk 0's
        Replay of this first block against the compiled iteration run over the block, bit for
        bit; return that run's outputs (chunk 0's of this block). None (after one line on
        stderr) where the iteration cannot be replayed: the compiled scan runs instead."""
        from .compiled import warn
        from .replay import Replay, ReplayError, Tape, library, library_check, library_products, wrapper_of

        quiet = self._want_replay == "auto"  # (a refusal before compiling costs nothing: no word)
        if self.loop.model.device.type != "cpu":
            self.replay_refused = f"the replay runs on the CPU, the run is on {self.loop.model.device}"
            if not quiet:
                warn(f"sim.scan_replay: {self.replay_refused}; running the compiled scan instead")
            return None
        consts = self._parts[0][3]
        args = self._chunk_args(0, block_args)
        state_t = args[0]
        one = self._first_iteration(block_args)
        try:
            products = library_products(self._run_eager, one)  # (one eager iteration, before any compile)
        except Exception:  # (the compile below meets the same failure, and says so)
            products = []
        if products:
            self.replay_refused = (f"the step has matrix products ({', '.join(products)}), which inductor leaves "
                                   f"to a library and the replay cannot call")
            if not quiet:
                warn(f"sim.scan_replay: no replay ({self.replay_refused}); running the compiled scan instead")
            return None
        conf = None
        if REPLAY_TAPES:
            from .package import keyed

            conf = keyed(lambda: self._replay_configuration(block_args), "sim.scan_replay: the tape")
        if conf is not None and conf.key is not None:
            try:
                out = self._load_replay(conf, block_args)
                if out is not None:
                    return out
            except Exception as exc:  # a broken or foreign file: compiled and stored again below
                from .replay import remove

                warn(f"sim.scan_replay: the stored tape failed ({type(exc).__name__}: {first_line(exc)}); "
                     f"removing it and compiling the iteration again")
                remove(conf.key)
        self._before_compiling()  # (NoCompiler goes to simulate, which runs eagerly)
        self._compiling()
        try:
            loops = self._hand_written_loops()  # (the kernels' libraries building meanwhile)
            robots = tuple(getattr(m, "key", None) for m in (loops[0].base, loops[0].controller.model))
            one = (loops[0],) + one[1:]
            key = ("replay", HAND_NEST, HAND_RIGID, HAND_SOLVE, robots) + self._share_key + (torch.get_num_threads(),)
            program, self.shared = _shared_program(key, lambda: torch.compile(
                _fresh_function(self._run_iteration), fullgraph=True, dynamic=False,
                options={**inductor_options(REPLAY_OPTIONS), "post_grad_custom_post_pass": library_check()}))
            with parallel_cpp_build():
                program(*one)  # (compiles, or takes the shared program)
            library()  # (the replay's loop, built meanwhile: rnnctl.sim.replay.prefetch)
            wrapper = wrapper_of(program, one)
            # A tape per chunk: its kernels read that chunk's own loop tensors (a chunk is its own
            # ClosedLoop.select). Each chunk's first iteration replayed against the program's
            # (the recording call's), and chunk 0's whole block against the program's run of it.
            replays, buffers = [], None
            for i in range(len(self._parts)):
                one_i = (loops[i],) + self._first_iteration(block_args, i)[1:]
                tape = Tape(wrapper, program, one_i, len(state_t))
                replays.append(Replay(tape, buffers))
                buffers = replays[0].buffers  # (the chunks share the rings of buffers: Buffers)
                if not all(_same(a, b) for a, b in zip(_flat(replays[i](one_i[2:])), _flat(tape.recorded))):
                    raise ReplayError(f"chunk {i}'s replayed first step differs from the compiled iteration's")
            want = self._iterate(program, loops[0], consts, args)
            got = replays[0](args)
            if not all(_same(a, b) for a, b in zip(_flat(got), _flat(want))):
                raise ReplayError("the replayed block differs from the compiled iteration's run of it")
            tape = replays[0].tape
        except Exception as exc:  # ReplayError, or torch.compile's and the loop library's many failures
            self.replay_refused = f"{type(exc).__name__}: {first_line(exc)}"
            warn(f"sim.scan_replay: no replay ({self.replay_refused}); running the compiled scan instead")
            return None
        self.replay, self._replays = tape, replays
        if conf is not None and conf.key is not None:
            from .replay import store

            try:
                store(tape, [t for t, _ in conf.places[0]], conf.key, conf.lines)
                self.replay_stored = True
            except Exception as exc:  # (the run goes on replayed; the next one compiles again)
                warn(f"sim.scan_replay: the tape is not kept on disk ({type(exc).__name__}: {first_line(exc)})")
        return want

    def _hand_written_loops(self, calls: bool = False) -> list:
        """The chunks' loops as the replay's iteration and the compiled scan trace them: their
        robots computed by rnnctl.sim.rigid's and .solve's kernels and the network's
        sensitivity by .nest's (HAND_RIGID, HAND_SOLVE, HAND_NEST; rigid.hand_written_loops;
        ``calls``: through the kernels' C++ ops, the compiled scan's). The kernels' libraries
        start building here on other threads, as the replay's loop library does: their
        compilers run while dynamo traces."""
        loops = rigid.hand_written_loops([p[1] for p in self._parts], HAND_RIGID, HAND_SOLVE, HAND_NEST, calls)
        sizes = self._nest_sizes()
        if sizes is not None:
            nest.prefetch(*sizes)
        if calls:
            handwritten.in_background("rnnctl-calls-build", handwritten.calls_library)
            kernel = nest.kernel_id(*sizes) if sizes is not None else None
            for loop in loops:  # (the nest's kernel id: named here, not while traced; on the copies)
                if getattr(loop, "hand_nest", False):
                    loop.nest_kernel = kernel
        return loops

    def _nest_sizes(self) -> tuple | None:
        """nest.library's arguments for this block's network (None: no hand-written nest)."""
        comp = self.loop.compensator
        if HAND_NEST and comp is not None and not comp.truncate and nest.supported(comp.V.dtype, comp.V.device):
            return comp.V.dtype, self._parts[0][1].batch, comp.n_y, comp.n_hidden, comp.n_u, comp.lam
        return None

    @functools.cached_property
    def _scan_loops(self) -> list:
        """The chunks' loops as the compiled scan traces them (HAND_SCAN: the hand-written
        kernels', called through their C++ ops, :meth:`_hand_written_loops`; else the chunks'
        own)."""
        if HAND_SCAN and self.loop.model.device.type == "cpu" and handwritten.calls_supported():
            return self._hand_written_loops(calls=True)
        return [p[1] for p in self._parts]

    def _kernels_ready(self) -> None:
        """Build (or wait for) what the compiled scan's C++ ops load (calls.cpp's library, made
        global for a package's C shims, and each kernel's, rnnctl.sim.handwritten) before the
        program's first call; after its compile or build where the two are apart (the kept
        program's, a package's), so that the builds overlap the trace."""
        loop = self._scan_loops[0]
        if self._kernels_built or not getattr(loop, "hand_calls", False):
            return
        try:
            handwritten.calls_global()  # (built and loaded; global, for a package's C shims)
            for model in {id(m): m for m in (loop.base, loop.controller.model)}.values():
                if isinstance(model, rigid.HandWritten):
                    model.build()
            sizes = self._nest_sizes()
            if getattr(loop, "nest_kernel", None) is not None and sizes is not None:
                handwritten.register_kernel(nest.library(*sizes)[0], loop.nest_kernel, nest.numels(*sizes[1:5]))
        except Exception as exc:
            raise RuntimeError(f"the compiled scan's hand-written kernels cannot be built ({type(exc).__name__}: "
                               f"{first_line(exc)}); rnnctl.sim.scan.HAND_SCAN = False compiles the scan without "
                               f"them") from exc
        self._kernels_built = True

    def _open_kept(self, block_args: tuple):
        """Load the compiled scan kept on disk for this configuration (rnnctl.sim.kept), check
        chunk 0's first steps against the eager body's (rnnctl.sim.package.check_excess), or
        compile it ahead of time and keep it there; it is then ``self._compiled``, and this
        returns chunk 0's outputs of the block. None where torch.compile's program runs as
        without it: where this process holds one for the block (SHARED_PROGRAMS), or where it
        cannot be kept (torch before 2.10, an unkeyable configuration, not the CPU; a failed
        compile, after one line on stderr). ``kept``: "loaded" (from the disk),
        "held" (compiled earlier in this process), "stored" (compiled and kept now) or "compiled"
        (compiled now, not kept: its file failed)."""
        from . import kept
        from .package import CHECK_STEPS, check_excess, configuration, keyed

        if self.loop.model.device.type != "cpu" or not kept.available():
            return None
        with SHARED_PROGRAMS.lock:  # (a program of this process, dynamo's guards and all, serves the block untraced)
            if self._share_key + (torch.get_num_threads(),) in SHARED_PROGRAMS:
                return None
        conf = keyed(lambda: configuration(
            self._configured_parts(block_args),
            [f"kept_scan={kept.KEPT_FORMAT}", f"options={sorted(self._options.items(), key=repr)!r}",
             *self._settings()]),
            "sim.scan: the compiled scan")
        if conf is None or conf.key is None:
            return None
        self._before_compiling()  # (loading may build inductor's C++ where its cache lacks it)
        _, plain_sub, _, consts = self._parts[0]
        sub = self._scan_loops[0]
        args = self._chunk_args(0, block_args)
        program, path = kept.PROGRAMS.take(conf.key), kept.path_of(conf.key)
        how = "held" if program is not None else None
        # torch.compile's program, where a call fails the kept one's guards (kept.Guarded); of
        # the block's function and options, not of the block: a held program must not hold it
        plain = functools.partial(_torch_compiled, self._run, self._options)
        if program is None and path.exists():

            def first(loaded):  # (its guards refusing this first block: a failed file)
                self._kernels_ready()
                out = loaded(sub, consts, *args)
                # the eager body over the steps the check compares, not the block (the Panda's
                # eager step costs milliseconds)
                n = -(-CHECK_STEPS // self.unroll)
                with torch.no_grad(), ops.traced_forms():
                    want = self._run_eager(plain_sub, consts, *args[:3], args[3][:n].clone(), args[4][:n].clone())
                excess = check_excess(out, want)
                if excess is not None:
                    raise RuntimeError(f"missed the eager scan by {excess:.3g} past its tolerance")
                return out

            got = kept.load_checked(path, self._options, first, "sim.scan", "program", "compiling the scan again")
            if got is not None:
                program = kept.Guarded(got[0], plain)
                kept.PROGRAMS.keep(conf.key, program)
                self._compiled, self.kept = program, "loaded"
                return got[1]
        if program is None:
            self._compiling()
            with parallel_cpp_build():
                compiled_ahead, how = kept.compile_and_store(self._run, self._options, (sub, consts, *args), path,
                                                             conf.lines, "sim.scan", "compiled scan")
            if compiled_ahead is None:
                return None
            program = kept.Guarded(compiled_ahead, plain)
            kept.PROGRAMS.keep(conf.key, program)
        self._compiled, self.kept = program, how
        self._kernels_ready()  # (after the ahead-of-time compile, which the builds overlapped)
        return program(sub, consts, *args)

    def _compiling(self, package: bool = False) -> None:
        """Say once (``on_compile``) that a compile starts (``package``: a package's build)."""
        tell, self.on_compile = self.on_compile, None
        if tell is not None:
            tell(package)

    def _before_compiling(self) -> None:
        """What a compile needs, where a kept tape might have spared it (``_lazy``): a C++
        compiler (NoCompiler, with compiled.compiler_problem's reason, where there is none) and
        inductor's ISA probe started."""
        if not self._lazy:
            return
        self._lazy = False
        from .compiled import NoCompiler, compiler_problem

        problem = compiler_problem()
        if problem is not None:
            raise NoCompiler(problem)
        if self.loop.model.device.type == "cpu":
            strides.install()
        prefetch_vec_isa()

    def _replay_configuration(self, block_args: tuple):
        """The key of the replay's stored tape (rnnctl.sim.package.configuration): the block's
        settings, the tape's format and the compile's own check, the loop, the environment."""
        from .package import configuration
        from .replay import TAPE_FORMAT, library_check_id

        return configuration(self._configured_parts(block_args),
                             [f"replay_tape={TAPE_FORMAT}", f"replay_check={library_check_id()}",
                              *self._settings()])

    def _load_replay(self, conf, block_args: tuple):
        """Replay the first block from the tape stored under ``conf.key``, after checking each
        chunk's first iteration against the eager body's in the traced forms (within
        rnnctl.sim.package.agree's tolerance: a tape of another configuration misses by orders
        more; one iteration, because over a block a chaotic setting, as the paper's beta,
        amplifies the ulps in which the two differ past it); its outputs (chunk 0's), or None
        where none is stored. Raises where the stored tape fails."""
        from .package import agree
        from .replay import Replay, ReplayError, load

        tapes = load(conf.key, [[t for t, _ in places] for places in conf.places])
        if tapes is None:
            return None
        replays, buffers = [], None
        for i, tape in enumerate(tapes):
            replays.append(Replay(tape, buffers))
            buffers = replays[0].buffers
            one = self._first_iteration(block_args, i)
            got = replays[i](one[2:])
            with torch.no_grad(), ops.traced_forms():
                want = self._run_eager(*one)
            excess = agree(got, want)
            if excess is not None:
                raise ReplayError(f"chunk {i}'s first iteration missed the eager body's by {excess:.3g} past the "
                                  f"tolerance")
        out = replays[0](self._chunk_args(0, block_args))
        self.replay, self._replays, self.replay_loaded = tapes[0], replays, True
        return out

    @staticmethod
    def _iterate(program, sub, consts, args) -> tuple:
        """The one-iteration program run over a block's iterations, its outputs stacked as the
        scan's are."""
        state_t, comp_t, fixed_t, ks, rows = args
        ys = []
        for i in range(ks.shape[0]):
            (state_t, comp_t), y = program(sub, consts, state_t, comp_t, fixed_t, ks[i:i + 1].clone(),
                                           rows[i:i + 1].clone())
            state_t, comp_t = _unshared(list(state_t) + list(comp_t), len(state_t))
            state_t, comp_t = tuple(state_t), tuple(comp_t)
            ys.append(y)
        return (state_t, comp_t), tuple(torch.cat(col) for col in zip(*ys))

    @staticmethod
    def _split(loop: ClosedLoop, chunk: int, workers: int, onsets: Tensor | None = None) -> list:
        """(index or None, loop, rollouts it holds, constants) per chunk; onsets: the metrics'
        (B, F), which each chunk's loop then holds as ``metric_onsets`` (its rollouts')."""
        B, comp = loop.batch, loop.compensator
        if scan_chunks(B, chunk, workers) == 1:
            part = copy.copy(_traceable(loop))
            part.compensator = None  # as a chunk's below (the body reads the networks' state from the carry)
            if onsets is not None:
                part.metric_onsets = onsets
            return [(None, part, B, _Constants(comp) if comp is not None else None)]
        size, parts = scan_chunk_size(B, chunk, workers), []
        for lo in range(0, B, size):
            real = min(size, B - lo)
            idx = torch.arange(lo, lo + size).clamp(max=B - 1)  # padded with the last rollout
            part = _traceable(loop.select(idx))
            part.compensator = None  # the scan carries the networks' state itself (and no copy of it)
            idx = idx.to(loop.model.device)
            if onsets is not None:
                part.metric_onsets = onsets[idx]
            parts.append((idx, part, real, _Constants(comp, idx) if comp is not None else None))
        return parts

    def matrix_products(self, s: LoopState) -> list[str]:
        """The matrix products (ATen ops) one iteration of the body calls from state ``s``: what
        refuses the replay before anything compiles (rnnctl.sim.replay.library_products)."""
        from .replay import library_products

        return library_products(self._run_eager, self._first_iteration(self._block_args(s, s.k, self.unroll)))

    def _first_iteration(self, block_args: tuple, i: int = 0) -> tuple:
        """The body's arguments (its loop, constants, then the block's) for the first iteration
        of chunk i's block."""
        _, sub, _, consts = self._parts[i]
        state_t, comp_t, fixed_t, ks, rows = self._chunk_args(i, block_args)
        return sub, consts, state_t, comp_t, fixed_t, ks[0:1].clone(), rows[0:1].clone()

    @property
    def replaying(self) -> bool:
        """Whether the blocks run replayed (rnnctl.sim.replay): from the first block's end on."""
        return bool(self._replays)

    def steps_from(self, k: int, bound: int) -> int:
        """How many steps the next call from step k runs without passing ``bound`` (a
        checkpoint or the end): a block, or 0 where none fits; once replaying, as many whole
        iterations as fit, their stacked signals up to REPLAY_CALL_BYTES (at least a block's)."""
        if not self._replays:
            return self.block if k + self.block <= bound else 0
        U, left = self.unroll, (bound - k) // self.unroll * self.unroll
        if self.step_bytes is None:  # (no call has run yet)
            return min(self.block, left)
        if self.step_bytes == 0:  # nothing stacked: one call to the bound
            return left
        return min(max(self.block, REPLAY_CALL_BYTES // self.step_bytes // U * U), left)

    def __call__(self, s: LoopState, k0: int, steps: int | None = None) -> tuple[LoopState, dict[str, Tensor]]:
        """Steps k0 .. k0 + steps - 1 (steps: default ``block``; other lengths, multiples of
        ``unroll``, only once the replay runs: steps_from)."""
        loop, comp, U = self.loop, self.loop.compensator, self.unroll
        K = self.block if steps is None else steps
        if K != self.block and (not self._replays or K < 1 or K % U):
            raise ValueError(f"ScanBlock: {K} steps a call; only the replay runs other lengths than {self.block} "
                             f"(multiples of {U})")
        if not 0 <= k0 <= loop.steps - K:
            raise ValueError(f"ScanBlock: a block of {K} steps from k = {k0} passes the run's {loop.steps} steps")
        block_args = self._block_args(s, k0, K)
        comp_t = block_args[1]

        def part(i: int):
            consts = self._parts[i][3]
            args = self._chunk_args(i, block_args)
            if self._replays:
                return self._replays[i](args)
            if self._program is not None:
                return self._program(*args, self.package.current(i))
            return self._fn(self._scan_loops[i], consts, *args)

        t0 = time.perf_counter()
        with warnings.catch_warnings(), pooled_buffers(SCAN_POOL and loop.model.device.type == "cpu"):
            warnings.filterwarnings("ignore", category=FutureWarning, module=r"torch\.")
            warnings.filterwarnings("ignore", category=UserWarning, module=r"torch\.")
            if self.warm:
                first = []
            elif self._want_package and (out0 := self._open_package(block_args)) is not None:
                first = [out0]
            elif self._want_replay and (out0 := self._open_replay(block_args)) is not None:
                first = [out0]
            elif KEEP_PROGRAMS and (out0 := self._open_kept(block_args)) is not None:
                first = [out0]
            else:  # alone: the first call compiles, which must not race
                self._before_compiling()
                self._compiling()
                from torch._dynamo.utils import counters

                graphs = counters["stats"]["unique_graphs"]
                self._kernels_ready()  # (torch.compile's first call compiles and runs: before it)
                with parallel_cpp_build():
                    first = [part(0)]
                if self.shared and counters["stats"]["unique_graphs"] != graphs:
                    with SHARED_PROGRAMS.lock:  # its guards failed for this block: no gain in sharing it
                        SHARED_PROGRAMS.pop(self._key, None)
            rest = range(len(first), len(self._parts))
            if self.workers > 1 and len(rest) > 1:
                with ThreadPoolExecutor(self.workers) as pool:
                    results = first + list(pool.map(part, rest))
            else:
                results = first + [part(i) for i in rest]
        if not self.warm:
            self.compile_s, self.warm = self._setup_s + time.perf_counter() - t0, True
        if U > 1:  # the stacked signals (K / U, U, ...) as (K, ...)
            results = [(c, tuple(y.flatten(0, 1) for y in ys)) for c, ys in results]
        if len(results) == 1:
            (state_out, comp_out), ys = results[0]
        else:  # the chunks back into one batch, without the padding
            reals = [p[2] for p in self._parts]

            def join(i: int, dim: int, pick):
                return torch.cat([pick(r)[i].narrow(dim, 0, m) for r, m in zip(results, reals)], dim)

            state_out = [join(i, 0, lambda r: r[0][0]) for i in range(len(block_args[0]))]
            comp_out = [join(i, 0, lambda r: r[0][1]) for i in range(len(comp_t))]
            ys = [results[0][1][i] if n == "theta_d" else join(i, 1, lambda r: r[1])  # theta_d: one row for all
                  for i, n in enumerate(self._sig)]
        if len(results) == 1:  # (joined chunks are new tensors already)
            state_out, comp_out = _unshared(list(state_out) + list(comp_out), len(state_out))
        new = self._unpack(state_out)
        new.k = k0 + K
        ys = dict(zip(self._sig, ys))
        self.step_bytes = sum(y[0].numel() * y.element_size() for y in ys.values())
        if self._metrics is not None:
            self._metrics.take_block(state_out[len(self._names):], ys["emax"],
                                     [(k0 + i + 1) * loop.dt for i in range(K)])
        if comp is not None:
            for n, t in zip(self._carried, comp_out):
                setattr(comp, n, t)
            comp._P_spare = torch.zeros_like(comp.dy_dV)
            comp._set_pending(False)
        return new, ys
