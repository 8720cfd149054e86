"""A pool of small CPU buffers in front of torch's allocator while a compiled scan runs.

At small batches most of a scanned step is allocating and freeing the buffers inductor's
compiled body makes in every step (docs/speed.md: glibc's malloc and free took about half of
the samples at B = 1, the kernel 12-15%). ``pool.cpp`` keeps freed buffers of up to 1 MiB in
lists by size (at most 64 MiB in all) and hands them out again; :func:`pooled_buffers` installs it for the duration of
a block (rnnctl.sim.scan.ScanBlock) and, at its end, gives torch its allocator back and frees
what the pool held. It changes where buffers live, not what is computed: a run with it equals
one without bit for bit (tests/test_scan.py).

The library is built once per torch version and source (a few seconds; the compiler is the one
inductor uses, which the scan needs anyway) into inductor's cache directory (:func:`cache_dir`). If it cannot be
built or loaded, the scan runs with torch's own allocator after one line on stderr.
"""
from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import os
import subprocess
import tempfile
import threading
from pathlib import Path

import torch

SOURCE = Path(__file__).with_name("pool.cpp")
_lock = threading.Lock()  # _depth
_build_lock = threading.Lock()  # _lib, _problem
_lib: ctypes.CDLL | None = None
_problem: str | None = None
_depth = 0  # nested pooled_buffers() contexts (the pool is installed while > 0)


def cache_dir() -> Path:
    """Where the built library goes: $RNNCTL_CACHE_DIR, else rnnctl/ in inductor's cache
    directory (so that an empty inductor cache, a machine's first compile, builds it too)."""
    if os.environ.get("RNNCTL_CACHE_DIR"):
        return Path(os.environ["RNNCTL_CACHE_DIR"])
    return Path(_inductor_cache_dir_utils().cache_dir()) / "rnnctl"


def _inductor_cache_dir_utils(from_file: bool = False):
    """Inductor's module that names its cache directory (torch._inductor.runtime.cache_dir_utils),
    without importing torch._inductor where it is not imported yet: importing any of its
    modules runs the package's __init__, which imports dynamo (a second or two), and a replay
    from a kept tape needs nothing else of inductor. That module has no torch dependencies of its
    own (its own words), so it is loaded from its file (from_file: so in any case);
    tests/test_replay.py checks that the two name the same directory."""
    import sys

    name = "torch._inductor.runtime.cache_dir_utils"
    if not from_file and ("torch._inductor" in sys.modules or name in sys.modules):
        import importlib

        return importlib.import_module(name)
    return _cache_dir_utils_from_file()


@functools.cache
def _cache_dir_utils_from_file():
    """inductor's cache_dir_utils loaded from its file, once a process (its functions read the
    environment each call, so one copy serves)."""
    import importlib.util

    path = Path(torch.__file__).parent / "_inductor" / "runtime" / "cache_dir_utils.py"
    spec = importlib.util.spec_from_file_location("rnnctl._inductor_cache_dir_utils", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def build_library(source: Path, target: Path, with_torch: bool = True, defines: tuple[str, ...] = (),
                  flags: tuple[str, ...] = (), libraries: tuple[str, ...] = ("c10",)) -> None:
    """Build the C++ ``source`` into the shared library ``target`` with inductor's compiler;
    with_torch: against torch's headers and ``libraries`` (c10: the pool; torch_cpu too: ops
    registered with torch's dispatcher), else plain C++ (the replay's loop); defines:
    preprocessor definitions (``NAME=value``); flags: more compiler flags (after -O2, so an -O3
    among them wins)."""
    from torch._inductor.cpp_builder import get_cpp_compiler

    cmd = [get_cpp_compiler(), "-O2", "-std=c++17", "-shared", "-fPIC", *flags, *(f"-D{d}" for d in defines)]
    if with_torch:
        from torch.utils.cpp_extension import include_paths, library_paths

        lib_dir = library_paths()[0]
        cmd += [f"-D_GLIBCXX_USE_CXX11_ABI={int(torch._C._GLIBCXX_USE_CXX11_ABI)}",
                *(f"-I{p}" for p in include_paths()), str(source), f"-L{lib_dir}",
                *(f"-l{name}" for name in libraries), f"-Wl,-rpath,{lib_dir}"]
    else:
        cmd.append(str(source))
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:  # built aside, then moved: no half files
        out = Path(tmp) / target.name
        done = subprocess.run([*cmd, "-o", str(out)], capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"{cmd[0]} failed: {(done.stderr.strip().splitlines() or ['?'])[-1]}")
        os.replace(out, target)


def torch_library(name: str, source: Path, libraries: tuple[str, ...] = ("c10",)) -> Path:
    """``rnnctl_<name>_<digest>.so`` in rnnctl's cache: ``source`` built against torch's headers
    and ``libraries`` (:func:`build_library`) once per source and torch version (the digest of
    both); its path."""
    key = hashlib.sha256(source.read_bytes() + torch.__version__.encode()).hexdigest()[:16]
    target = cache_dir() / f"rnnctl_{name}_{key}.so"
    if not target.exists():
        build_library(source, target, libraries=libraries)
    return target


def library() -> ctypes.CDLL | None:
    """The pool's library (built the first time), or None after one line on stderr saying why."""
    global _lib, _problem
    with _build_lock:
        if _lib is not None or _problem is not None:
            return _lib
        try:
            lib = ctypes.CDLL(str(torch_library("pool", SOURCE)))
            lib.rnnctl_pool_install.restype = ctypes.c_int
            lib.rnnctl_pool_uninstall.restype = ctypes.c_int
            lib.rnnctl_pool_stats.argtypes = [ctypes.POINTER(ctypes.c_ulonglong)]
            _lib = lib
        except Exception as exc:  # any failure: torch's own allocator, as before the pool
            from .compiled import warn

            _problem = f"{type(exc).__name__}: {exc}"
            warn(f"the scan's buffer pool is off ({_problem}); torch's own allocator serves the scan")
        return _lib


def prefetch() -> None:
    """Build or load the library on a background thread (ScanBlock: while dynamo traces, so
    that a machine's first compile does not wait for it); :func:`library` waits for it."""
    if _lib is None and _problem is None:
        threading.Thread(target=library, name="rnnctl-pool-build", daemon=True).start()


def stats() -> dict[str, int]:
    """hits (buffers handed out again), misses (new ones), installs, cached (bytes held now);
    zeros without the library."""
    lib = library()
    out = (ctypes.c_ulonglong * 4)()
    if lib is not None:
        lib.rnnctl_pool_stats(out)
    return dict(zip(("hits", "misses", "installs", "cached"), (int(v) for v in out)))


@contextlib.contextmanager
def pooled_buffers(enabled: bool = True):
    """Torch's CPU buffers of up to 1 MiB from the pool while the context lasts (process-wide:
    every thread's). Nested contexts share one installation. Does nothing where the library is
    not there (``library`` said why) or ``enabled`` is false."""
    global _depth
    lib = library() if enabled else None
    if lib is None:
        yield
        return
    with _lock:
        _depth += 1
        if _depth == 1:
            lib.rnnctl_pool_install()
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                lib.rnnctl_pool_uninstall()
