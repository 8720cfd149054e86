"""The scan's blocks replayed from fixed buffers (rnnctl.sim.replay, ``sim.scan_replay``)
against the eager step, the reference (float64), and what the replay refuses."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import rnnctl.sim.replay as replay_module
from rnnctl import ops
from rnnctl import ClosedLoop, ComputedTorquePD, FaultSet, GaitTrajectory, simulate
from rnnctl.experiments.config import ConfigError, SimConfig
from rnnctl.sim import compiled
from rnnctl.sim import scan as scan_module
from rnnctl.sim.replay import Replay, ReplayError, Tape
from rnnctl.sim.scan import SCAN_BLOCK, ScanBlock
from tests.common import DT, KD, KP, assert_scan_matches_eager, biped_and_pd
from tests.test_scan import B, STEPS, run

HAVE_COMPILER = compiled.compiler_problem() is None
needs_compiler = pytest.mark.skipif(not HAVE_COMPILER, reason="no C++ compiler for inductor")


@pytest.fixture
def replays_run(monkeypatch):
    """Counts the chunks' replayed calls and the steps they ran (Replay.__call__), and keeps
    the Buffers made (``buffers``)."""
    seen = {"calls": 0, "steps": 0, "buffers": []}
    call, init = Replay.__call__, replay_module.Buffers.__init__

    def noted(self, allocs, rings):
        init(self, allocs, rings)
        seen["buffers"].append(self)

    monkeypatch.setattr(replay_module.Buffers, "__init__", noted)

    def counted(self, args):
        seen["calls"] += 1
        seen["steps"] += int(args[3].shape[0] * args[3].shape[1])
        return call(self, args)

    monkeypatch.setattr(Replay, "__call__", counted)
    return seen


@pytest.mark.slow  # compiles one iteration of the body (about 30 s with an empty inductor cache)
@needs_compiler
def test_the_replay_equals_eager_and_a_resumed_replay_equals_the_uninterrupted_one(replays_run, monkeypatch):
    """Case 2 with a noisy sensor, in chunks of 3 on two threads (each chunk its own tape: its
    kernels read its own loop's tensors), checkpoints every 100 steps; the replay runs the
    blocks after the first (which the compiled iteration runs, and checks the replay against)
    and the tail of 50 steps, which the compiled scan would step eagerly. Two steps an
    iteration (sim.scan_unroll=2: each call advances the steps and reference rows by two a
    replayed iteration; one step an iteration: the PD-only test below). Every run compiles its
    iteration here (no tapes from disk: the PD-only test below loads them)."""
    monkeypatch.setattr(scan_module, "REPLAY_TAPES", False)
    tapes, record = [], Tape.__init__

    def kept(self, *a, **kw):
        record(self, *a, **kw)
        tapes.append(self)

    monkeypatch.setattr(Tape, "__init__", kept)
    eager = run(False)
    saved = {}
    kw = dict(scan_chunk=3, threads=2, scan_unroll=2)
    replayed = run("scan", scan_replay=True, checkpoint_every=100, on_checkpoint=lambda k, st: saved.setdefault(k, st),
                   **kw)
    assert replayed.compiled and replayed.compile_steps == SCAN_BLOCK
    # each chunk's tape calls the hand-written sensitivity nest (rnnctl.sim.nest) once an
    # iteration of two steps, between inductor's kernels
    assert len(tapes) == 2 and all(sum("rnnctl_nest_" in f for f in t.files) == 2 for t in tapes)
    # two chunks (5 = 3 + 2, padded): the check's replays (each chunk's first iteration, chunk
    # 0's first block), chunk 1's first block, then both chunks from step 100 to 200 and 200 to 250
    assert replays_run["calls"] == 2 + 1 + 1 + 2 * 2
    assert replays_run["steps"] == 2 * 2 + SCAN_BLOCK + SCAN_BLOCK + 2 * (100 + 50)
    assert_scan_matches_eager(eager, replayed)
    # the two chunks took their buffers from one Buffers: at most one set of rings a thread
    assert len(replays_run["buffers"]) == 1 and 1 <= len(replays_run["buffers"][0]._free) <= 2
    # resumed at step 100: the same steps, the same bits (a replayed step does not depend on
    # where its call began)
    resumed = run("scan", scan_replay=True, checkpoint_every=100, start_state=saved[100], **kw)
    for name, v in replayed.signals.items():
        assert torch.equal(v, resumed.signals[name]), name
    assert replayed.metrics == resumed.metrics
    # without checkpoints the rest of the run (150 steps) is one call of each chunk
    before = replays_run["calls"]
    whole = run("scan", scan_replay="auto", **kw)  # (simulate's default: the biped replays)
    assert replays_run["calls"] - before == 2 + 1 + 1 + 2
    assert whole.scan_replayed and whole.scan_replay_refused is None
    assert_scan_matches_eager(eager, whole)


def _keys_differ(tapes: Path) -> str:
    """How the tapes kept under ``tapes`` differ in what they were keyed by (about.txt)."""
    import difflib

    abouts = [d / "about.txt" for d in sorted(tapes.iterdir(), key=lambda d: d.stat().st_mtime)]
    if len(abouts) < 2:
        return f"{len(abouts)} tape(s) kept"
    return "\n".join(difflib.unified_diff(abouts[0].read_text().splitlines(), abouts[-1].read_text().splitlines(),
                                          lineterm="", n=0))


# The PD-only test's run in a process of its own (float64 by default, as the tests' processes)
FRESH_RUN = """
import json, sys, torch
torch.set_default_dtype(torch.float64)
from rnnctl import FaultSet, GaitTrajectory, simulate
from tests.common import biped_and_pd
model, ctl = biped_and_pd()
r = simulate(model, ctl, GaitTrajectory(), 320, 2, FaultSet.paper_case(2, 2), compile="scan", scan_replay=True,
             record=("theta", "alpha", "guard_count", "d"), record_dtype=torch.float64)
print(json.dumps({"loaded": r.scan_replay_loaded, "dynamo": "torch._dynamo" in sys.modules,
                  "inductor": "torch._inductor" in sys.modules, "theta": r.signals["theta"].sum().item()}))
"""


@pytest.mark.slow
@needs_compiler
def test_a_pd_only_replay_and_a_refused_one_run_as_eager(monkeypatch, capsys, replays_run, tmp_path):
    """No compensator: only the loop's state is carried. The first run keeps its tape on disk
    (in an empty rnnctl cache), the second replays from it (nothing traced or compiled) with the
    same bits; a stored tape that fails (another format; one whose first block misses eager) is
    said in one line, removed, and the iteration compiled and kept again. A replay refused (here:
    a tape that cannot be recorded) says so in one line and runs the compiled scan, with the
    same results."""
    from rnnctl.sim import package

    monkeypatch.setenv("RNNCTL_CACHE_DIR", str(tmp_path))
    model, ctl = biped_and_pd()
    kw = dict(record=("theta", "alpha", "guard_count", "d"), record_dtype=torch.float64)  # (test_scan's: its program)
    eager = simulate(model, ctl, GaitTrajectory(), 320, 2, FaultSet.paper_case(2, 2), compile=False, **kw)
    capsys.readouterr()
    notice = "rnnctl: compiling the closed-loop scan (sim.compile=scan; about 20 s with a cold inductor cache, less"
    replayed = simulate(model, ctl, GaitTrajectory(), 320, 2, FaultSet.paper_case(2, 2), compile="scan",
                        scan_replay=True, progress=True, **kw)
    # (a bar that stands still says why, once, on a line of its own: not run into the bar)
    assert [line.startswith(notice) for line in capsys.readouterr().err.splitlines() if notice in line] == [True]
    assert replays_run["steps"] == 1 + SCAN_BLOCK + 220  # one chunk: its first step, its first block, the rest
    # theta(k) and e(k) are carried on unchanged as theta(k-1), e(k-1): read where they were
    # written, from rings of three copies, not copied (Replay.source); a buffer within one
    # iteration is one copy
    (rings,) = [b.rings for b in replays_run["buffers"]]
    assert 3 in rings and 1 in rings and set(rings) <= {1, 2, 3}
    assert (eager.signals["theta"] - replayed.signals["theta"]).abs().max() < 1e-12
    assert (eager.signals["d"] - replayed.signals["d"]).abs().max() < 1e-9
    assert torch.equal(eager.diverged_step, replayed.diverged_step)
    (stored,) = (tmp_path / "replay-tapes").iterdir()
    assert not replayed.scan_replay_loaded and (stored / "tape.json").exists() and (stored / "k0.so").exists()

    def again() -> "RolloutResult":
        return simulate(model, ctl, GaitTrajectory(), 320, 2, FaultSet.paper_case(2, 2), compile="scan",
                        scan_replay=True, **kw)

    from torch._dynamo.utils import counters

    graphs, steps = counters["stats"]["unique_graphs"], replays_run["steps"]
    loaded = simulate(model, ctl, GaitTrajectory(), 320, 2, FaultSet.paper_case(2, 2), compile="scan",
                      scan_replay=True, progress=True, **kw)
    assert notice not in capsys.readouterr().err  # (loaded: nothing compiles)
    assert loaded.scan_replay_loaded and loaded.scan_replayed and counters["stats"]["unique_graphs"] == graphs
    # the check's first iteration, the first block, the rest
    assert replays_run["steps"] - steps == 1 + SCAN_BLOCK + 220
    for name, v in replayed.signals.items():
        assert torch.equal(v, loaded.signals[name]), name
    assert loaded.metrics == replayed.metrics
    # a fresh process replays from the tape without importing dynamo or inductor (given rnnctl's
    # two libraries in the cache, as on any machine after its first run: building them needs
    # inductor's compiler)
    import shutil

    from rnnctl.sim import pool

    for lib in (pool.library(), replay_module.library()):
        if not (tmp_path / Path(lib._name).name).exists():
            shutil.copyfile(lib._name, tmp_path / Path(lib._name).name)
    fresh = subprocess.run([sys.executable, "-c", FRESH_RUN], capture_output=True, text=True, timeout=300,
                           env={**os.environ, "RNNCTL_CACHE_DIR": str(tmp_path)}, cwd=Path(__file__).parents[1])
    assert fresh.returncode == 0, fresh.stderr[-2000:]
    got = json.loads(fresh.stdout.strip().splitlines()[-1])
    assert got == {"loaded": True, "dynamo": False, "inductor": False,
                   "theta": replayed.signals["theta"].sum().item()}, _keys_differ(tmp_path / "replay-tapes")
    # a kept tape needs no C++ compiler; without one and without a tape, the run is eager after one line
    monkeypatch.setattr(compiled, "compiler_problem", lambda: "no usable C++ compiler (g++ not found)")
    capsys.readouterr()
    assert again().scan_replay_loaded and "compiler" not in capsys.readouterr().err
    monkeypatch.setenv("RNNCTL_CACHE_DIR", str(tmp_path / "empty"))
    bare = again()
    assert "sim.compile=scan: no usable C++ compiler (g++ not found); running eagerly" in capsys.readouterr().err
    assert not bare.compiled and torch.equal(bare.diverged_step, eager.diverged_step)
    assert (bare.signals["theta"] - eager.signals["theta"]).abs().max() == 0
    monkeypatch.setattr(compiled, "compiler_problem", lambda: None)
    monkeypatch.setenv("RNNCTL_CACHE_DIR", str(tmp_path))
    good = (stored / "tape.json").read_text()
    fmt = replay_module.TAPE_FORMAT
    assert f'"format": {fmt}' in good
    (stored / "tape.json").write_text(good.replace(f'"format": {fmt}', '"format": 0'))
    capsys.readouterr()
    redone = again()
    assert f"sim.scan_replay: the stored tape failed (ReplayError: the stored tape is of format 0, not {fmt}); " \
           "removing it and compiling the iteration again" in capsys.readouterr().err
    assert not redone.scan_replay_loaded and redone.scan_replayed and (stored / "tape.json").read_text() == good
    assert torch.equal(redone.signals["theta"], replayed.signals["theta"])
    real_agree = package.agree
    monkeypatch.setattr(package, "agree", lambda got, want: 0.5)  # (as a foreign tape's block would miss)
    missed = again()
    assert "the stored tape failed (ReplayError: chunk 0's first iteration missed the eager body's by 0.5 past " \
           "the tolerance)" in capsys.readouterr().err
    assert not missed.scan_replay_loaded and torch.equal(missed.signals["theta"], replayed.signals["theta"])
    monkeypatch.setattr(package, "agree", real_agree)
    monkeypatch.setenv("RNNCTL_CACHE_DIR", str(tmp_path / "none"))  # (the refusal below: compiled, not loaded)

    def refuse(*a, **k):
        raise ReplayError("a stand-in refusal")

    monkeypatch.setattr(replay_module, "Tape", refuse)
    capsys.readouterr()
    before = replays_run["calls"]
    fallback = simulate(model, ctl, GaitTrajectory(), 320, 2, FaultSet.paper_case(2, 2), compile="scan",
                        scan_replay=True, progress=True, **kw)
    err = capsys.readouterr().err
    assert "sim.scan_replay: no replay (ReplayError: a stand-in refusal); running the compiled scan instead" in err
    assert [line.startswith(notice) for line in err.splitlines() if notice in line] == [True]  # (two compiles, one word)
    assert replays_run["calls"] == before and fallback.compiled
    assert replayed.scan_replayed and not fallback.scan_replayed
    assert fallback.scan_replay_refused == "ReplayError: a stand-in refusal"
    assert (eager.signals["theta"] - fallback.signals["theta"]).abs().max() < 1e-12


WRAPPER = '''
cpp_fused_0 = async_compile.cpp_pybinding(['const double*', 'double*'], r"""extern "C" void kernel() {}""")


class Runner:
    def call(self, args):
        arg0_1, = args
        args.clear()
        assert_size_stride(arg0_1, (1, 6), (6, 1), 'input')
        buf0 = empty_strided_cpu((1, 6), (6, 1), torch.float64)
        buf1 = reinterpret_tensor(buf0, (1, 3), (6, 1), 3)  # alias
        cpp_fused_0(arg0_1, buf0)
        {extra}
        return (buf0, buf1, )
'''


def test_the_replay_takes_only_a_wrapper_that_allocates_views_and_calls_kernels(tmp_path):
    good = tmp_path / "good.py"
    good.write_text(WRAPPER.replace("{extra}", "del arg0_1"))
    kernels, called = replay_module._check_wrapper(str(good))
    assert kernels == {"cpp_fused_0": ["const double*", "double*"]}
    assert called == {"assert_size_stride", "empty_strided_cpu", "reinterpret_tensor", "cpp_fused_0"}
    for extra, named in (("extern_kernels.bmm(buf0, buf0, out=buf1)", "extern_kernels.bmm"),
                         ("buf1.copy_(buf0)", "buf1.copy_"), ("torch.ops.aten.sort(buf0)", "torch.ops.aten.sort"),
                         ("print(buf0)", "['print']")):
        bad = tmp_path / "bad.py"
        bad.write_text(WRAPPER.replace("{extra}", extra))
        with pytest.raises(ReplayError, match=named.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")):
            replay_module._check_wrapper(str(bad))


def test_the_replays_iteration_is_compiled_with_fused_multiply_adds(monkeypatch):
    """The replay's one-iteration program reaches torch.compile with REPLAY_OPTIONS (GCC's
    -ffp-contract=fast, which the pinned inductor has) beside the library check; the run is
    stopped there, before anything compiles."""
    class Stop(BaseException):  # (past the scan's fallbacks, which catch Exception)
        pass

    assert compiled.inductor_options(scan_module.REPLAY_OPTIONS) == scan_module.REPLAY_OPTIONS
    seen = []

    def spy(fn, **kw):
        seen.append(kw.get("options", {}))
        raise Stop

    monkeypatch.setattr(scan_module, "REPLAY_TAPES", False)
    monkeypatch.setattr(torch, "compile", spy)
    with pytest.raises(Stop):
        run("scan", scan_replay=True)
    assert len(seen) == 1 and seen[0]["cpp.enable_floating_point_contract_flag"] == "fast"
    assert "post_grad_custom_post_pass" in seen[0]


def test_once_replaying_a_call_runs_as_many_whole_iterations_as_fit():
    model, ctl = biped_and_pd()
    loop = ClosedLoop(model, ctl, GaitTrajectory().table(100_000, DT), 4)
    blk = ScanBlock(loop, SCAN_BLOCK)
    assert blk.steps_from(0, 250) == SCAN_BLOCK and blk.steps_from(200, 250) == 0  # the scan: whole blocks only
    blk._replays = [object()]  # (as once the first block has checked the replay)
    assert blk.steps_from(0, 10 ** 6) == SCAN_BLOCK  # no call has said what a step stacks: a block
    blk.step_bytes = 4 * 8  # (one float64 a rollout, as the metrics' emax)
    most = scan_module.REPLAY_CALL_BYTES // 32
    assert blk.steps_from(0, 250) == 250 and blk.steps_from(200, 250) == 50
    assert blk.steps_from(0, 10 ** 6) == most
    blk.step_bytes = scan_module.REPLAY_CALL_BYTES // 7  # a call of a block at least, however much a step stacks
    assert blk.steps_from(0, 10 ** 6) == SCAN_BLOCK
    blk.step_bytes = 0  # nothing stacked: to the bound
    assert blk.steps_from(0, 10 ** 6) == 10 ** 6
    two = ScanBlock(loop, SCAN_BLOCK, unroll=2)
    two._replays, two.step_bytes = [object()], 0
    assert two.steps_from(0, 251) == 250 and two.steps_from(250, 251) == 0  # whole iterations of two steps
    with pytest.raises(ValueError, match="only the replay runs other lengths"):
        ScanBlock(loop, SCAN_BLOCK)(loop.init_state(), 0, 50)


def test_scan_replay_is_true_false_or_auto(compose_cfg):
    model, ctl = biped_and_pd()
    # from the command line (Hydra gives the bools to the str field as "True" and "False")
    assert [compose_cfg(*o).sim.replay_setting() for o in ((), ("sim.scan_replay=true",), ("sim.scan_replay=false",))] \
        == ["auto", True, False]
    with pytest.raises(ValueError, match="scan_replay must be true, false or 'auto'"):
        simulate(model, ctl, GaitTrajectory(), 10, 1, compile="scan", scan_replay="yes")
    with pytest.raises(ConfigError, match="sim.scan_replay must be auto, true or false"):
        SimConfig(scan_replay="yes")
    assert SimConfig().scan_replay == "auto" and SimConfig(scan_replay=True).scan_replay is True
    with pytest.raises(ValueError, match="scan_replay must be"):
        ScanBlock(ClosedLoop(model, ctl, GaitTrajectory().table(10, DT), 1), 8, replay="always")


def test_the_check_before_compiling_finds_no_products_in_either_robots_step_and_finds_a_library_one():
    """library_products runs one iteration of the scan's body eagerly in the traced forms: the
    biped's closed form, the Panda's rigid-body model (rnnctl.ops.matmul and ops.einsum, traced)
    and the network are broadcasts and sums, with no product that inductor leaves to a library;
    a step that calls one (torch.bmm here) is found, and its replay is then refused before
    anything compiles. The run's state is left as it was."""
    from rnnctl.robots import make_robot
    from rnnctl.sim.replay import library_products

    from tests.common import seeded_net

    for name in ("biped", "panda"):
        model = make_robot(name, dtype=torch.float64)
        ctl = ComputedTorquePD(model, DT, KP, KD)
        traj = GaitTrajectory() if name == "biped" else GaitTrajectory(tuple(model.home().tolist()), (0.3,) * model.n)
        net = seeded_net(3, model.n, model.n, 50, init="zero_output", beta=0.3)
        faults = FaultSet.paper_case(2, 3) if name == "biped" else FaultSet([], 3, robot=model)
        loop = ClosedLoop(model, ctl, traj.table(300, DT), 3, faults=faults, compensator=net)
        blk = ScanBlock(loop, SCAN_BLOCK)
        state = loop.init_state()
        before = {k: v.clone() for k, v in net.state_dict().items()}
        assert blk.matrix_products(state) == [], name
        assert all(torch.equal(v, net.state_dict()[k]) for k, v in before.items())
    A = torch.randn(3, 6, 6, dtype=torch.float64)
    assert library_products(lambda a: torch.bmm(a, a).sum(), (A,)) == ["aten.bmm.default"]
    assert library_products(lambda a: ops.matmul(a, a).sum(), (A,)) == []  # (traced: a broadcast and a sum)


