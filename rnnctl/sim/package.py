"""The scan's compiled program built once by AOTInductor and kept on disk, keyed by what it was traced from.

Opt-in (issue 18; ``simulate(compile="scan", scan_package=True)``, ``sim.scan_package=true``).
A warm ``torch.compile`` of the scan still imports torch's compile stack and has dynamo trace
the step again in every process (docs/speed.md, "The warm compile's floor"); a program built
once by ``torch._inductor.aoti_compile_and_package`` is loaded without dynamo's trace. ScanBlock
(rnnctl.sim.scan) asks :class:`ScanPackage` for its program at its first call: loaded from
:func:`package_dir` where one of the same key is there, else exported (``torch.export``,
strict), packaged, and its shared library stored there (``scan-<key>.so``, with
``scan-<key>.txt``, the description it was keyed by). :class:`Program` calls it.

The package traces the loops the compiled scan traces (rnnctl.sim.scan.HAND_SCAN: the robot's
terms, the solve and the network's sensitivity nest by rnnctl's hand-written kernels), and its
C++ calls those kernels' ops through their C shims in calls.cpp
(rnnctl.sim.handwritten.AOTI_SHIMS, inductor's aot_inductor.custom_ops_to_c_shims), which
calls.cpp's library, loaded with RTLD_GLOBAL before a package is opened, supplies: AOTInductor
would otherwise call a custom op through torch's proxy executor, which :class:`Program`, not
being torch's loader, does not make.

What a program must be keyed by is everything its trace baked in except the tensors' values:
the loop's tensors are inputs of the program, not constants (one input per distinct tensor,
none that is already an argument of the block), so one program serves any values of a
configuration and every chunk of a batch. :func:`describe` walks the objects the scan body
reads (the loop, the compensator's constants) and writes down each Python value met (exactly:
floats by repr), each tensor's shape, strides, dtype, device and which tensors share storage,
each function's code, and the class of each object (with the code of its methods where the
class is not rnnctl's or torch's, or is one of rnnctl's layers above the loop); with them go the
block's own arguments, the block length, unroll and signals, rnnctl's source under the loop
(not the app's or its reports': :func:`digest_of_source`) and plain module-level values, torch's version, its
default dtype, thread count and inductor options, the CPU's vector instruction set and the
Python version. A class may name attributes a trace never reads (caches) in ``__untraced__``;
they are passed over. An object it does not know how to describe (anything but Python values,
containers, tensors, functions and instances of classes with a ``__dict__`` or slots), or a
tensor inside a tuple (which the program could not be handed), makes the configuration
unkeyable: the scan is then compiled by ``torch.compile`` as without packages, after one line
on stderr.

A key that misses something would load a program traced from another configuration; so the
first block of every loaded or new program is also run by the eager scan body, in the traced
forms of rnnctl.ops, on the first chunk (a fraction of a second), and a stored program whose
outputs differ in layout or whose signals leave eager's by more than :data:`AGREE` over the
first :data:`CHECK_STEPS` steps (:func:`check_excess`), or that does not load or takes other inputs,
is reported, removed and built again; a new one that fails so raises, and ScanBlock falls back
to ``torch.compile`` after one line on stderr.
"""
from __future__ import annotations

import ctypes
import enum
import hashlib
import os
import platform
import sys
import tempfile
import threading
import types
import zipfile
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

