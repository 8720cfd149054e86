"""Probe: one block of the compiled scan as an AOTInductor package, and what loading it costs.

    python benchmarks/aoti_probe.py build --robot biped --batch 1    # export + compile (tens of s)
    python benchmarks/aoti_probe.py load --robot biped --batch 1     # a fresh process: load, run, compare

The measurement that led to rnnctl.sim.package (``sim.scan_package=true``), which is the path rnnctl
takes; kept as the record of it (docs/speed.md) and for issue 18's warm-compile target (at most 5 s
with a warm cache). A warm ``torch.compile`` pays for importing torch's compile stack and for dynamo's trace
of the step in every process; a package built once by ``torch._inductor.aoti_compile_and_package``
is loaded without either. ``build`` takes the first ScanBlock that ``simulate(compile="scan")``
makes (paper case 2 with PD+RNN, as ``bench_rollout.py``'s closed_loop_scan, one chunk, one
thread), exports its traced function (strict export) and compiles the package; it saves the
block's inputs and the eager scan's outputs beside it. ``load`` times, in a fresh process, the
import of the package loader, the load, the first call and the fastest of 20 further calls
(one block each), and prints the largest difference from the eager outputs, as one JSON line.

The loop's tensors (the robot's parameters, the gains, the faults' tables, ...) are inputs of
the package, not constants baked into it: read through the loop object, dynamo lifts them as
constants, and AOTInductor's lowering (torch 2.13) then fails in the scan's retrace ("Cannot
access data pointer of Tensor"). So the exported module takes them as one more argument and
puts them into the loop's objects before calling the traced function: one input per distinct
tensor (dynamo makes one graph input of a tensor met twice), and none that is already an
argument of the block, as rnnctl.sim.package.describe finds them. ``build`` then checks that the package follows the values it is given:
it runs the package and the eager scan with every floating-point loop tensor scaled by 1.001
and prints the largest difference.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

T_START = time.perf_counter()
sys.path.insert(0, str(Path(__file__).resolve().parent))
OUT = Path(os.environ.get("RNNCTL_AOTI_PROBE_DIR", Path(tempfile.gettempdir()) / "rnnctl-aoti-probe"))


def _largest_difference(a, b) -> float:
    import torch

    leaves = torch.utils._pytree.tree_leaves
    return max((x - y).abs().max().item() if x.is_floating_point() else float(not torch.equal(x, y))
               for x, y in zip(leaves(a), leaves(b)))


def build(robot: str, B: int) -> dict:
    import torch

    import bench_rollout
    from rnnctl import simulate
    from rnnctl.sim import scan as scan_module
    from rnnctl.sim.package import describe, loop_block

    bench_rollout.ROBOT = robot
    _, model, ctl, faults, comp, traj = bench_rollout._setup(B, "float64", 1)
    got = {}

    class Captured(Exception):
        pass

    def capture(self, s, k0):  # the first block's ScanBlock and state, before anything compiles
        got.update(block=self, s=s, k0=k0)
        raise Captured

    call = scan_module.ScanBlock.__call__
    scan_module.ScanBlock.__call__ = capture
    try:
        simulate(model, ctl, traj, 2 * scan_module.SCAN_BLOCK, B, faults, comp, record=(), compile="scan",
                 threads=1, scan_chunk=max(B, 1))
    except Captured:
        pass
    finally:
        scan_module.ScanBlock.__call__ = call
    blk, s, k0 = got["block"], got["s"], got["k0"]
    args = blk._block_args(s, k0)
    idx, sub, _, consts = blk._parts[0]
    if idx is not None:
        raise SystemExit("the probe takes one chunk: --batch at most the chunk")
    traced = blk._run  # the function ScanBlock hands torch.compile
    # the loop's tensors and where they sit, as rnnctl's own packages find them
    _, places = describe({"loop": sub, "consts": consts}, tuple(torch.utils._pytree.tree_leaves(args)))
    tensors = tuple(t for t, _ in places)

    block = loop_block(traced, sub, consts, places, tensors)  # the module rnnctl's packages are exported from

    def fresh():
        return [tuple(t.clone() for t in a) if isinstance(a, tuple) else a.clone() for a in args]

    with torch.no_grad():
        eager = block(*fresh(), tensors)
    t = time.perf_counter()
    exported = torch.export.export(block, (*args, tensors), strict=True)
    export_s = time.perf_counter() - t
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"scan_{robot}_{B}.pt2"
    t = time.perf_counter()
    torch._inductor.aoti_compile_and_package(exported, package_path=str(path))
    package_s = time.perf_counter() - t
    torch.save({"args": (*args, tensors), "eager": eager}, OUT / f"io_{robot}_{B}.pt")
    program = torch._inductor.aoti_load_package(str(path))
    other = tuple(t * 1.001 if t.is_floating_point() else t for t in tensors)
    with torch.no_grad():
        eager_other = block(*fresh(), other)
    kinds = sorted({str(spec.kind).split(".")[-1] for spec in exported.graph_signature.input_specs})
    return {"robot": robot, "batch": B, "export_s": export_s, "package_s": package_s,
            "nodes": len(exported.graph.nodes), "loop_tensors": len(tensors), "input_kinds": kinds,
            "same_values_diff": _largest_difference(program(*fresh(), tensors), eager),
            "other_values_diff": _largest_difference(program(*fresh(), other), eager_other),
            "other_values_effect": _largest_difference(eager_other, eager)}


def load(robot: str, B: int) -> dict:
    import torch

    t = time.perf_counter()
    import torch._inductor.package  # noqa: F401  (the loader's own imports, timed)
    import_s = time.perf_counter() - t
    t = time.perf_counter()
    program = torch._inductor.aoti_load_package(str(OUT / f"scan_{robot}_{B}.pt2"))
    load_s = time.perf_counter() - t
    io = torch.load(OUT / f"io_{robot}_{B}.pt", weights_only=False)
    t = time.perf_counter()
    out = program(*io["args"])
    first_s = time.perf_counter() - t
    diff = _largest_difference(out, io["eager"])
    times = []
    for _ in range(20):
        t = time.perf_counter()
        program(*io["args"])
        times.append(time.perf_counter() - t)
    steps = io["args"][3].numel()
    return {"robot": robot, "batch": B, "threads": torch.get_num_threads(), "import_loader_s": import_s,
            "load_s": load_s, "first_block_s": first_s, "since_process_start_s": time.perf_counter() - T_START,
            "max_abs_diff_from_eager": diff, "rollout_steps_per_s": B * steps / min(times)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("mode", choices=("build", "load"))
    ap.add_argument("--robot", default="biped")
    ap.add_argument("--batch", type=int, default=1)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    print(json.dumps(build(a.robot, a.batch) if a.mode == "build" else load(a.robot, a.batch)), flush=True)


if __name__ == "__main__":
    main()