def test_rnnctls_cache_is_in_inductors_without_importing_inductor(monkeypatch, tmp_path):
    """pool.cache_dir loads inductor's cache_dir_utils from its file where inductor is not
    imported (a replay from a kept tape does without inductor): the same directory as inductor's
    own module names, with TORCHINDUCTOR_CACHE_DIR set or not."""
    from torch._inductor.runtime import cache_dir_utils

    from rnnctl.sim import pool

    monkeypatch.delenv("RNNCTL_CACHE_DIR", raising=False)
    for env in (None, str(tmp_path / "inductor")):
        if env is None:
            monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
            want = Path(cache_dir_utils.default_cache_dir())
        else:
            monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", env)
            want = Path(env)
        loaded = pool._inductor_cache_dir_utils(from_file=True)
        assert loaded is not cache_dir_utils and Path(loaded.cache_dir()) == Path(cache_dir_utils.cache_dir()) == want
        assert pool.cache_dir() == want / "rnnctl"


def _tape_of(out_slots: list, n_allocs: int = 9) -> Tape:
    """A Tape with only the carried outputs' slots and its allocations (what the rings of
    buffers are made from)."""
    from rnnctl.sim.replay import Slot

    tape = Tape.__new__(Tape)
    tape.out_slots = [Slot(*s) for s in out_slots]
    tape.allocs = [((2,), (1,), torch.float64)] * n_allocs
    tape.slots, tape.sig_slots, tape.fns, tape.arity, tape.sig_like = [], [], [], [], []
    return tape


