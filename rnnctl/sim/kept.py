"""torch.compile's program of the scan kept on disk, so that a later process loads it untraced.

The compiled scan (rnnctl.sim.scan, where the replay does not run: ``sim.scan_replay=false``,
or a step the replay refuses) spends a warm compile mostly in dynamo tracing the scan's body
again: inductor's cache spares the compile of the graph, not the trace that finds the graph
(docs/speed.md, "The warm compile's floor"). torch's ahead-of-time path of ``torch.compile``
(``torch.compile(fn).aot_compile(example)``, torch 2.10 and later) keeps both: the traced
function's bytecode and inductor's program, which :func:`store` writes and :func:`load` reads
back without a trace. ScanBlock keys the file by its configuration
(rnnctl.sim.package.configuration, as the replay's tapes and the packages are keyed) and checks
a loaded program's first steps against the eager body's before it trusts it.

Dynamo's guards on the objects a trace met (ID_MATCH, CLOSURE_MATCH, the values of Python
constants, ...) cannot be written to a file; :func:`compile` keeps only the guards that can
(the tensors' shapes, strides and dtypes), so the configuration's key has to stand in for the
rest. Such a program is therefore never shared by key-less means (scan.SHARED_PROGRAMS): only
under its configuration's key (:data:`PROGRAMS`, in this process). Where a call's tensors fail
the guards it kept, :class:`Guarded` hands the call to torch.compile's program instead.
"""
from __future__ import annotations

import os
import tempfile
import threading
from collections import OrderedDict
from pathlib import Path

import torch

KEPT_FORMAT = 1  # bump when what a kept program takes or returns changes


class HeldPrograms(OrderedDict):
    """Compiled programs a process holds by key, at most ``limit``, the least recently taken
    dropped first; ``lock`` (reentrant) for a look-up and what follows it (scan.SHARED_PROGRAMS
    and :data:`PROGRAMS`)."""

    def __init__(self, limit: int):
        super().__init__()
        self.limit, self.lock = limit, threading.RLock()

    def take(self, key):
        """The program held under ``key`` (now the most recently taken), or None."""
        with self.lock:
            program = self.get(key)
            if program is not None:
                self.move_to_end(key)
            return program

    def keep(self, key, program) -> None:
        """Hold ``program`` under ``key``, dropping the least recently taken past ``limit``."""
        with self.lock:
            self[key] = program
            self.move_to_end(key)
            while len(self) > self.limit:
                self.popitem(last=False)


# The kept programs of this process by configuration key (the loaded or compiled ones).
PROGRAMS = HeldPrograms(8)


def available() -> bool:
    """Whether this torch compiles ahead of time and loads such programs (torch 2.10 and later)."""
    if not hasattr(torch.compiler, "load_compiled_function"):
        return False
    try:
        from torch._dynamo import aot_compile  # noqa: F401
    except ImportError:
        return False
    return True


def path_of(key: str) -> Path:
    """Where the program of the configuration ``key`` is kept: scan-programs/ in rnnctl's cache
    (rnnctl.sim.pool.cache_dir, inside inductor's: an empty inductor cache has none)."""
    from .pool import cache_dir

    return cache_dir() / "scan-programs" / f"scan-{key}.bin"


def _serializable_guards(entries) -> list[bool]:
    """The guards a kept program keeps: those dynamo can write to a file (neither on globals nor
    of a kind it cannot serialize, itself or through the guards it derives from)."""
    from torch._dynamo.guards import CheckFunctionManager

    bad = set(CheckFunctionManager.UNSUPPORTED_SERIALIZATION_GUARD_TYPES)
    return [not (g.is_global or g.guard_type in bad or bad & set(g.derived_guard_types or ())) for g in entries]


def compile(fn, options: dict, args: tuple):
    """``fn`` compiled ahead of time for ``args`` (torch.compile with inductor's ``options``,
    fullgraph, static shapes): a program called as ``fn`` is, which checks only its tensors'
    layouts (:func:`_serializable_guards`)."""
    compiled = torch.compile(fn, fullgraph=True, dynamic=False,
                             options={**options, "guard_filter_fn": _serializable_guards})
    return compiled.aot_compile((args, {}))