PACKAGE_FORMAT = 1  # bump when what a package takes or returns changes
# rel, abs: how far a package's first block may be from the eager body's (|a - b| <= abs + rel |b|,
# NaN where eager has NaN). The compiled programs follow eager to about 1e-15 over a block in
# float64 (tests/test_scan.py); a package of another configuration misses by orders more.
AGREE = {torch.float64: (1e-8, 1e-10), torch.float32: (1e-3, 1e-4)}
# The check compares the first CHECK_STEPS steps' signals (and every output's layout): over a
# whole block a chaotic setting (the paper's beta, c beta = 1.6) amplifies the ulps in which a
# compiled program and eager differ past AGREE (docs/speed.md), while a program of another
# configuration misses from its first steps on.
CHECK_STEPS = 10
# Inductor's options for the package: its defaults, the wrapper at -O1. (At -O2, as the torch.compile
# scan builds its own (rnnctl.sim.compiled.BUILD_OPTIONS), GCC 12 crashes on the wrapper's C++ with
# line tables (-g1, inductor's default); without them it builds, 2-4 s longer, and ran no faster
# at B = 1: docs/speed.md. Stack allocation does not build inside the scan's loop, torch 2.13.)
AOTI_OPTIONS: dict = {}
_SIMPLE = (type(None), bool, int, float, complex, str, bytes)
# rnnctl modules whose module-level values are run-time state, not read by a trace (rnnctl.sim.kept:
# its format goes into its own keys, and a replay's key must not depend on whether it is imported)
_STATEFUL_MODULES = ("rnnctl.sim.pool", "rnnctl.sim.package", "rnnctl.sim.strides", "rnnctl.sim.kept")
# and module-level run-time state elsewhere (a library once loaded, the programs of this process)
_STATEFUL_NAMES = ("rnnctl.sim.replay._lib", "rnnctl.sim.scan.SHARED_PROGRAMS", "rnnctl.sim.nest._libs",
                   "rnnctl.sim.handwritten._hook", "rnnctl.sim.rigid._libs", "rnnctl.sim.rigid._sources",
                   "rnnctl.sim.solve._libs", "rnnctl.sim.handwritten._calls_loaded",
                   "rnnctl.sim.threads._last_load")  # (the thread policy's last look at the load)
# rnnctl's layers above the loop, which no step reads (the app, its reports): whether a process
# has imported them must not change a key (a script's run finds the app's package or tape)
_ABOVE_THE_LOOP = ("rnnctl.experiments", "rnnctl.report")
_source_digest: str | None = None
# key -> why: the configurations whose package failed to build or to pass its check in this
# process (rnnctl.sim.scan.ScanBlock goes to torch.compile for them at once, not after another try)
FAILED_BUILDS: dict[str, str] = {}
# inductor options that AOTInductor itself fills in as it builds (torch 2.13: the build's platform
# metadata, into the default dict), so that they differ before and after the first build
_WRITTEN = ("aot_inductor.metadata",)


class Unkeyable(Exception):
    """The objects hold something :func:`describe` cannot write down."""


def package_dir() -> Path:
    """Where packages go: scan-packages/ in rnnctl's cache (rnnctl.sim.pool.cache_dir:
    $RNNCTL_CACHE_DIR, else rnnctl/ in inductor's cache directory)."""
    from .pool import cache_dir

    return cache_dir() / "scan-packages"


def _code_digest(code: types.CodeType) -> str:
    """A function's code by content: its bytecode, constants (nested code included) and names."""
    h = hashlib.sha256(code.co_code)
    for c in code.co_consts:
        h.update((_code_digest(c) if isinstance(c, types.CodeType) else repr(c)).encode())
    h.update(repr((code.co_names, code.co_varnames, code.co_freevars, code.co_name)).encode())
    return h.hexdigest()[:16]


def _covered(module: str) -> bool:
    """Whether the source of ``module`` is in the key already (rnnctl's under the loop:
    :func:`digest_of_source`; torch's by its version)."""
    return module.split(".")[0] in ("rnnctl", "torch", "builtins") and not module.startswith(_ABOVE_THE_LOOP)


def _class_line(cls: type) -> str:
    """A class by name, and for a class whose source rnnctl's digest does not cover (a user's
    own robot or compensator; one of rnnctl's layers above the loop) by the code of its methods."""
    name = f"{cls.__module__}.{cls.__qualname__}"
    if _covered(cls.__module__):
        return name
    parts = []
    for c in cls.__mro__:
        if _covered(c.__module__):
            continue
        for k, v in sorted(vars(c).items()):
            f = getattr(v, "__func__", v)
            if isinstance(f, property):
                f = f.fget
            if isinstance(f, types.FunctionType):
                parts.append(f"{c.__qualname__}.{k}:{_code_digest(f.__code__)}")
            elif not k.startswith("__") and isinstance(v, _SIMPLE):
                parts.append(f"{c.__qualname__}.{k}={v!r}")
    return f"{name}{{{','.join(parts)}}}"


