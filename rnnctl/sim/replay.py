"""The scan's block replayed from fixed buffers: inductor's kernels of one iteration, called
from a C++ loop (``sim.scan_replay``: "auto" by default; issue 18).

Why: at small batches most of a compiled scan's step is not arithmetic but inductor's while
loop around it (its C++ wrapper makes some 50 buffers and hands on some 80 tensor handles in
every iteration; docs/speed.md). Here one iteration of the scan's body (``ScanBlock``'s
``run_eager`` over one iteration) is compiled by torch.compile with inductor's Python wrapper,
and that wrapper's work is recorded once (:class:`Tape`, one per chunk): the buffers it
allocates and, in order, the C++ kernels it calls with their buffers. If that is all it does (no library call
such as a matrix product, nothing written into an input), the block runs as the recorded
kernel calls, iteration after iteration, from ``replay.cpp``: every buffer is allocated once,
the carried outputs of an iteration are the inputs of the next (a buffer that holds one is a
ring of two or three copies, shared by the chunks a thread runs: :class:`Buffers`; a carry
passed on unchanged, as P(k-2) <- P(k-1), is read where it was written, not copied), and each
iteration's signals are copied into the block's stacked outputs.

The kernels are the compiled program's own, given the same inputs, so a replayed block
equals the compiled one-iteration program run over the block bit for bit; ScanBlock checks
that on the first block of each run (each chunk's first step, and chunk 0's block against the
program's run of it, which is that block's result) and refuses otherwise; tests/test_replay.py
checks the replay against the eager loop.

Before anything compiles, :func:`library_products` runs one iteration eagerly and looks for
matrix products (which inductor leaves to a library: the rigid-body robots' step has them);
under "auto" they refuse the replay without a word. Inside the compile, :func:`library_check`
refuses any other library call before code is generated. Once checked, chunk 0's tape is kept
on disk (:func:`store`, keyed as rnnctl.sim.package keys its programs), and a later run of the
configuration replays from it (:func:`load`) without tracing or compiling, after each chunk's
first iteration is checked against the eager body's.
"""
from __future__ import annotations

import ast
import ctypes
import hashlib
import json
import math
import os
import shutil
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

SOURCE = Path(__file__).with_name("replay.cpp")
# What the recorded wrapper may do besides calling its kernels: allocate buffers, view them,
# check its inputs' layout (torch 2.13's inductor Python wrapper).
WRAPPER_CALLS = {"empty_strided_cpu", "reinterpret_tensor", "assert_size_stride", "assert_alignment"}
# Library calls the replay makes itself: rnnctl's hand-written kernels (rnnctl.sim.nest, .rigid,
# .solve), by the op's name in the wrapper and in inductor's graph.
HAND_WRITTEN_OPS = {"rnnctl.sensitivity_nest.default", "rnnctl.rigid_terms.default", "rnnctl.spd_solve.default"}
HAND_WRITTEN = {f"torch.ops.{op}" for op in HAND_WRITTEN_OPS}
_build_lock = threading.Lock()
_record_lock = threading.Lock()  # (recording patches the wrapper module's globals)
_lib: ctypes.CDLL | None = None
_wide: dict[int, ctypes.CDLL] = {}  # arity -> the library of that arity's trampoline


class ReplayError(RuntimeError):
    """The compiled iteration cannot be replayed (the message says why)."""


def _library_key() -> str:
    """What the loop's libraries are built from: replay.cpp's source and torch's version."""
    return hashlib.sha256(SOURCE.read_bytes() + torch.__version__.encode()).hexdigest()[:16]


def library() -> ctypes.CDLL:
    """replay.cpp built (once per source and torch version, beside the scan's pool library)."""
    global _lib
    with _build_lock:
        if _lib is None:
            from .pool import build_library, cache_dir

            target = cache_dir() / f"rnnctl_replay_{_library_key()}.so"
            if not target.exists():
                build_library(SOURCE, target, with_torch=False)
            lib = ctypes.CDLL(str(target))
            lib.rnnctl_replay_max_args.restype = ctypes.c_int64
            lib.rnnctl_replay_trampoline.restype = ctypes.c_void_p
            lib.rnnctl_replay_trampoline.argtypes = [ctypes.c_int64]
            lib.rnnctl_replay_run.restype = None
            lib.rnnctl_replay_run.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64,
                                              ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64,
                                              ctypes.c_void_p, ctypes.c_void_p]
            _lib = lib
        return _lib


