"""What rnnctl's hand-written kernels for the replay share (rnnctl.sim.nest, rnnctl.sim.rigid).

Each is a custom op that writes into buffers its caller allocates, so that inductor's Python
wrapper calls it between its own kernels with buffers of the step; its CPU implementation calls
``kernel`` of a library built for its configuration (:func:`build`, kept in rnnctl's cache),
and while rnnctl.sim.replay.Tape records an iteration each call is noted (:class:`recording`,
:func:`noted`), so that the replay calls the same ``kernel`` from its loop, as it calls
inductor's kernels.
"""
from __future__ import annotations

import ctypes
import hashlib
import threading

import torch

DTYPES = {torch.float64: "double", torch.float32: "float"}

_hook = None  # (thread id, fn(op, types, path, args)) while a tape records


def supported(dtype: torch.dtype, device: torch.device) -> bool:
    """Whether the kernels run on tensors of this dtype and device (the CPU, float32 or 64)."""
    return device.type == "cpu" and dtype in DTYPES


def flags() -> tuple[str, ...]:
    """The builds' optimisation flags: the vector ISA inductor picked for this machine (its own
    kernels are built for it), -O3, and fused multiply-adds."""
    from torch._inductor import cpu_vec_isa

    isa = cpu_vec_isa.pick_vec_isa()
    arch = isa.build_arch_flags().split() if isa else []
    return ("-O3", "-ffp-contract=fast", *arch)


def build(name: str, source: bytes, defines: tuple[str, ...] = (), n_args: int = 0) -> tuple[str, ctypes.CDLL]:
    """(path, library) of the C++ ``source`` built with ``defines`` and :func:`flags` as
    ``rnnctl_<name>_<digest>.so`` in rnnctl's cache (once per source, torch version, flags and
    definitions; a later process loads the kept file), its ``kernel`` declared as taking
    ``n_args`` pointers and returning nothing."""
    from .pool import build_library, cache_dir

    fl = flags()
    digest = hashlib.sha256(source + torch.__version__.encode() + " ".join(fl + defines).encode()).hexdigest()[:16]
    target = cache_dir() / f"rnnctl_{name}_{digest}.so"
    if not target.exists():
        src = target.with_suffix(".cpp")
        src.parent.mkdir(parents=True, exist_ok=True)
        tmp = src.with_name(f"{src.name}.{threading.get_ident()}.tmp")
        tmp.write_bytes(source)
        tmp.replace(src)  # (whole, for another process building the same file)
        build_library(src, target, with_torch=False, defines=defines, flags=fl)
    lib = ctypes.CDLL(str(target))
    lib.kernel.restype = None
    lib.kernel.argtypes = [ctypes.c_void_p] * n_args
    return str(target), lib


def in_background(name: str, build, *args) -> None:
    """Call ``build(*args)`` (a kernel's ``library``) on a daemon thread named ``name``, so that
    its compiler runs while dynamo traces the step that calls the kernel. A failure is dropped:
    the op's first call meets it again and raises it."""
    def run():
        try:
            build(*args)
        except Exception:
            pass

    threading.Thread(target=run, name=name, daemon=True).start()


def check_buffers(op: str, want: dict, like: str, about: str = "") -> None:
    """ValueError naming the first of ``want`` (name -> (tensor, shape)) that is not a
    contiguous CPU float32 or float64 tensor of its shape and the dtype of ``want[like]``;
    ``about``: what the shapes are of, for the message."""
    dtype = want[like][0].dtype
    for name, (t, shape) in want.items():
        if tuple(t.shape) != tuple(shape) or not t.is_contiguous() or t.dtype != dtype or not supported(t.dtype, t.device):
            raise ValueError(f"{op}: {name} must be a contiguous CPU float32 or float64 tensor of shape {tuple(shape)} "
                             f"and {like}'s dtype{about}, not {t.dtype} {tuple(t.shape)} "
                             f"(contiguous: {t.is_contiguous()})")


class recording:
    """While open, every call of a hand-written op on this thread is passed to
    ``note(op, types, path, args)``: the op's name, its kernel's argument types (as the replay's
    tape notes inductor's: only "const" matters, a written buffer must be the step's own), the
    library it called and its tensors in the kernel's order (rnnctl.sim.replay.Tape)."""

    def __init__(self, note):
        self.note = note

    def __enter__(self):
        global _hook
        if _hook is not None:
            raise RuntimeError("rnnctl.sim.handwritten: a recording is open already")
        _hook = (threading.get_ident(), self.note)
        return self

    def __exit__(self, *exc):
        global _hook
        _hook = None


def noted(op: str, types: list[str], path: str, args: tuple) -> None:
    """Pass a call to the recording open on this thread (if any)."""
    hook = _hook
    if hook is not None and hook[0] == threading.get_ident():
        hook[1](op, types, path, args)