def test_a_carried_input_passed_on_is_read_from_where_it_was_written_not_copied():
    """Carries (P, P_prev, y): P in buffer 4 of the step, P_prev <- P unchanged (the carried
    input, as P(k-2) <- P(k-1)), y in buffer 7. Buffer 4 is a ring of three copies: the P that
    iteration i wrote into copy i mod 3 is read as P by iteration i + 1 and as P_prev by
    iteration i + 2, and only iteration i + 3 writes that copy again; buffer 7 a pair, the rest
    (within an iteration) one copy; the first two iterations read the block's inputs."""
    from rnnctl.sim.replay import Source, passed_on

    tape = _tape_of([("buffer", 4, 0), ("input", 0, 0), ("buffer", 7, 8)])
    rep = Replay(tape)
    assert passed_on(tape.out_slots) == [(4, 0), (4, 1), (7, 0)] and rep.passed == 1
    assert rep.rings == rep.buffers.rings == [1, 1, 1, 1, 3, 1, 1, 2, 1] and rep.period == 6
    assert [len(r) for r in rep.buffers.acquire()] == rep.rings
    assert rep.source(0, 0) == Source(None, 0, 0) and rep.source(1, 0) == Source(None, 1, 0)
    assert rep.source(1, 1) == Source(None, 0, 0)  # iteration 1's P_prev: the block's P
    for i in range(1, 13):
        assert rep.source(0, i) == Source((i - 1) % 3, 4, 0)
        assert rep.source(2, i) == Source((i - 1) % 2, 7, 8)
        if i >= 2:
            assert rep.source(1, i) == Source((i - 2) % 3, 4, 0)
            # what iteration i reads of buffer 4 is not the copy it writes
            assert i % 3 not in {rep.source(0, i).copy, rep.source(1, i).copy}
    # inputs that only pass one another on (a swap) have no buffer to come from
    with pytest.raises(ReplayError, match="pass one another on"):
        Replay(_tape_of([("input", 1, 0), ("input", 0, 0)]))
    with pytest.raises(ReplayError, match="allocate differently"):
        Replay(tape, Replay(_tape_of([("buffer", 4, 0), ("buffer", 7, 0)])).buffers)


