"""What rnnctl's hand-written kernels share (rnnctl.sim.nest, .rigid, .solve).

Each is an op that writes into buffers its caller allocates, so that inductor's Python wrapper
calls it between its own kernels with buffers of the step; its CPU implementation calls
``kernel`` of a library built for its configuration (:func:`build`, kept in rnnctl's cache),
and while rnnctl.sim.replay.Tape records an iteration each call is noted (:class:`recording`,
:func:`noted`), so that the replay calls the same ``kernel`` from its loop, as it calls
inductor's kernels. The compiled scan (rnnctl.sim.scan.HAND_SCAN) calls each kernel through a
twin op implemented in C++ (:data:`CALL_OPS`, calls.cpp), given the kernel's id
(:func:`kernel_id`, :func:`register_kernel`): inductor's C++ loop calls it every step, without
Python; the scan's AOTInductor packages call the same ops' C shim forms (:data:`AOTI_SHIMS`,
:func:`calls_global`), as rnnctl's package loader has no proxy executor for custom ops.
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import threading
from pathlib import Path

import torch

DTYPES = {torch.float64: "double", torch.float32: "float"}

_hook = None  # (thread id, fn(op, types, path, args)) while a tape records

# The ops' library. Not torch.library.custom_op: its Python wrapper (the schema's checks, the
# autograd and dispatch layers) cost several times a kernel's own call, and the compiled scan
# calls each op from its C++ loop in every step (docs/speed.md, fourteenth session).
_LIBRARY = torch.library.Library("rnnctl", "FRAGMENT")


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


def target(name: str, source: bytes, defines: tuple[str, ...] = ()) -> Path:
    """Where :func:`build` puts the library of ``source`` and ``defines`` (built or not):
    ``rnnctl_<name>_<digest>.so`` in rnnctl's cache, the digest of the source, torch's version,
    :func:`flags` and the definitions."""
    from .pool import cache_dir

    fl = flags()
    digest = hashlib.sha256(source + torch.__version__.encode() + " ".join(fl + defines).encode()).hexdigest()[:16]
    return cache_dir() / f"rnnctl_{name}_{digest}.so"


def build(name: str, source: bytes, defines: tuple[str, ...] = (), n_args: int = 0) -> tuple[str, ctypes.CDLL]:
    """(path, library) of the C++ ``source`` built with ``defines`` and :func:`flags` at
    :func:`target` (once per source, torch version, flags and definitions; a later process
    loads the kept file), its ``kernel`` declared as taking ``n_args`` pointers and returning
    nothing."""
    from .pool import build_library

    fl = flags()
    so = target(name, source, defines)
    if not so.exists():
        src = so.with_suffix(".cpp")
        src.parent.mkdir(parents=True, exist_ok=True)
        tmp = src.with_name(f"{src.name}.{threading.get_ident()}.tmp")
        tmp.write_bytes(source)
        tmp.replace(src)  # (whole, for another process building the same file)
        build_library(src, so, with_torch=False, defines=defines, flags=fl)
    lib = ctypes.CDLL(str(so))
    lib.kernel.restype = None
    lib.kernel.argtypes = [ctypes.c_void_p] * n_args
    return str(so), lib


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


def define(op: str, schema: str, impl) -> None:
    """Define the op ``op`` ("rnnctl::name") of ``schema`` (its arguments and result, as
    torch.library writes them: a written buffer ``Tensor(a!)``, the result ``()``), with
    ``impl`` its CPU implementation and, for tracing, a fake one that does nothing (the op
    writes into buffers its caller allocates)."""
    name = op.split("::", 1)[1]
    _LIBRARY.define(name + schema)
    _LIBRARY.impl(name, impl, "CPU")
    torch.library.register_fake(op, _writes_only, lib=_LIBRARY)


def _writes_only(*args, **kwargs) -> None:
    return None


# The ops through which the compiled scan calls the kernels (rnnctl.sim.scan.HAND_SCAN): each
# kernel's tensors and the kernel's id (:func:`register_kernel`), implemented in C++ (calls.cpp,
# :func:`calls_library`) because inductor's C++ loop calls them every step. Their schemas are
# defined here, so that dynamo traces them before calls.cpp is built.
CALL_OPS = {  # (in calls.cpp's order of its counts: rnnctl_calls_count)
    "rnnctl::rigid_terms_call": "(Tensor q, Tensor qd, Tensor scale, Tensor(a!) M, Tensor(b!) bias, int kernel) -> ()",
    "rnnctl::spd_solve_call": "(Tensor M, Tensor rhs, Tensor(a!) x, int kernel) -> ()",
    "rnnctl::sensitivity_nest_call": "(Tensor V, Tensor W, Tensor h, Tensor P1, Tensor P2, Tensor(a!) P, "
                                     "Tensor(b!) terms, Tensor(c!) S, int kernel) -> ()",
}
# The ops' C shim forms in calls.cpp, as an AOTInductor package calls them without the
# dispatcher (inductor's aot_inductor.custom_ops_to_c_shims, :func:`aoti_shims`): inductor names
# an op's shim aoti_torch_cpu_<op> and passes the op's arguments and a nullptr for a result.
AOTI_SHIMS = {
    op: f"AOTITorchError aoti_torch_cpu_{op.split('::', 1)[1]}("
        + ", ".join(("AtenTensorHandle " if isinstance(a.type, torch.TensorType) else "int64_t ") + a.name
                    for a in torch._C.parse_schema(op + schema).arguments)
        + ", AtenTensorHandle* unused)"
    for op, schema in CALL_OPS.items()}
CALLS_SOURCE = Path(__file__).with_name("calls.cpp")
for _op, _schema in CALL_OPS.items():
    _LIBRARY.define(_op.split("::", 1)[1] + _schema)
    torch.library.register_fake(_op, _writes_only, lib=_LIBRARY)

_calls_lock = threading.Lock()
_calls_loaded: str | None = None  # the path of calls.cpp's library, once loaded


def calls_supported() -> bool:
    """Whether this torch has the stable ABI calls.cpp is written against (2.10 and later)."""
    return tuple(int(x) for x in torch.__version__.split("+")[0].split(".")[:2]) >= (2, 10)


def calls_library() -> str:
    """Build (once per source and torch version, a second or two) and load calls.cpp's library,
    which registers the CPU implementations of :data:`CALL_OPS`; its path. Raises where it
    cannot be built or loaded (before torch 2.10: :func:`calls_supported`)."""
    global _calls_loaded
    with _calls_lock:
        if _calls_loaded is None:
            from .pool import torch_library

            if not calls_supported():
                raise RuntimeError(f"calls.cpp needs torch 2.10 or later (its stable ABI), not {torch.__version__}")
            path = str(torch_library("calls", CALLS_SOURCE, libraries=("torch_cpu", "c10")))
            torch.ops.load_library(path)
            _calls_loaded = path
        return _calls_loaded


def aoti_shims() -> dict:
    """:data:`AOTI_SHIMS` by op overload: inductor's aot_inductor.custom_ops_to_c_shims, under
    which a package's C++ calls the ops' C shims (loaded by :func:`calls_global`)."""
    return {getattr(torch.ops.rnnctl, op.split("::", 1)[1]).default: [decl] for op, decl in AOTI_SHIMS.items()}


def calls_global() -> None:
    """Load calls.cpp's library (:func:`calls_library`) with RTLD_GLOBAL (as :func:`_calls`
    does), so that a package's shared library, which leaves the ops' C shims
    (:data:`AOTI_SHIMS`) to the dynamic linker, finds them when it is opened. Raises where the
    library cannot be built or loaded."""
    _calls()


def last_call_error() -> str:
    """The words of the last failed C shim call on this thread (calls.cpp; "" where none)."""
    if _calls_loaded is None:
        return ""
    return _calls().rnnctl_calls_last_error().decode(errors="replace")


@functools.cache
def _calls() -> ctypes.CDLL:
    """calls.cpp's library (:func:`calls_library`) for its C functions, declared; opened with
    RTLD_GLOBAL (the loaded library, made global), for the packages' C shims (:func:`calls_global`)."""
    lib = ctypes.CDLL(calls_library(), mode=ctypes.RTLD_GLOBAL)
    lib.rnnctl_calls_count.restype = ctypes.c_longlong
    lib.rnnctl_calls_last_error.restype = ctypes.c_char_p
    lib.rnnctl_calls_register.restype = ctypes.c_int
    lib.rnnctl_calls_register.argtypes = [ctypes.c_longlong, ctypes.c_char_p, ctypes.POINTER(ctypes.c_longlong),
                                          ctypes.c_int, ctypes.c_char_p, ctypes.c_int]
    return lib