def trampoline(arity: int) -> int:
    """The address of the function that calls a kernel of ``arity`` pointer arguments: from the
    loop's library up to its max_args, else from a library built for that arity alone (once,
    a second or so; kept beside the loop's)."""
    lib = library()
    if arity <= lib.rnnctl_replay_max_args():
        return lib.rnnctl_replay_trampoline(arity)
    with _build_lock:
        if arity not in _wide:
            from .pool import build_library, cache_dir

            target = cache_dir() / f"rnnctl_replay_{_library_key()}_{arity}.so"
            try:
                if not target.exists():
                    build_library(SOURCE, target, with_torch=False, defines=(f"RNNCTL_WIDE_ARITY={arity}",))
                _wide[arity] = ctypes.CDLL(str(target))
            except Exception as exc:  # (no compiler where a kept tape needs a new arity, say)
                from .compiled import first_line

                raise ReplayError(f"no trampoline for a kernel of {arity} arguments ({type(exc).__name__}: "
                                  f"{first_line(exc)})") from exc
        return ctypes.cast(_wide[arity].rnnctl_replay_wide, ctypes.c_void_p).value


def prefetch() -> None:
    """Build or load the loop's library on a background thread (while dynamo traces)."""
    if _lib is None:
        threading.Thread(target=_quiet_library, name="rnnctl-replay-build", daemon=True).start()


def _quiet_library() -> None:
    try:
        library()
    except Exception:  # the first block meets the same failure and reports it
        pass


class Wrapper(NamedTuple):
    """An inductor Python wrapper: its module's globals (its kernels and allocator are names
    there, which Tape replaces while it records) and its kernels' argument types by name."""

    names: dict
    kernels: dict[str, list[str]]


# Matrix products inductor leaves to a library (on the CPU, without max-autotune: extern
# kernels around its own), which the replay cannot call.
LIBRARY_PRODUCTS = ("mm", "bmm", "addmm", "baddbmm", "convolution")


def library_ops(graph) -> list[str]:
    """The ops of a post-grad FX graph (inductor's, after its own decompositions) that its
    wrapper would run as library calls rather than generated kernels: a matrix product, a
    fallback op, or an op inductor has no lowering for. Sorted, each once."""
    from torch._inductor import lowering

    products = {getattr(torch.ops.aten, n).default for n in LIBRARY_PRODUCTS}
    found = set()
    for node in graph.nodes:
        t = node.target
        if node.op != "call_function" or not isinstance(t, torch._ops.OpOverload) or str(t) in HAND_WRITTEN_OPS:
            continue
        if t in products or t in lowering.fallbacks or \
                (t not in lowering.lowerings and t.overloadpacket not in lowering.lowerings):
            found.add(str(t))
    return sorted(found)


def library_products(fn, args: tuple) -> list[str]:
    """The matrix products (LIBRARY_PRODUCTS) that ``fn(*args)`` calls, run once eagerly in the
    traced forms (rnnctl.ops.traced_forms: the code paths torch.compile traces), on copies of
    the tensors in ``args`` and under a dispatch mode that notes each ATen op: the replay's
    check before compiling, far cheaper than the trace inductor's own check (library_check)
    needs (docs/speed.md). ``fn`` must not change what it closes over (the scan's body does
    not: the scan requires it)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from .. import ops

    names, found = set(LIBRARY_PRODUCTS), set()

    class Noted(TorchDispatchMode):
        @classmethod
        def _should_skip_dynamo(cls) -> bool:
            # (else torch wraps __torch_dispatch__ in torch._disable_dynamo, whose first call
            # imports dynamo: a second or two a replay from a kept tape does without)
            return False

        def __torch_dispatch__(self, func, types, a=(), kw=None):
            if func.overloadpacket.__name__ in names:
                found.add(str(func))
            return func(*a, **(kw or {}))

    def copied(x):
        if isinstance(x, Tensor):
            return x.clone()
        if isinstance(x, (tuple, list)):
            return type(x)(copied(y) for y in x)
        return x

    args = copied(args)
    with torch.no_grad(), ops.traced_forms(), Noted():
        fn(*args)
    return sorted(found)


def library_check():
    """inductor's last post-grad pass for the replay's iteration (``post_grad_custom_post_pass``):
    raises ReplayError where the graph has library_ops, before inductor generates and GCC
    builds any code (for the Panda, whose rigid-body products are batched matrix products, that
    is most of the one-iteration compile). The wrapper's check stays the last word."""
    from torch._inductor.custom_graph_pass import CustomGraphPass

    class LibraryCheck(CustomGraphPass):
        def __call__(self, graph) -> None:
            found = library_ops(graph)
            if found:
                raise ReplayError(f"the step has library calls ({', '.join(found[:3])}"
                                  f"{', ...' if len(found) > 3 else ''}), which the replay cannot make")

        def uuid(self) -> str:  # (inductor's cache key)
            return library_check_id()

    return LibraryCheck()