def _slots(cls: type) -> tuple[str, ...]:
    """The slot attributes of cls and its bases (an ABC's empty __slots__ among them)."""
    return tuple(k for c in cls.__mro__ for k in ((c.__dict__.get("__slots__") or ()) if not
                 isinstance(c.__dict__.get("__slots__"), str) else (c.__dict__["__slots__"],))
                 if k not in ("__dict__", "__weakref__"))


def _hook_labels(module: torch.nn.Module) -> dict:
    """A module's hook handles (the keys of its hook dicts, numbered by one counter of torch's
    for the whole process) by their order in the module: h0, h1, ... So a module made later in
    the process, with the same hooks, has the same key."""
    ids = sorted({k for name, d in vars(module).items() if "hook" in name and isinstance(d, dict)
                  for k in d if isinstance(k, int)})
    return {k: f"h{i}" for i, k in enumerate(ids)}


def describe(roots: dict, args: tuple = ()) -> tuple[list[str], list[tuple[Tensor, list]]]:
    """(lines, tensors): a description of everything reachable from ``roots`` (name -> object)
    that a trace of them would bake in, and the distinct tensors met, each with its places
    ``(owner, key, is_attribute)``, in the order met. ``args``: tensors that are the block's
    own arguments, described by position and not listed. Raises Unkeyable."""
    lines: list[str] = []
    groups: dict[int, tuple[Tensor, list]] = {}
    visited: dict[int, int] = {}  # id -> its line, for objects met again (shared parts)
    keep: list = []  # what the walk met, alive until it ends (ids stay unique)
    storages: dict[int, int] = {}
    args_at = {id(t): i for i, t in enumerate(args)}

    def storage(t: Tensor) -> int:
        return storages.setdefault(t.untyped_storage().data_ptr(), len(storages))

    for t in args:
        storage(t)

    def tensor(t: Tensor, path: str, place) -> None:
        if id(t) in args_at:
            lines.append(f"{path}=arg{args_at[id(t)]}")
            return
        if id(t) in groups:
            groups[id(t)][1].append(place)
            lines.append(f"{path}=tensor#{list(groups).index(id(t))}")
            return
        if t.requires_grad or t.is_sparse or t.layout != torch.strided:
            raise Unkeyable(f"{path}: a tensor that requires grad or is not strided")
        groups[id(t)] = (t, [place])
        lines.append(f"{path}=T{tuple(t.shape)}{t.stride()}+{t.storage_offset()}:{t.dtype}:{t.device}:s{storage(t)}")

    def value(o, path: str, owner=None, key=None, attr: bool = False, labels: dict | None = None) -> None:
        if isinstance(o, Tensor):
            if owner is None:
                raise Unkeyable(f"{path}: a tensor inside a tuple or set (the package could not be handed it)")
            tensor(o, path, (owner, key, attr))
            return
        if isinstance(o, _SIMPLE) or isinstance(o, (torch.dtype, torch.device, torch.Size, enum.Enum)):
            lines.append(f"{path}={type(o).__name__}:{o!r}")
            return
        if id(o) in visited:
            lines.append(f"{path}=same:{visited[id(o)]}")
            return
        visited[id(o)] = len(lines)
        keep.append(o)
        if isinstance(o, (list, dict)):
            items = list(enumerate(o)) if isinstance(o, list) else list(o.items())
            lines.append(f"{path}={type(o).__name__}[{len(items)}]")
            for k, x in items:
                if not isinstance(k, _SIMPLE):
                    raise Unkeyable(f"{path}: a dict key of type {type(k).__name__}")
                value(x, f"{path}[{labels[k] if labels and k in labels else repr(k)}]", o, k, False)
        elif isinstance(o, tuple):
            lines.append(f"{path}={type(o).__name__}({len(o)})")
            for i, x in enumerate(o):
                value(x, f"{path}({i})")
        elif isinstance(o, (set, frozenset)):
            if not all(isinstance(x, _SIMPLE) for x in o):
                raise Unkeyable(f"{path}: a set of other than plain values")
            lines.append(f"{path}={type(o).__name__}{sorted(map(repr, o))}")
        elif isinstance(o, np.ndarray):
            lines.append(f"{path}=ndarray{o.shape}:{o.dtype}:{hashlib.sha256(np.ascontiguousarray(o).tobytes()).hexdigest()[:16]}")
        elif isinstance(o, types.MethodType):
            lines.append(f"{path}=method")
            value(o.__self__, f"{path}.__self__")
            value(o.__func__, f"{path}.__func__")
        elif isinstance(o, types.FunctionType):
            lines.append(f"{path}=function:{o.__module__}.{o.__qualname__}:{_code_digest(o.__code__)}")
            value(o.__defaults__, f"{path}.__defaults__")
            value(o.__kwdefaults__ and dict(o.__kwdefaults__), f"{path}.__kwdefaults__")
            for name, cell in zip(o.__code__.co_freevars, o.__closure__ or ()):
                value(cell.cell_contents, f"{path}.<{name}>")
        elif isinstance(o, (types.BuiltinFunctionType, types.BuiltinMethodType)) or type(o).__module__.startswith("torch._ops"):
            lines.append(f"{path}=builtin:{getattr(o, '__module__', None)}.{getattr(o, '__qualname__', repr(o))}")
        elif isinstance(o, type):
            lines.append(f"{path}=class:{_class_line(o)}")
        elif hasattr(o, "__dict__") or _slots(type(o)):
            lines.append(f"{path}=object:{_class_line(type(o))}")
            skip = getattr(type(o), "__untraced__", ())  # a class's caches, which a trace does not read
            names = [*getattr(o, "__dict__", {}), *(k for k in _slots(type(o)) if hasattr(o, k))]
            labels = _hook_labels(o) if isinstance(o, torch.nn.Module) else None
            for k in (k for k in names if k not in skip):
                value(getattr(o, k) if k in _slots(type(o)) else vars(o)[k], f"{path}.{k}", o, k, True,
                      labels if k.endswith(("_hooks", "_with_kwargs", "_always_called")) else None)
        else:
            raise Unkeyable(f"{path}: a {type(o).__module__}.{type(o).__qualname__}")

    for name, o in roots.items():
        value(o, name)
    return lines, list(groups.values())