def call_counts() -> dict[str, int]:
    """How many times each of :data:`CALL_OPS` ran in this process (calls.cpp counts them)."""
    return {op: int(_calls().rnnctl_calls_count(i)) for i, op in enumerate(CALL_OPS)}


def kernel_id(name: str, source: bytes, defines: tuple[str, ...] = ()) -> int:
    """The id by which a _call op names the kernel of ``source`` and ``defines`` (:func:`build`'s
    arguments): a digest of them and torch's version, the same in every process, so that a
    program kept on disk names the same kernel; not of :func:`flags`, which ask inductor to
    probe the machine's ISA (seconds, in a cold cache) and the trace must not wait for."""
    digest = hashlib.sha256(name.encode() + b"\0" + source + torch.__version__.encode() + " ".join(defines).encode())
    return int(digest.hexdigest()[:15], 16)


def register_kernel(path: str, kernel: int, numels) -> None:
    """Load the library at ``path`` (built: :func:`build`'s) into calls.cpp's table as ``kernel``
    (:func:`kernel_id` of its configuration), its tensors of ``numels`` elements each (what a
    call's tensors are checked against). Raises where it cannot be loaded, or where ``kernel``
    was registered with other counts."""
    counts = list(numels)
    err = ctypes.create_string_buffer(512)
    done = _calls().rnnctl_calls_register(kernel, path.encode(), (ctypes.c_longlong * len(counts))(*counts),
                                          len(counts), err, len(err))
    if done == -2:
        raise RuntimeError(f"rnnctl: kernel {kernel} was registered with other sizes than {counts} ({path})")
    if done != 0:
        raise RuntimeError(f"rnnctl: cannot load the kernel library {path}: {err.value.decode(errors='replace')}")


def check_buffers(op: str, want: dict, like: str, about: str = "") -> None:
    """ValueError naming the first of ``want`` (name -> (tensor, shape)) that is not a
    contiguous CPU float32 or float64 tensor of its shape and the dtype of ``want[like]``;
    ``about``: what the shapes are of, for the message."""
    dtype = want[like][0].dtype
    known = dtype in DTYPES
    for name, (t, shape) in want.items():  # (in every call of an op: the cheapest checks of a tensor first)
        if not (known and t.dtype == dtype and t.shape == shape and t.is_cpu and t.is_contiguous()):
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