def library_check_id() -> str:
    """library_check's identity (its source and the products it refuses), without importing
    inductor: inductor's cache key for the compile it runs in, and part of a kept tape's key."""
    import inspect

    return hashlib.sha256((inspect.getsource(library_ops) + ",".join(LIBRARY_PRODUCTS) +
                           ",".join(sorted(HAND_WRITTEN_OPS))).encode()).hexdigest()


def wrapper_of(program, args: tuple) -> Wrapper:
    """The inductor Python wrapper that runs when ``program(*args)`` is called (the program is
    called once, under a spy on inductor's compiled graph), checked once for what a replay
    needs (:func:`_check_wrapper`). Raises ReplayError where not exactly one inductor graph ran
    or the wrapper cannot be replayed."""
    from torch._inductor.output_code import CompiledFxGraph

    seen, original, me = [], CompiledFxGraph.__call__, threading.get_ident()

    def spy(self, inputs):  # (another thread's graphs pass unnoted)
        if threading.get_ident() == me:
            seen.append(self)
        return original(self, inputs)

    with _record_lock:
        CompiledFxGraph.__call__ = spy
        try:
            program(*args)
        finally:
            CompiledFxGraph.__call__ = original
    if len(seen) != 1:
        raise ReplayError(f"{len(seen)} inductor graphs ran in one iteration, not one")
    fn = seen[0].current_callable
    g = getattr(getattr(fn, "__func__", fn), "__globals__", None)
    if not isinstance(g, dict) or "__file__" not in g or "empty_strided_cpu" not in g:
        raise ReplayError("the compiled iteration's wrapper is not inductor's Python wrapper")
    return Wrapper(g, _check_wrapper(g["__file__"])[0])


def _check_wrapper(path: str) -> tuple[dict[str, list[str]], set[str]]:
    """The kernels' argument types (by kernel name) and the names the wrapper (the Python
    file at ``path``) calls; raises ReplayError where it does anything else than allocate,
    view and call kernels."""
    tree = ast.parse(Path(path).read_text())
    kernels: dict[str, list[str]] = {}
    for node in tree.body:  # name = async_compile.cpp_pybinding([types...], source)
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.Call) and \
                isinstance(node.value.func, ast.Attribute) and node.value.func.attr == "cpp_pybinding":
            types = ast.literal_eval(node.value.args[0])
            kernels[node.targets[0].id] = list(types)
    call = next((f for c in tree.body if isinstance(c, ast.ClassDef) and c.name == "Runner" for f in c.body
                 if isinstance(f, ast.FunctionDef) and f.name == "call"), None)
    if call is None:
        raise ReplayError("the wrapper has no Runner.call")
    called = set()
    for node in ast.walk(call):
        if isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Name):
                called.add(f.id)
            elif isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) and f.value.id == "args" \
                    and f.attr == "clear":
                continue
            elif ast.unparse(f) in HAND_WRITTEN:  # rnnctl's own kernel, which the tape records as inductor's
                if node.keywords:
                    raise ReplayError(f"the step's program calls {ast.unparse(f)} with keywords")
                continue
            else:
                raise ReplayError(f"the step's program calls {ast.unparse(f)} (a library call the replay cannot make)")
    other = called - WRAPPER_CALLS - set(kernels)
    if other:
        raise ReplayError(f"the step's program calls {sorted(other)}")
    return kernels, called