def source_digest() -> str:
    """rnnctl's source under the loop (:func:`digest_of_source` of the installed package)."""
    global _source_digest
    if _source_digest is None:
        _source_digest = digest_of_source(Path(__file__).resolve().parents[1])
    return _source_digest


def digest_of_source(root: Path) -> str:
    """The digest of every .py and .cpp under the package directory ``root`` (by relative path
    and content), less the layers above the loop (_ABOVE_THE_LOOP: the app and its reports,
    which no step reads; an object of theirs that a step does read, a function passed in, is
    keyed by its code where it is described): a change to a plot keeps the kept programs."""
    above = [Path(*m.split(".")[1:]) for m in _ABOVE_THE_LOOP]
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if p.suffix not in (".py", ".cpp") or "__pycache__" in p.parts:
            continue
        if any(rel.with_suffix("") == a or a in rel.parents for a in above):
            continue
        h.update(str(rel).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def module_values() -> list[str]:
    """rnnctl's plain module-level values as they are now (a test or a user may have changed
    one since import: SCAN_POOL, a constant a step reads, ...)."""
    out = []
    # copies taken at once (dict.copy holds the GIL): a background build thread (the pool's,
    # the replay's loop) may import a module meanwhile, and a dict that changes size under an
    # iteration raises, which would leave the configuration unkeyed and its tape unkept
    modules = sys.modules.copy()
    for name in sorted(m for m in modules if m == "rnnctl" or m.startswith("rnnctl.")):
        if name in _STATEFUL_MODULES or modules[name] is None or name.startswith(_ABOVE_THE_LOOP):
            continue
        for k, v in sorted(vars(modules[name]).copy().items()):
            if k.startswith("__") or f"{name}.{k}" in _STATEFUL_NAMES:
                continue
            if isinstance(v, _SIMPLE) or (isinstance(v, (tuple, frozenset)) and all(isinstance(x, _SIMPLE) for x in v)):
                out.append(f"{name}.{k}={v!r}")
            elif isinstance(v, dict) and all(isinstance(x, _SIMPLE) for x in (*v, *v.values())):
                out.append(f"{name}.{k}={sorted(v.items(), key=repr)!r}")
    return out


def inductor_overrides() -> list:
    """Inductor's options that differ from its defaults (less those it writes itself as it
    builds, _WRITTEN), sorted; [] where inductor is not imported (nothing can have set one but
    the TORCHINDUCTOR_ variables, which environment() lists). So a key holds inductor's options
    without importing inductor (a replay from a kept tape needs nothing else of it)."""
    if "torch._inductor.config" not in sys.modules:
        return []
    import torch._inductor.config as inductor_config

    items = inductor_config.save_config_portable()
    entries = getattr(inductor_config, "_config", None)  # (torch's ConfigModule: each option's default)
    if not isinstance(entries, dict):  # (another torch: all of them)
        return sorted(((k, v) for k, v in items.items() if k not in _WRITTEN), key=repr)
    # by value: torch itself sets some to their defaults as it compiles (deterministic=False),
    # which its own _is_default counts as set
    return sorted(((k, v) for k, v in items.items() if k not in _WRITTEN and
                   (k not in entries or v != getattr(entries[k], "default", object()))), key=repr)


def environment() -> list[str]:
    """What a package depends on beyond the objects traced: torch and its settings, the CPU."""
    return [f"format={PACKAGE_FORMAT}", f"rnnctl={source_digest()}", f"torch={torch.__version__}",
            f"python={sys.version_info[:2]}", f"machine={platform.machine()}",
            f"cpu={torch.backends.cpu.get_cpu_capability()}", f"default_dtype={torch.get_default_dtype()}",
            f"threads={torch.get_num_threads()}", f"grad={torch.is_grad_enabled()}",
            f"deterministic={torch.are_deterministic_algorithms_enabled()}",
            f"matmul={torch.get_float32_matmul_precision()}",
            f"inductor_overrides={inductor_overrides()!r}",
            f"aoti_options={sorted(AOTI_OPTIONS.items(), key=repr)!r}",  # this module's values are not in module_values()
            *(f"env {k}={v}" for k, v in sorted(os.environ.items()) if k.startswith(("TORCHINDUCTOR_", "ATEN_CPU"))),
            *module_values()]


def digest(lines: list[str]) -> str:
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()[:32]


def agree(got, want) -> float | None:
    """None where every floating-point output is within AGREE of eager's (and every other
    output equal), else the largest excess found (how far past the tolerance)."""
    worst = 0.0
    for a, b in zip(torch.utils._pytree.tree_leaves(got), torch.utils._pytree.tree_leaves(want)):
        if a.shape != b.shape or a.dtype != b.dtype:
            return float("inf")
        if not b.is_floating_point():
            if not torch.equal(a, b):
                return float("inf")
            continue
        rel, abs_ = AGREE.get(b.dtype, AGREE[torch.float32])
        nan = torch.isnan(b)
        if not torch.equal(nan, torch.isnan(a)):
            return float("inf")
        err = ((a - b).abs() - (abs_ + rel * b.abs())).masked_fill(nan, 0.0)
        err = err.masked_fill(torch.isinf(b) & (a == b), 0.0)
        worst = max(worst, float(err.max()) if err.numel() else 0.0)
    return None if worst <= 0 else worst


def check_excess(got, want, steps: int | None = None) -> float | None:
    """How far a block's outputs ``((state, carried), signals)`` miss the eager body's
    (:func:`agree` of the signals of the first ``steps`` steps, default CHECK_STEPS; the
    signals are stacked by iteration, (K / unroll, unroll, ...)); ``want`` may be a shorter run
    from the same start, of at least those steps (whose state then differs: only its layout is
    compared, as for a whole block). inf where any output's layout differs (the signals' but
    for their number of iterations); None where they agree."""
    steps = CHECK_STEPS if steps is None else steps
    (gs, gy), (ws, wy) = ((torch.utils._pytree.tree_leaves(out[0]), list(out[1])) for out in (got, want))
    if [(t.shape, t.dtype) for t in gs] != [(t.shape, t.dtype) for t in ws] or \
            [(y.shape[1:], y.dtype) for y in gy] != [(y.shape[1:], y.dtype) for y in wy]:
        return float("inf")
    return agree(*([y.flatten(0, 1)[:steps] for y in ys] for ys in (gy, wy)))


def put(places: list, values) -> None:
    """Each group's tensor into its places (the loop's objects, dataclasses frozen or not)."""
    for (_, where), v in zip(places, values):
        for owner, key, attr in where:
            if attr:
                object.__setattr__(owner, key, v)
            else:
                owner[key] = v


def loop_block(run, loop, consts, places: list, tensors: tuple) -> torch.nn.Module:
    """The module a package is exported from: ``run(loop, consts, *block_args)`` (a ScanBlock's
    traced function) with the loop's tensors as one more argument, put into the loop's objects
    (their ``places``, from :func:`describe`) for the call, and ``tensors`` put back after it.
    Read through the loop's objects, dynamo would lift them as constants, which AOTInductor's
    lowering of the scan fails on (torch 2.13); as inputs, one package serves any of their
    values. (What it reads stays in its closure, not on the module: a torch module among them
    would otherwise become a submodule of the export.)"""

    class Block(torch.nn.Module):
        def forward(self, state_t, comp_t, fixed_t, ks, rows, loop_t):
            put(places, loop_t)
            out = run(loop, consts, state_t, comp_t, fixed_t, ks, rows)
            put(places, tensors)
            return out

    return Block()


class Configuration(NamedTuple):
    """A block configuration's key (None where it has none: ``why`` says why), the lines it
    is the digest of, and per chunk the loop's distinct tensors with their places (describe's)."""

    key: str | None
    why: str | None
    lines: list[str]
    places: list[list]


def keyed(make, what: str) -> Configuration | None:
    """``make()`` (a :func:`configuration`), or None after one line on stderr where it raises
    for a reason describe did not foresee: ``what`` (the tape, the compiled scan, the compiled
    step, as the caller names it) is then not kept on disk, as for an unkeyable loop."""
    try:
        return make()
    except Exception as exc:
        from .compiled import first_line, warn

        warn(f"{what} is not kept on disk (its configuration could not be keyed: {type(exc).__name__}: "
             f"{first_line(exc)})")
        return None


def configuration(parts: list, settings: list[str]) -> Configuration:
    """The key of a block's configuration, from ``(loop, consts, args)`` per chunk (args: the
    chunk's block arguments) and the block's own ``settings`` lines: describe's lines of every
    chunk (which must agree: one program serves them all), the arguments' layouts, and the
    environment."""
    described, per_chunk = [], []
    try:
        for sub, consts, args in parts:
            flat = tuple(torch.utils._pytree.tree_leaves(args))
            lines, places = describe({"loop": sub, "consts": consts}, flat)
            lines += [f"args={[(tuple(t.shape), t.stride(), str(t.dtype), str(t.device)) for t in flat]}"]
            described.append(lines)
            per_chunk.append(places)
    except Unkeyable as exc:
        return Configuration(None, f"cannot key the configuration ({exc})", [], per_chunk)
    if any(d != described[0] for d in described[1:]):
        return Configuration(None, "the chunks differ in structure", [], per_chunk)
    lines = settings + described[0] + environment()
    return Configuration(digest(lines), None, lines, per_chunk)


class ScanPackage:
    """The package of one ScanBlock configuration: ``ScanPackage(run, run_eager, parts, settings, outputs)``.

    run: the block's traced function ``run(loop, consts, state_t, comp_t, fixed_t, ks, rows)``;
    run_eager: the same without the scan (the check's reference: an eager scan compiles its body);
    parts: ``(loop, consts, args)`` per chunk, args the chunk's first block's arguments (not
    kept: :meth:`program` is handed chunk 0's);
    settings: lines of the block's own settings (block, unroll, signals); outputs: the block's
    state tensors, carried compensator tensors and signals (its outputs' structure, with
    which :class:`Program` regroups them); workers: threads that may call the program at once.
    ``key`` is None
    (``why`` says why) where the configuration cannot be keyed or the chunks differ in
    structure; else :meth:`program` loads or builds the package, and :meth:`current` gives a
    chunk's loop tensors, the package's last argument.
    """

    def __init__(self, run, run_eager, parts: list, settings: list[str], outputs: tuple[int, int, int],
                 workers: int = 1, kernels=None):
        self.run, self.run_eager, self.workers = run, run_eager, workers
        # kernels: where the loops call rnnctl's hand-written kernels (rnnctl.sim.handwritten.CALL_OPS),
        # what readies them before the package is opened; the build then has inductor call their
        # C shims (aot_inductor.custom_ops_to_c_shims), not torch's proxy executor, which the
        # ctypes loader (Program) does not make
        self.kernels = kernels
        self.outputs = outputs
        self.loaded = self.built = False
        conf = configuration(parts, settings)
        self.key, self.why, self.lines, self.places = conf.key, conf.why, conf.lines, conf.places
        if self.key is not None:
            self.path = package_dir() / f"scan-{self.key}.so"

    def program(self, sub, consts, args, on_build=None) -> tuple:
        """(program, first chunk's outputs): the package, loaded or built, and checked on chunk
        0's first block (``args``) against the eager body; raises RuntimeError where it fails.
        on_build: called as a build starts (none where the stored package is loaded)."""
        if self.path.exists():
            self._kernels_ready()  # (raises where they cannot be built: the stored package is not to blame)
            try:
                prog = self._load()
                out, excess = self._check(prog, sub, consts, args)
                problem = None if excess is None else f"missed the eager scan by {excess:.3g} past its tolerance"
            except (OSError, RuntimeError) as exc:  # another program's inputs or outputs, a broken file
                problem = f"failed ({exc})"
            if problem is None:
                self.loaded = True
                return prog, out
            from .compiled import warn

            warn(f"sim.scan_package: the stored package {self.path.name} {problem} (a configuration its key does not "
                 f"cover?); removing it and building it again")
            self.path.unlink(missing_ok=True)
        if on_build is not None:
            on_build()
        self._build(sub, consts, args)
        self._kernels_ready()  # (after the build, which their libraries' builds overlap)
        prog = self._load()
        out, excess = self._check(prog, sub, consts, args)
        if excess is not None:
            self.path.unlink(missing_ok=True)
            raise RuntimeError(f"the new package missed the eager scan by {excess:.3g} past its tolerance")
        self.built = True
        return prog, out

    def current(self, i: int) -> tuple[Tensor, ...]:
        """Chunk i's loop tensors as its objects hold them now (read where the walk found each)."""
        return tuple(getattr(o, k) if attr else o[k] for _, ((o, k, attr), *_) in self.places[i])

    def _kernels_ready(self) -> None:
        """The hand-written kernels readied (``kernels``), where the loops call them."""
        if self.kernels is not None:
            self.kernels()

    def _load(self) -> "Program":
        return Program(self.path, self.outputs, max(1, self.workers))

    def _check(self, prog, sub, consts, args):
        from .. import ops

        with torch.no_grad(), ops.traced_forms():
            want = self.run_eager(sub, consts, *args)
            got = prog(*args, self.current(0))
        return got, check_excess(got, want)

    def _build(self, sub, consts, args) -> None:
        from .compiled import parallel_object_builds

        places, tensors = self.places[0], self.current(0)
        try:
            exported = torch.export.export(loop_block(self.run, sub, consts, places, tensors), (*args, tensors),
                                           strict=True)
        finally:
            put(places, tensors)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=self.path.parent) as tmp:  # built aside, then moved: no half files
            pt2, so, about = Path(tmp) / "scan.pt2", Path(tmp) / self.path.name, Path(tmp) / "about.txt"
            # (a copy: torch 2.13 writes its own options into the dict it is given, and the key holds them)
            configs = dict(AOTI_OPTIONS)
            if self.kernels is not None:
                from .handwritten import aoti_shims

                configs["aot_inductor.custom_ops_to_c_shims"] = aoti_shims()
            with parallel_object_builds():
                torch._inductor.aoti_compile_and_package(exported, package_path=str(pt2), inductor_configs=configs)
            with zipfile.ZipFile(pt2) as z:  # the program is the package's one shared library
                libs = [n for n in z.namelist() if n.endswith(".so")]
                if len(libs) != 1:
                    raise RuntimeError(f"the package holds {len(libs)} shared libraries, not one")
                so.write_bytes(z.read(libs[0]))
            about.write_text("\n".join(self.lines) + "\n")  # what it was built from, for a person
            os.replace(about, self.path.with_suffix(".txt"))
            os.replace(so, self.path)