def store(program, path: Path, lines: list[str]) -> None:
    """Write ``program`` (:func:`compile`'s) to ``path``, with ``path``.txt, the lines it was
    keyed by (for a person). Written aside and renamed: a process never reads half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".new-")
    os.close(fd)
    try:
        program.save_compiled_function(tmp)
        path.with_suffix(".txt").write_text("\n".join(lines) + "\n")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load(path: Path, options: dict):
    """The program kept at ``path`` (:func:`store`), under inductor's ``options`` of its compile:
    loading builds inductor's C++ from the sources the file holds where inductor's cache lacks
    the library, and under other options (the wrapper's optimization level) the build command,
    hence the cache's key, differs, so that each first load would build it again."""
    import torch._inductor.config as inductor_config
    from torch._guards import TracingContext, tracing
    from torch._subclasses.fake_tensor import FakeTensorMode

    # (torch 2.13: reading the guards back makes the sources of modules the body imports, and
    # making one installs a guard into the current trace's context, of which there is none
    # outside a trace; a context of a throwaway fake mode takes those guards, which go unused)
    with open(path, "rb") as f, tracing(TracingContext(FakeTensorMode())), inductor_config.patch(options):
        return torch.compiler.load_compiled_function(f)


def load_checked(path: Path, options: dict, first, label: str, noun: str, redo: str):
    """``(program, first(program))`` for the program kept at ``path`` (:func:`load`), where
    ``first`` runs its first call and checks it (raising where it fails); None where loading or
    that check fails (another torch's file, a broken one, one of a configuration the key
    missed), after one line on stderr ("``label``: the kept ``noun`` ... failed (...); removing
    it and ``redo``"), the file removed."""
    from .compiled import first_line, warn

    try:
        program = load(path, options)
        return program, first(program)
    except Exception as exc:
        warn(f"{label}: the kept {noun} {path.name} failed ({type(exc).__name__}: {first_line(exc)}); "
             f"removing it and {redo}")
        path.unlink(missing_ok=True)
        return None


def compile_and_store(fn, options: dict, args: tuple, path: Path, lines: list[str], label: str, what: str):
    """``(program, how)``: ``fn`` compiled ahead of time (:func:`compile`) and kept at ``path``
    (:func:`store`; how: "stored", or "compiled" where the file could not be written, after one
    line on stderr); ``(None, None)`` where it cannot be compiled so, after one line on stderr
    (torch.compile then meets the same failure, and its caller handles it)."""
    from .compiled import first_line, warn

    try:
        program = compile(fn, options, args)
    except Exception as exc:
        warn(f"{label}: the {what} cannot be kept ({type(exc).__name__}: {first_line(exc)}); compiling it with "
             f"torch.compile")
        return None, None
    try:
        store(program, path, lines)
        return program, "stored"
    except Exception as exc:  # (the run goes on with the program; the next one compiles again)
        warn(f"{label}: the {what} is not kept on disk ({type(exc).__name__}: {first_line(exc)})")
        return program, "compiled"


class Guarded:
    """``Guarded(program, make)(*args)``: a kept ``program`` (:func:`compile`'s or :func:`load`'s)
    that, where a call's tensors fail the guards it kept (a layout it was not compiled for), runs
    that call and the later ones by ``make()``'s program instead (torch.compile's of the same
    function, made at the first such call, after one line on stderr), as the unkept scan would
    have compiled again. Other failures are raised as they are."""

    def __init__(self, program, make):
        self.program, self._make, self.fallback = program, make, None
        self._lock = threading.Lock()

    def __call__(self, *args):
        if self.fallback is None:
            try:
                return self.program(*args)
            except RuntimeError as exc:  # (torch 2.13's words for a failed guard check)
                if "GuardManager check failed" not in str(exc):
                    raise
                with self._lock:
                    if self.fallback is None:
                        from .compiled import warn

                        warn(f"sim.scan: the kept program's guards refused a block ({str(exc).splitlines()[0]}); "
                             f"compiling it with torch.compile")
                        self.fallback = self._make()
        return self.fallback(*args)