def passed_on(out_slots: list) -> list[tuple[int, int]]:
    """Per carried output, (the buffer of the step it comes from, how many iterations it was
    passed on unchanged before): an output that is a carried input (as P(k-2) <- P(k-1)) is
    followed back to the buffer it was written into, which :class:`Replay` then keeps for that
    many more iterations instead of copying it. ReplayError where a chain of such outputs
    comes to no buffer of the step (carried inputs that swap)."""
    found = []
    for j in range(len(out_slots)):
        depth, seen = 0, {j}
        while out_slots[j].kind == "input":
            j, depth = out_slots[j].index, depth + 1
            if j in seen:
                raise ReplayError("carried inputs pass one another on with no buffer of the step among them")
            seen.add(j)
        found.append((out_slots[j].index, depth))
    return found


def rings(n_allocs: int, chains: list[tuple[int, int]]) -> list[int]:
    """How many copies of each allocation of the step a replay cycles through (iteration i
    writes copy i mod that), from the carried outputs' :func:`passed_on`: one for a buffer used
    within an iteration; for one holding a carried output, 2 + the iterations it is passed on
    (written by iteration i, read by i + 1 and by as many more, written again by the first
    after those)."""
    size = [1] * n_allocs
    for b, depth in chains:
        size[b] = max(size[b], 2 + depth)
    return size


@dataclass
class Slot:
    """Where one pointer of an iteration comes from: kind "buffer" (index into the recorded
    allocations), "input" (the carried state and compensator tensors, in order), "fixed" (the
    read-only compensator tensors), "ks" / "rows" (the block's steps and reference rows, which
    advance by one row an iteration) or "const" (a tensor of the loop, kept), and the byte
    offset from that tensor's first element."""

    kind: str
    index: int
    offset: int


class Source(NamedTuple):
    """Where a carried input of an iteration lies: copy ``copy`` of the step's buffer ``index``
    (copy None: the block's own carried input ``index``), ``offset`` bytes in."""

    copy: int | None
    index: int
    offset: int