_capsule_pointer = ctypes.pythonapi.PyCapsule_GetPointer
_capsule_pointer.restype, _capsule_pointer.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
_new_capsule = ctypes.pythonapi.PyCapsule_New
_new_capsule.restype, _new_capsule.argtypes = ctypes.py_object, [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_void_p]
_open_lock = threading.Lock()
_opened: dict[str, int] = {}  # path -> the inode of the file this process opened there (under _open_lock)


def _open_library(path: Path) -> ctypes.CDLL:
    """dlopen the file at path, also where another file was at that path when this process
    opened it (a package removed and built again): dlopen would hand back the library it has
    by that name, so the new file is opened through a link of a name of its own."""
    with _open_lock:
        inode = os.stat(path).st_ino
        if _opened.setdefault(str(path), inode) != inode:
            fresh = Path(tempfile.mkdtemp(prefix="rnnctl-package-")) / f"{inode}-{path.name}"
            try:
                os.link(path, fresh)
            except OSError:  # another file system: a copy
                fresh.write_bytes(path.read_bytes())
            path = fresh
        return ctypes.CDLL(str(path))


class Program:
    """A package's program, called through AOTInductor's C interface by ctypes.

    ``Program(path, (n_state, n_comp, n_sig), runners)(state_t, comp_t, fixed_t, ks, rows, loop_t)``
    returns what the block's traced function returns, ``((state, comp), signals)``. Not
    torch's own loader (``torch._inductor.aoti_load_package``): its Python binding holds the
    GIL through a call, so that threads taking chunks ran one at a time; ctypes lets go of it
    for the call, as inductor's own compiled programs do. ``runners``: model instances, so that
    that many threads may run at once.
    """

    def __init__(self, path: Path, outputs: tuple[int, int, int], runners: int = 1):
        self.outputs, self._lib = outputs, _open_library(path)
        self._handle = ctypes.c_void_p()
        with _open_lock:
            self._call("AOTInductorModelContainerCreateWithDevice", ctypes.byref(self._handle),
                       ctypes.c_size_t(runners), b"cpu", None)
        n_in, n_out = ctypes.c_size_t(), ctypes.c_size_t()
        self._call("AOTInductorModelContainerGetNumInputs", self._handle, ctypes.byref(n_in))
        self._call("AOTInductorModelContainerGetNumOutputs", self._handle, ctypes.byref(n_out))
        self.n_in, self.n_out = n_in.value, n_out.value
        if self.n_out != sum(outputs):
            raise RuntimeError(f"the program returns {self.n_out} tensors, the block {sum(outputs)}")
        self._run = self._lib.AOTInductorModelContainerRun
        self._run.restype = ctypes.c_int32

    def _call(self, name: str, *args) -> None:
        fn = getattr(self._lib, name)
        fn.restype = ctypes.c_int32
        if fn(*args) != 0:
            raise RuntimeError(f"AOTInductor's {name} failed")

    def __call__(self, state_t, comp_t, fixed_t, ks, rows, loop_t):
        flat = [*state_t, *comp_t, *fixed_t, ks, rows, *loop_t]
        if len(flat) != self.n_in:
            raise RuntimeError(f"the program takes {self.n_in} tensors, got {len(flat)}")
        # new handles to the inputs, which the call takes over; the outputs' handles are ours
        ins = (ctypes.c_void_p * len(flat))(*(_capsule_pointer(c, None) for c in
                                               torch._C._aoti.unsafe_alloc_void_ptrs_from_tensors(flat)))
        outs = (ctypes.c_void_p * self.n_out)()
        if self._run(self._handle, ins, ctypes.c_size_t(len(flat)), outs, ctypes.c_size_t(self.n_out), None, None):
            from .handwritten import last_call_error

            why = last_call_error()  # (a hand-written kernel's check, where one failed on this thread)
            raise RuntimeError("AOTInductor's AOTInductorModelContainerRun failed" + (f": {why}" if why else ""))
        got = torch._C._aoti.alloc_tensors_by_stealing_from_void_ptrs([_new_capsule(p, None, None) for p in outs])
        a, b, _ = self.outputs
        return (tuple(got[:a]), tuple(got[a:a + b])), tuple(got[a + b:])

    def __del__(self):
        handle = getattr(self, "_handle", None)
        if handle:
            try:
                self._lib.AOTInductorModelContainerDelete(handle)
            except Exception:  # (at interpreter exit, ctypes may be gone already)
                pass