@needs_compiler
def test_a_kernel_wider_than_the_table_is_called_with_its_arguments_in_order(monkeypatch, tmp_path):
    """A kernel of more pointer arguments than the loop library's table (the Panda's fused step
    has 475) goes through a trampoline library built for its arity: each argument arrives in
    its place, iteration after iteration, and the library is built once and reused."""
    import ctypes

    import numpy as np

    from rnnctl.sim import pool

    monkeypatch.setenv("RNNCTL_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(replay_module, "_wide", {})
    lib = replay_module.library()
    n = int(lib.rnnctl_replay_max_args()) + 9
    # the stand-in kernel: out[i] = (int64) argument i - (int64) argument 1, for every i
    params = ", ".join(f"void* a{i}" for i in range(n))
    body = "".join(f"out[{i}] = (long long)a{i} - (long long)a1; " for i in range(n))
    src = tmp_path / "wide_kernel.cpp"
    src.write_text(f'extern "C" void kernel({params}) {{ long long* out = (long long*)a0; {body}}}\n')
    so = tmp_path / "wide_kernel.so"
    pool.build_library(src, so, with_torch=False)
    fn = ctypes.cast(ctypes.CDLL(str(so)).kernel, ctypes.c_void_p).value
    tramp = replay_module.trampoline(n)
    assert tramp == replay_module.trampoline(n) and list(replay_module._wide) == [n]
    assert replay_module.trampoline(3) == lib.rnnctl_replay_trampoline(3)  # (the table's own)
    outs = [np.zeros(n, dtype=np.int64) for _ in range(2)]
    table = np.zeros((2, n), dtype=np.uint64)  # two iterations, each one call of n arguments
    for it in range(2):
        table[it] = 1000 * (it + 1) + 8 * np.arange(n)
        table[it, 0] = outs[it].ctypes.data
    fns, tramps = np.array([fn], dtype=np.uint64), np.array([tramp], dtype=np.uint64)
    arity, nbytes = np.array([n], dtype=np.int64), np.zeros(0, dtype=np.int64)
    lib.rnnctl_replay_run(fns.ctypes.data, tramps.ctypes.data, arity.ctypes.data, 1, table.ctypes.data, 2, n, 0,
                          nbytes.ctypes.data, None)
    for it in range(2):
        want = table[it].astype(np.int64) - int(table[it, 1])
        want[0] = outs[it][0]  # (argument 0 is the output's own address)
        assert np.array_equal(outs[it][1:], want[1:]), it


@pytest.mark.slow  # compiles one iteration (the pd-only replay test's, from inductor's cache once it ran)
@needs_compiler
def test_a_configuration_that_fails_to_key_is_said_and_the_run_replays_unkept(monkeypatch, capsys, tmp_path):
    """An unforeseen failure while keying the tape's configuration (a background build's import
    once changed sys.modules under module_values: tests/test_package.py) is said in one line, and
    the run replays as it would without a tape kept on disk."""
    monkeypatch.setenv("RNNCTL_CACHE_DIR", str(tmp_path))

    def fails(self, block_args):
        raise RuntimeError("dictionary changed size during iteration")

    monkeypatch.setattr(ScanBlock, "_replay_configuration", fails)
    model, ctl = biped_and_pd()
    kw = dict(record=("theta",), record_dtype=torch.float64)
    eager = simulate(model, ctl, GaitTrajectory(), 320, 2, FaultSet.paper_case(2, 2), compile=False, **kw)
    capsys.readouterr()
    got = simulate(model, ctl, GaitTrajectory(), 320, 2, FaultSet.paper_case(2, 2), compile="scan",
                   scan_replay=True, **kw)
    said = [x for x in capsys.readouterr().err.splitlines() if "not kept on disk" in x]
    assert said == ["rnnctl: warning: sim.scan_replay: the tape is not kept on disk (its configuration could not be "
                    "keyed: RuntimeError: dictionary changed size during iteration)"]
    assert got.scan_replayed and not got.scan_replay_loaded and not (tmp_path / "replay-tapes").exists()
    assert (eager.signals["theta"] - got.signals["theta"]).abs().max() < 1e-12