class Tape:
    """One iteration of the compiled body as recorded: the allocations (their shapes, strides,
    dtypes), the kernels (address and arity) and every pointer's Slot, and where the carried
    outputs and the signals lie (buffer Slots with their shapes and strides)."""

    def __init__(self, wrapper: Wrapper, run, args: tuple, n_state: int):
        """wrapper: the inductor wrapper that ``run(*args)`` runs (wrapper_of)."""
        kernels, wrapper = wrapper.kernels, wrapper.names
        allocs, calls = [], []
        missing = [n for n in kernels if n not in wrapper]
        if missing:
            raise ReplayError(f"the wrapper's kernels {missing[:2]} are not compiled")
        originals = {"empty_strided_cpu": wrapper["empty_strided_cpu"], **{n: wrapper[n] for n in kernels}}

        me = threading.get_ident()  # (another thread running the same program is not recorded)

        def allocate(size, stride, dtype):
            t = originals["empty_strided_cpu"](size, stride, dtype)
            if threading.get_ident() == me:
                allocs.append(t)
            return t

        def recorder(name):
            fn = originals[name]
            so = getattr(getattr(fn, "__self__", None), "__file__", None)

            def call(*a):
                if threading.get_ident() == me:
                    calls.append((name, kernels[name], so, a))
                return fn(*a)

            return call

        def hand_written(op, types, so, a):  # a call of rnnctl's own kernel (rnnctl.sim.handwritten), from this thread
            calls.append((op, types, so, a))

        from . import handwritten

        with _record_lock, handwritten.recording(hand_written):
            wrapper["empty_strided_cpu"] = allocate
            for n in kernels:
                wrapper[n] = recorder(n)
            try:
                out = run(*args)
            finally:
                wrapper.update(originals)
        state_t, comp_t, fixed_t, ks, rows = args[2:]
        inputs = list(state_t) + list(comp_t)
        (out_state, out_comp), ys = out
        named = [("buffer", allocs), ("input", inputs), ("fixed", list(fixed_t)), ("ks", [ks]), ("rows", [rows])]

        def slot(t: Tensor, consts: list) -> Slot:
            p = t.data_ptr()
            for kind, group in named:
                for i, g in enumerate(group):
                    base, n = g.untyped_storage().data_ptr(), g.untyped_storage().nbytes()
                    if base <= p < base + max(n, 1):
                        return Slot(kind, i, p - g.data_ptr())
            for i, c in enumerate(consts):
                if c.untyped_storage().data_ptr() == t.untyped_storage().data_ptr():
                    return Slot("const", i, p - c.data_ptr())
            consts.append(t)
            return Slot("const", len(consts) - 1, 0)

        self.consts: list[Tensor] = []
        self.slots: list[Slot] = []
        self.fns, self.arity = [], []
        self.names = [name for name, _, _, _ in calls]  # what each call is (inductor's kernel names, a hand-written op's)
        self.files: list[str] = []  # each call's kernel library (what store copies)
        for name, types, so, a in calls:
            if len(a) != len(types):
                raise ReplayError(f"kernel {name[:40]}... takes {len(a)} arguments ({len(types)} declared)")
            for t, ty in zip(a, types):
                if not isinstance(t, Tensor):
                    raise ReplayError(f"a kernel takes a {type(t).__name__} argument, not a buffer")
                s = slot(t, self.consts)
                if "const" not in ty and s.kind != "buffer":
                    raise ReplayError("a kernel writes into one of the program's inputs")
                self.slots.append(s)
            if so is None:
                raise ReplayError("a kernel's library is not known")
            self.fns.append(ctypes.cast(ctypes.CDLL(so).kernel, ctypes.c_void_p).value)
            self.files.append(so)
            self.arity.append(len(a))
        carried = list(out_state) + list(out_comp)
        self.out_slots = [slot(t, []) for t in carried]
        self.sig_slots = [slot(t, []) for t in ys]
        for s, t, like in zip(self.out_slots, carried, inputs):
            if s.kind not in ("buffer", "input"):
                raise ReplayError("a carried output is neither a buffer of the step nor one of its carried inputs")
            if (t.shape, t.stride(), t.dtype) != (like.shape, like.stride(), like.dtype):
                raise ReplayError("a carried output's layout differs from its input's")
        passed_on(self.out_slots)  # (raises where the carried inputs only pass one another on)
        if any(s.kind != "buffer" or not t.is_contiguous() for s, t in zip(self.sig_slots, ys)):
            raise ReplayError("a signal is not a contiguous buffer of the step")
        self.out_like = [(t.shape, t.stride(), t.dtype) for t in carried]
        self.sig_like = [(t.shape, t.dtype, t.numel() * t.element_size()) for t in ys]
        self.allocs = [(t.shape, t.stride(), t.dtype) for t in allocs]
        self.const_versions = [c._version for c in self.consts]
        self.n_state = n_state
        self.recorded = out

    @classmethod
    def restored(cls, data: dict, tensors: list[Tensor], fns: list[int]) -> "Tape":
        """A tape as :func:`store` wrote it (``data``), for a chunk whose loop tensors (in
        package.describe's order) are ``tensors``, its kernels at the addresses ``fns``."""
        tape = cls.__new__(cls)
        consts = data["consts"]  # per recorded constant: (loop tensor, byte offset from its first element)
        used = sorted({g for g, _ in consts})  # the loop tensors the kernels read, as the tape's constants
        at = {g: i for i, g in enumerate(used)}
        slots = []
        for kind, index, offset in data["slots"]:
            if kind == "const":
                g, extra = consts[index]
                index, offset = at[g], offset + extra
            slots.append(Slot(kind, index, offset))
        tape.consts = [tensors[g] for g in used]
        tape.slots, tape.fns, tape.arity, tape.files = slots, list(fns), list(data["arity"]), []
        tape.names = list(data["names"])
        tape.out_slots = [Slot(*s) for s in data["out_slots"]]
        tape.sig_slots = [Slot(*s) for s in data["sig_slots"]]
        tape.out_like = [(torch.Size(sz), tuple(st), _dtype(dt)) for sz, st, dt in data["out_like"]]
        tape.sig_like = [(torch.Size(sz), _dtype(dt), nb) for sz, dt, nb in data["sig_like"]]
        tape.allocs = [(torch.Size(sz), tuple(st), _dtype(dt)) for sz, st, dt in data["allocs"]]
        tape.const_versions = [c._version for c in tape.consts]
        tape.n_state, tape.recorded = data["n_state"], None
        return tape


# What a stored tape holds (bump when that changes): tape.json, the kernels' libraries k<i>.so.
# 2: a carried output may be a carried input (Slot kind "input"). 3: the calls' names.
TAPE_FORMAT = 3


def tape_dir(key: str) -> Path:
    """Where the tape of the configuration ``key`` is kept: replay-tapes/<key>/ in rnnctl's
    cache (rnnctl.sim.pool.cache_dir, inside inductor's: an empty inductor cache has none)."""
    from .pool import cache_dir

    return cache_dir() / "replay-tapes" / key


def store(tape: Tape, tensors: list[Tensor], key: str, lines: list[str]) -> Path:
    """Keep chunk 0's ``tape`` on disk under ``key`` (rnnctl.sim.package.configuration's),
    with copies of its kernels' libraries, so that a later process replays the configuration
    without tracing or compiling it (:func:`load`). tensors: the chunk's loop tensors (in
    describe's order); every tensor a kernel reads that is no argument of the block must be one
    of them (its place is stored, not its values), else ReplayError. Written aside and renamed:
    a process never sees half a tape."""
    consts = []
    for c in tape.consts:
        at = c.untyped_storage().data_ptr()
        g = next((i for i, t in enumerate(tensors) if t.untyped_storage().data_ptr() == at), None)
        if g is None:
            raise ReplayError("a kernel reads a tensor that is not the loop's (it cannot be stored)")
        consts.append((g, c.data_ptr() - tensors[g].data_ptr()))
    files = list(dict.fromkeys(tape.files))
    data = {"format": TAPE_FORMAT, "consts": consts, "arity": tape.arity, "names": tape.names, "n_state": tape.n_state,
            "slots": [(x.kind, x.index, x.offset) for x in tape.slots],
            "file_of": [files.index(f) for f in tape.files], "files": len(files),
            "out_slots": [(x.kind, x.index, x.offset) for x in tape.out_slots],
            "sig_slots": [(x.kind, x.index, x.offset) for x in tape.sig_slots],
            "out_like": [(list(sz), list(st), str(dt)) for sz, st, dt in tape.out_like],
            "sig_like": [(list(sz), str(dt), nb) for sz, dt, nb in tape.sig_like],
            "allocs": [(list(sz), list(st), str(dt)) for sz, st, dt in tape.allocs]}
    final = tape_dir(key)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=final.parent, prefix=".new-"))
    try:
        for i, f in enumerate(files):
            shutil.copyfile(f, tmp / f"k{i}.so")
        (tmp / "about.txt").write_text("\n".join(lines) + "\n")  # what it was keyed by, for a person
        (tmp / "tape.json").write_text(json.dumps(data))
        try:
            os.rename(tmp, final)
        except OSError:  # another process stored it meanwhile (or a stale one is there: load checks it)
            pass
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


def load(key: str, chunks: list[list[Tensor]]) -> list[Tape] | None:
    """The stored tape of ``key`` (:func:`store`) for each chunk (its loop tensors, in
    describe's order), or None where none is stored. Raises ReplayError (or OSError) where the
    stored one is of another format or does not fit the chunks."""
    from .package import _open_library

    d = tape_dir(key)
    if not (d / "tape.json").exists():
        return None
    data = json.loads((d / "tape.json").read_text())
    if data.get("format") != TAPE_FORMAT:
        raise ReplayError(f"the stored tape is of format {data.get('format')}, not {TAPE_FORMAT}")
    libs = [_open_library(d / f"k{i}.so") for i in range(data["files"])]
    fns = [ctypes.cast(libs[f].kernel, ctypes.c_void_p).value for f in data["file_of"]]
    if any(g >= len(t) for t in chunks for g, _ in data["consts"]):
        raise ReplayError("the stored tape reads loop tensors the chunks do not have")
    return [Tape.restored(data, tensors, fns) for tensors in chunks]


def remove(key: str) -> None:
    """Remove the tape kept under ``key`` (if any)."""
    shutil.rmtree(tape_dir(key), ignore_errors=True)


def _dtype(name: str) -> torch.dtype:
    dt = getattr(torch, name.removeprefix("torch."), None)
    if not isinstance(dt, torch.dtype):
        raise ReplayError(f"the stored tape names no dtype {name!r}")
    return dt


class Buffers:
    """A tape's allocations, each as a ring of copies (sizes ``rings``: iteration i writes copy
    i mod its size), one set of rings per replay running at once: the chunks a thread runs in
    turn take the set it left (still in its cache), and a batch of many chunks holds as many
    as threads run them, not one a chunk."""

    def __init__(self, allocs: list, rings: list[int]):
        self.allocs, self.rings, self._free, self._lock = allocs, list(rings), [], threading.Lock()

    def acquire(self) -> list:
        """Per allocation, its ring of buffers."""
        with self._lock:
            if self._free:
                return self._free.pop()
        return [[torch.empty_strided(sz, st, dtype=dt) for _ in range(r)] for (sz, st, dt), r in zip(self.allocs,
                                                                                                      self.rings)]

    def release(self, bufs: list) -> None:
        with self._lock:
            self._free.append(bufs)


class Replay:
    """One chunk's replay of a Tape, its buffers from ``buffers`` (a Buffers of the same
    allocations; default: its own). ``replay(args)`` runs the block of the chunk's block
    arguments (ScanBlock._chunk_args; as many iterations as its steps ``ks`` have rows) and
    returns what the compiled scan returns."""

    def __init__(self, tape: Tape, buffers: Buffers | None = None):
        # Each allocation a ring of copies (rings): a carried output lies where the iteration
        # wrote it until the iterations that read it are done, and nothing is copied to pass
        # it on; a buffer of one iteration only is one copy.
        chains = passed_on(tape.out_slots)
        self.rings = rings(len(tape.allocs), chains)
        self.passed = max((d for _, d in chains), default=0)
        self.period = math.lcm(*self.rings) if self.rings else 1
        if buffers is not None and (buffers.allocs, buffers.rings) != (tape.allocs, self.rings):
            raise ReplayError("the chunks' programs allocate differently")
        self.tape, self.buffers = tape, buffers if buffers is not None else Buffers(tape.allocs, self.rings)
        slots = tape.slots + tape.sig_slots

        def cols(kind: str) -> tuple[np.ndarray, np.ndarray, list[int]]:
            js = [j for j, s in enumerate(slots) if s.kind == kind]
            return (np.array(js, dtype=np.intp), np.array([slots[j].offset for j in js], dtype=np.int64),
                    [slots[j].index for j in js])

        self._slots = slots
        self._ks, self._rows, self._fixed, self._inputs = cols("ks"), cols("rows"), cols("fixed"), cols("input")
        self._by_bufs: dict[int, _Pointers] = {}  # id(Buffers.acquire's rings) -> _pointers
        self._fns = np.array(tape.fns, dtype=np.uint64)
        self._arity = np.array(tape.arity, dtype=np.int64)
        self._tramps = np.array([trampoline(n) for n in tape.arity], dtype=np.uint64)
        self._nbytes = np.array([nb for _, _, nb in tape.sig_like], dtype=np.int64)
        self.runs = 0  # blocks this replay ran (what a test reads to see that it ran)

    def source(self, j: int, i: int) -> Source:
        """Where carried input j of iteration i lies: the carried output j of iteration i - 1,
        followed back through the outputs that pass an input on (iteration 0: the block's)."""
        outs, extra = self.tape.out_slots, 0
        while i > 0:
            o = outs[j]
            if o.kind == "buffer":
                return Source((i - 1) % self.rings[o.index], o.index, o.offset + extra)
            j, i, extra = o.index, i - 1, extra + o.offset
        return Source(None, j, extra)

    def _pointers(self, bufs: list) -> "_Pointers":
        """The pointer tables of these rings (made once per rings: Buffers hands the same ones
        out again)."""
        got = self._by_bufs.get(id(bufs))
        if got is not None:
            return got
        tape, slots, R, first = self.tape, self._slots, self.period, self.passed + 1
        p = np.zeros((R, len(slots)), dtype=np.int64)
        for j, s in enumerate(slots):
            for r in range(R):
                if s.kind == "buffer":
                    p[r, j] = bufs[s.index][r % self.rings[s.index]].data_ptr() + s.offset
                elif s.kind == "input":  # a carried output of an iteration before
                    src = self.source(s.index, r + R * first)  # (any i = r mod R past the first)
                    p[r, j] = bufs[src.index][src.copy].data_ptr() + src.offset + s.offset
                elif s.kind == "const":
                    p[r, j] = tape.consts[s.index].data_ptr() + s.offset
        # The first iterations, whose carried inputs may be the block's own: those from the
        # rings are fixed, those from the block are (iteration, column, input, offset).
        head, block = p[np.arange(first) % R], []
        js, offs, idx = self._inputs
        for i in range(first):
            for j, off, c in zip(js, offs, idx):
                src = self.source(c, i)
                if src.copy is None:
                    block.append((i, j, src.index, src.offset + int(off)))
                else:
                    head[i, j] = bufs[src.index][src.copy].data_ptr() + src.offset + int(off)
        cols = np.array(block, dtype=np.int64).reshape(-1, 4).T
        # where a block's last iteration i leaves the carried outputs, by i + 1 mod period
        # (for i + 1 > passed; a shorter block's are found as it ends)
        outs = [self._carried(bufs, (), r + R * first) for r in range(R)]
        self._by_bufs[id(bufs)] = got = _Pointers(p, head, cols, outs)
        return got

    def _carried(self, bufs: list, inputs: tuple, its: int) -> list[Tensor]:
        """The carried outputs of a block of ``its`` iterations, where they lie (views)."""
        views = []
        for j, (sz, st, dt) in enumerate(self.tape.out_like):
            src = self.source(j, its)
            buf = inputs[src.index] if src.copy is None else bufs[src.index][src.copy]
            views.append(_at(buf, src.offset, sz, st, dt))
        return views

    def __call__(self, args: tuple):
        tape = self.tape
        if any(c._version != v for c, v in zip(tape.consts, tape.const_versions)):
            raise ReplayError("a tensor of the loop changed in place since the replay was recorded")
        state_t, comp_t, fixed_t, ks, rows = args
        inputs = (*state_t, *comp_t)
        its = ks.shape[0]
        it = np.arange(its, dtype=np.int64)
        bufs = self.buffers.acquire()
        try:
            ptr = self._pointers(bufs)
            table = ptr.steady[it % self.period]  # (its, n), a new array
            m = min(its, self.passed + 1)  # the first iterations read the block's carried inputs, or may
            table[:m] = ptr.head[:m]
            i, j, c, off = ptr.block
            if len(i):
                at = np.array([t.data_ptr() for t in inputs], dtype=np.int64)
                keep = i < m
                table[i[keep], j[keep]] = at[c[keep]] + off[keep]
            for (js, offs, _), t in ((self._ks, ks), (self._rows, rows)):  # one row of the block's an iteration
                if len(js):
                    table[:, js] = t.data_ptr() + offs + it[:, None] * (t.stride(0) * t.element_size())
            js, offs, idx = self._fixed
            if len(js):
                table[:, js] = np.array([fixed_t[i].data_ptr() for i in idx], dtype=np.int64) + offs
            ys = [torch.empty((its, *sz[1:]), dtype=dt) for sz, dt, _ in tape.sig_like]
            dst = np.array([y.data_ptr() for y in ys], dtype=np.uint64)
            library().rnnctl_replay_run(self._fns.ctypes.data, self._tramps.ctypes.data, self._arity.ctypes.data,
                                        len(self._fns),
                                        table.ctypes.data, its, table.shape[1], len(ys), self._nbytes.ctypes.data,
                                        dst.ctypes.data)
            last = ptr.outs[its % self.period] if its > self.passed else self._carried(bufs, inputs, its)
            carried = [t.clone() for t in last]
        finally:
            self.buffers.release(bufs)
        self.runs += 1
        n = tape.n_state
        return (tuple(carried[:n]), tuple(carried[n:])), tuple(ys)


class _Pointers(NamedTuple):
    """A Replay's pointer tables for one set of rings: ``steady`` (period, n), an iteration's
    pointers past the first passed + 1 by its number mod period; ``head``, the first passed + 1
    iterations' with their carried inputs from the rings; ``block``, the (iteration, column,
    input, byte offset) rows whose carried input is the block's own (4, m); ``outs``, the
    carried outputs after a block's last iteration by the block's length mod period."""

    steady: np.ndarray
    head: np.ndarray
    block: np.ndarray
    outs: list


def _at(buf: Tensor, offset: int, size, stride, dtype) -> Tensor:
    """The tensor of ``size``, ``stride`` and ``dtype`` at ``offset`` bytes into buffer ``buf``."""
    start = buf.storage_offset() * buf.element_size() + offset
    out = torch.empty(0, dtype=dtype)
    return out.set_(buf.untyped_storage(), start // out.element_size(), size, stride)
