"""The closed loop as a compiled scan over blocks of steps (rnnctl.sim.scan, experimental;
``simulate(compile="scan")``, ``sim.compile=scan``) against the eager step, the reference
(float64). The scan sums in other orders than the eager step (fused kernels), so the two agree
to rounding: measured 1e-15 rad over 250 steps at beta = 0.5; 1e-12 rad is the issue's tolerance."""
import threading
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch

from rnnctl import BipedModel, ClosedLoop, ComputedTorquePD, FaultSet, GaitTrajectory, make_fault, simulate
from rnnctl.sim import compiled, kept
from rnnctl.sim.metrics import TrackingMetrics
from rnnctl.sim.scan import SCAN_BLOCK, ScanBlock
from tests.common import DT, KD, KP, assert_scan_matches_eager, biped_and_pd, dynamo_traces, seeded_net

pytest.importorskip("torch._higher_order_ops.scan")
HAVE_COMPILER = compiled.compiler_problem() is None
STEPS, B = 250, 5  # two blocks of 100 and 50 eager steps; a checkpoint at 100


def faults():  # case 2 early enough to act in 250 steps, and noisy angles from t = 0
    return FaultSet([make_fault("friction"), make_fault("mass", onset=0.3), make_fault("nonlinear", onset=0.6),
                     make_fault("sensor", noise_std=1e-3)], B)


def run(compile, **kw):
    """The compiled scan (not its replay, tests/test_replay.py) unless kw says otherwise."""
    kw.setdefault("scan_replay", False)
    model, ctl = biped_and_pd()
    # c beta <= 1 (beyond it the training law amplifies ulps: 3e-8 rad in 250 steps at beta = 1)
    net = seeded_net(B, 6, 6, 50, init="zero_output", beta=torch.tensor([0.5, 0.5, 0.4, 0.3, 0.45], dtype=torch.float64))
    return simulate(model, ctl, GaitTrajectory(), STEPS, B, faults(), net, compile=compile,
                    use_rnn=torch.tensor([False, True, True, True, True]), record_dtype=torch.float64, **kw)


class _RecordingPool(ThreadPoolExecutor):
    """The scan's thread pool, noting the threads that ran its chunks."""

    threads: set = set()

    def map(self, fn, *iterables):
        def noted(*args):
            _RecordingPool.threads.add(threading.get_ident())
            return fn(*args)

        return super().map(noted, *iterables)


@pytest.mark.slow  # compiles (about 50 s with an empty inductor cache)
@pytest.mark.skipif(not HAVE_COMPILER, reason="no C++ compiler for inductor")
def test_scan_equals_eager_and_a_resumed_scan_equals_the_uninterrupted_one(monkeypatch):
    """In chunks of 3 (the second padded with a copy of rollout 4) on two threads, two steps an
    iteration (sim.scan_unroll=2; the other scan tests run one): one compiled program for both
    chunks, the chunks run by the pool's threads."""
    from torch._dynamo.utils import counters

    from rnnctl.sim import handwritten, pool
    from rnnctl.sim import scan as scan_module

    monkeypatch.setattr(scan_module, "ThreadPoolExecutor", _RecordingPool)
    # torch.compile's own program (its sharing, inductor's cache); the one kept on disk, the
    # default: tests/test_kept.py
    monkeypatch.setattr(scan_module, "KEEP_PROGRAMS", False)
    unrolls, init = [], ScanBlock.__init__

    def noting_init(self, *args, **kw):
        init(self, *args, **kw)
        unrolls.append(self.unroll)

    monkeypatch.setattr(ScanBlock, "__init__", noting_init)

    def not_here(*a, **kw):
        raise AssertionError("the scan's blocks add the metrics' samples in their carry, not through update_block")

    monkeypatch.setattr(TrackingMetrics, "update_block", not_here)
    saved = {}
    eager = run(False)
    graphs = counters["stats"]["unique_graphs"]
    traces = dynamo_traces()
    pooled = pool.stats()["hits"]
    calls = handwritten.call_counts()
    scanned = run("scan", checkpoint_every=100, on_checkpoint=lambda k, st: saved.setdefault(k, st), scan_chunk=3,
                  threads=2, scan_unroll=2)
    calls = {op.split("::")[1]: n - calls[op] for op, n in handwritten.call_counts().items()}
    # its solve and sensitivity nest by the hand-written kernels through their C++ ops
    # (scan.HAND_SCAN), once a step in each chunk over the two blocks; the biped's closed form
    # keeps its own M and bias
    per_op = 2 * 2 * SCAN_BLOCK  # (two chunks, two blocks)
    assert calls == {"rigid_terms_call": 0, "spd_solve_call": per_op, "sensitivity_nest_call": per_op}
    assert unrolls == [2]
    assert pool.stats()["hits"] > pooled + 1000  # its buffers came from rnnctl.sim.pool (50-odd a step)
    assert scanned.compiled and scanned.compile_s > 1.0  # it compiled (an eager path would take ms)
    assert (scanned.compile_steps, eager.compile_steps) == (SCAN_BLOCK, 0)  # the compiling call ran a block
    assert counters["stats"]["unique_graphs"] == graphs + 1  # one graph for both chunks
    # ... traced once: no restart of dynamo's analysis over the shared gains (compiled._traceable)
    assert dynamo_traces() == (traces[0] + 1, traces[1])
    assert scanned.scan_chunk == 3 and scanned.threads == 2
    assert _RecordingPool.threads and threading.get_ident() not in _RecordingPool.threads
    assert_scan_matches_eager(eager, scanned)
    # resumed inside the run at a block boundary: the same blocks, the same bits; and the same
    # graph, which this second compile finds in inductor's on-disk cache (scan.CACHE_SCAN)
    hits = counters["inductor"]["fxgraph_cache_hit"]
    scan_module.SHARED_PROGRAMS.clear()  # (else it takes the program compiled above: scan.SHARED_PROGRAMS)
    resumed = run("scan", checkpoint_every=100, start_state=saved[100], scan_chunk=3, threads=2, scan_unroll=2)
    if torch._inductor.config.fx_graph_cache:  # (unless this machine turned the cache off)
        assert counters["inductor"]["fxgraph_cache_hit"] == hits + 1
    for name, v in scanned.signals.items():
        assert torch.equal(v, resumed.signals[name]), name
    assert scanned.metrics == resumed.metrics
    # torch's own allocator instead of the pool: the same program, the same bits
    monkeypatch.setattr(scan_module, "SCAN_POOL", False)
    pooled = pool.stats()["hits"]
    unpooled = run("scan", checkpoint_every=100, scan_chunk=3, threads=2, scan_unroll=2)
    assert pool.stats()["hits"] == pooled
    for name, v in scanned.signals.items():
        assert torch.equal(v, unpooled.signals[name]), name
    assert scanned.metrics == unpooled.metrics


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_COMPILER, reason="no C++ compiler for inductor")
def test_a_pd_only_scan_records_what_eager_records(monkeypatch, tmp_path):
    """No compensator: no alpha (None, as eagerly), guard counts of zero. (An empty rnnctl
    cache, so that the first run compiles whatever earlier runs on this machine kept.)"""
    monkeypatch.setenv("RNNCTL_CACHE_DIR", str(tmp_path))
    model, ctl = biped_and_pd()
    kw = dict(record=("theta", "alpha", "guard_count", "d"), record_dtype=torch.float64, scan_replay=False)
    eager = simulate(model, ctl, GaitTrajectory(), 120, 2, FaultSet.paper_case(2, 2), compile=False, **kw)
    scanned = simulate(model, ctl, GaitTrajectory(), 120, 2, FaultSet.paper_case(2, 2), compile="scan", **kw)
    assert scanned.compiled
    assert (eager.signals["theta"] - scanned.signals["theta"]).abs().max() < 1e-12
    assert torch.equal(eager.signals["alpha"], scanned.signals["alpha"])  # zeros: never written
    assert torch.equal(eager.signals["guard_count"], scanned.signals["guard_count"])
    assert (eager.signals["d"] - scanned.signals["d"]).abs().max() < 1e-9
    # A later run of the configuration in this process takes the program the first compiled
    # (the kept one it holds, rnnctl.sim.kept; scan.SHARED_PROGRAMS without it): dynamo traces
    # nothing; the run of the same loop is the first one bit for bit, and a loop of other tensor
    # values (a heavier robot, other initial angles) is its own eager run's, not the first's.
    from torch._dynamo.utils import counters

    from rnnctl.sim import scan as scan_module

    graphs, traces = counters["stats"]["unique_graphs"], dynamo_traces()
    again = simulate(model, ctl, GaitTrajectory(), 120, 2, FaultSet.paper_case(2, 2), compile="scan", **kw)
    heavy = model.with_mass_scale(1.3)
    hkw = dict(kw, theta0=GaitTrajectory().table(1, DT)[0] + 0.01)
    other = simulate(heavy, ComputedTorquePD(heavy, DT, KP, KD), GaitTrajectory(), 120, 2,
                     FaultSet.paper_case(2, 2), compile="scan", **hkw)
    assert again.compiled and other.compiled
    if kept.available() and scan_module.KEEP_PROGRAMS:
        assert (scanned.scan_kept, again.scan_kept, other.scan_kept) == ("stored", "held", "held")
    assert counters["stats"]["unique_graphs"] == graphs and dynamo_traces() == traces
    assert max(again.compile_s, other.compile_s) < scanned.compile_s / 10
    for name, v in scanned.signals.items():
        assert torch.equal(v, again.signals[name]), name
    other_eager = simulate(heavy, ComputedTorquePD(heavy, DT, KP, KD), GaitTrajectory(), 120, 2,
                           FaultSet.paper_case(2, 2), compile=False, **hkw)
    assert (other.signals["theta"] - scanned.signals["theta"]).abs().max() > 1e-4
    assert (other.signals["theta"] - other_eager.signals["theta"]).abs().max() < 1e-12
    assert (other.signals["d"] - other_eager.signals["d"]).abs().max() < 1e-9


def test_blocks_share_a_program_only_where_what_the_body_closes_over_is_the_same():
    """scan.SHARED_PROGRAMS: one key for two loops of one configuration; another for other
    signals, steps an iteration, batch or dtype; and a shared program that had to compile again
    for a new block (its guards failed) is shared no more. (No compile here: a stand-in program.)"""
    from torch._dynamo.utils import counters

    from rnnctl.sim import scan as scan_module

    model, ctl = biped_and_pd()

    def block(batch=2, signals=("theta",), unroll=1, m=model):
        c = ComputedTorquePD(m, DT, KP, KD) if m is not model else ctl
        return ScanBlock(ClosedLoop(m, c, GaitTrajectory().table(300, DT), batch), SCAN_BLOCK, signals=signals,
                         unroll=unroll)

    a, b = block(), block()
    assert a._share_key == b._share_key
    others = [block(signals=("theta", "e")), block(unroll=2), block(batch=3),
              block(m=BipedModel.paper(dtype=torch.float32))]
    assert len({a._share_key, *(o._share_key for o in others)}) == 1 + len(others)

    calls = []

    def recompiling(*args):  # a program whose guards refuse the new block: dynamo makes a graph
        calls.append(1)
        counters["stats"]["unique_graphs"] += 1
        return b._run_eager(*args)

    scan_module.SHARED_PROGRAMS.clear()
    key = b._share_key + (torch.get_num_threads(),)
    scan_module.SHARED_PROGRAMS[key] = recompiling
    state, ys = b(b.loop.init_state(), 0)
    assert b.shared and calls == [1] and ys["theta"].shape == (SCAN_BLOCK, 2, 6)
    assert key not in scan_module.SHARED_PROGRAMS
    scan_module.SHARED_PROGRAMS.clear()


def test_scan_without_a_compiler_runs_eagerly_after_one_line(monkeypatch, capsys):
    monkeypatch.setattr(compiled, "compiler_problem", lambda: "no usable C++ compiler (g++ not found)")
    res = run("scan")
    assert not res.compiled
    assert "sim.compile=scan: no usable C++ compiler" in capsys.readouterr().err
    eager = run(False)
    assert torch.equal(res.signals["theta"], eager.signals["theta"]) and res.metrics == eager.metrics


def test_scan_refuses_a_block_past_the_run_and_bad_sizes(monkeypatch):
    from rnnctl.sim import scan as scan_module

    prefetched = []
    monkeypatch.setattr(scan_module, "prefetch_vec_isa", lambda: prefetched.append(1))
    model, ctl = biped_and_pd()
    loop = ClosedLoop(model, ctl, GaitTrajectory().table(10, DT), 1)
    scan = ScanBlock(loop, 8)
    assert prefetched == [1]  # a CPU scan starts inductor's ISA probe as it is set up
    ScanBlock(loop, 8, replay="auto")
    assert prefetched == [1]  # (not where a kept replay tape may spare the compile: as one starts)
    with pytest.raises(ValueError, match="passes the run"):
        scan(loop.init_state(), 4)
    with pytest.raises(ValueError, match="block"):
        ScanBlock(loop, 0)
    assert SCAN_BLOCK == 100
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="chunk"):
            ScanBlock(loop, 8, chunk=bad)
    with pytest.raises(ValueError, match="workers"):
        ScanBlock(loop, 8, workers=0)
    with pytest.raises(ValueError, match="metrics are for 2 rollouts of 6 joints, the loop has 1 of 6"):
        ScanBlock(loop, 8, metrics=TrackingMetrics(torch.zeros(2, 0, dtype=torch.float64), DT, 0.05, 10))
    for bad in (0, 3, True):  # 3 does not divide the block of 8
        with pytest.raises(ValueError, match="scan_unroll"):
            ScanBlock(loop, 8, unroll=bad)
    assert prefetched == [1]  # (refused before any work)
    with pytest.raises(ValueError, match="scan_chunk"):
        simulate(model, ctl, GaitTrajectory(), 10, 1, scan_chunk=-2)
    for bad in (0, 3, 1.0):  # 3 does not divide the block of 100
        with pytest.raises(ValueError, match="scan_unroll must be a positive integer that divides"):
            simulate(model, ctl, GaitTrajectory(), 10, 1, scan_unroll=bad)


def test_the_scan_unrolls_as_asked_and_copies_only_what_it_must(monkeypatch):
    """One step per iteration by default, more as asked (sim.scan_unroll; a divisor of the
    block); a carry leaves the body as the tensor it is unless it is one of the inputs or an
    earlier carry; a block's outputs that share memory are copied before the next call."""
    from rnnctl.sim import scan as scan_module

    monkeypatch.setattr(scan_module, "prefetch_vec_isa", lambda: None)
    model, ctl = biped_and_pd()
    loop = ClosedLoop(model, ctl, GaitTrajectory().table(10, DT), 1)
    assert ScanBlock(loop, 8).unroll == scan_module.SCAN_UNROLL == 1 and ScanBlock(loop, 8, unroll=2).unroll == 2
    assert compiled.cold_compile_s("scan", model, unroll=2) > compiled.cold_compile_s("scan", model)
    assert compiled.cold_compile_s("step", model, unroll=2) == compiled.cold_compile_s("step", model)
    a, b, fresh = torch.zeros(3), torch.ones(3), torch.full((3,), 2.0)
    taken = [a, b]
    assert scan_module._distinct(fresh, taken) is fresh  # computed in the body: no copy
    copy = scan_module._distinct(a, taken)  # an input: a copy
    assert copy is not a and torch.equal(copy, a)
    again = scan_module._distinct(fresh, taken)  # a carry already given: a copy
    assert again is not fresh and torch.equal(again, fresh)
    shared = torch.arange(6.0)
    state, comp = scan_module._unshared([shared, shared[:3], b], 1)
    assert state[0] is shared and comp[1] is b
    assert comp[0].untyped_storage().data_ptr() != shared.untyped_storage().data_ptr()
    assert torch.equal(comp[0], shared[:3])


def test_the_default_chunk_is_the_same_bytes_in_each_dtype_and_simulate_takes_its_dtypes(monkeypatch):
    """sim.scan_chunk: null is 16 rollouts in float64 and 32 in float32 (a chunk keeps its
    sensitivity buffers in L2; docs/speed.md), and simulate passes the run's own to the scan."""
    from rnnctl import ComputedTorquePD
    from rnnctl.sim import rollout
    from rnnctl.sim import scan as scan_module

    assert scan_module.default_chunk(torch.float64) == scan_module.SCAN_CHUNK == 16
    assert scan_module.default_chunk(torch.float32) == 32
    seen = []

    def no_scan(loop, signals, setting, chunk=0, workers=1, unroll=None, package=False, replay=False, metrics=None):
        seen.append((loop.model.dtype, chunk))
        return None  # (simulate then steps eagerly, as where the scan cannot work)

    monkeypatch.setattr(rollout, "make_scan", no_scan)
    for dtype in (torch.float64, torch.float32):
        model = biped_and_pd()[0].to(dtype)
        simulate(model, ComputedTorquePD(model, DT, 0.01, 0.2), GaitTrajectory(), 3, 2, compile="scan",
                 threads=1, record=())
    assert seen == [(torch.float64, 16), (torch.float32, 32)]
    simulate(model, ComputedTorquePD(model, DT, 0.01, 0.2), GaitTrajectory(), 3, 2, compile="scan", threads=1,
             record=(), scan_chunk=5)
    assert seen[-1] == (torch.float32, 5)  # one asked for is kept


def test_a_batch_is_cut_into_as_few_equal_chunks_as_the_chunk_allows(monkeypatch):
    """33 rollouts, chunks of at most 32: two of 17 (the second padded by one copy of the last
    rollout), not 32 and 1 padded to 32. Each chunk is its rollouts' own slice of the loop."""
    from rnnctl.sim import scan as scan_module

    monkeypatch.setattr(scan_module, "prefetch_vec_isa", lambda: None)
    assert [scan_module.scan_chunk_size(b, 32) for b in (1, 32, 33, 64, 65, 1000, 1024)] == [1, 32, 17, 32, 22, 32, 32]
    assert [scan_module.scan_chunks(b, 32) for b in (1, 32, 33, 64, 65, 1000, 1024)] == [1, 1, 2, 2, 3, 32, 32]
    assert scan_module.scan_chunk_size(33, 0) == 33 and scan_module.scan_chunks(33, 0, cores=2) == 1
    # fewer chunks than cores: cut further, one a core, down to SCAN_SPLIT_MIN (8) rollouts
    assert [scan_module.scan_chunks(b, 32, cores=2) for b in (1, 15, 16, 32, 33, 1024)] == [1, 1, 2, 2, 2, 32]
    assert scan_module.scan_chunk_size(32, 32, cores=2) == 16 and scan_module.scan_chunks(64, 32, cores=8) == 8
    # on several cores a multiple of them, where chunks stay of 8 or more: 65 on two, 4 x 17
    assert [scan_module.scan_chunks(b, 32, cores=2) for b in (65, 129, 1025)] == [4, 6, 34]
    assert scan_module.scan_chunks(65, 32, cores=1) == 3 and scan_module.scan_chunks(17, 8, cores=2) == 3
    model, ctl = biped_and_pd()
    gains = torch.linspace(1.0, 2.0, 33, dtype=torch.float64)
    loop = ClosedLoop(model, ctl, GaitTrajectory().table(10, DT), 33, FaultSet([make_fault("sensor", bias=gains)], 33))
    scan = ScanBlock(loop, 8, chunk=32)
    assert scan.chunk == 17 and len(scan._parts) == 2
    (i0, _, n0, _), (i1, part1, n1, _) = scan._parts
    assert (n0, n1) == (17, 16) and i0.tolist() == list(range(17)) and i1.tolist() == list(range(17, 33)) + [32]
    assert torch.equal(part1.faults.faults[0]._bias, gains[i1])  # the chunk's own rollouts' faults
    two = ScanBlock(loop.select(torch.arange(32)), 8, chunk=32, workers=2)  # 32 on two threads: 16 each
    assert two.chunk == 16 and [p[2] for p in two._parts] == [16, 16] and two.workers == 2


def test_the_scan_is_built_with_options_this_inductor_has(monkeypatch):
    """The scan's options (cpp_wrapper, the two-file build with the wrapper at -O2, the fused
    multiply-adds, the cache mark) reach torch.compile whole on the pinned torch: inductor_options drops only keys an
    older inductor lacks (one it does not know would fail the compile, and the scan run eagerly)."""
    from rnnctl.sim import scan as scan_module

    assert compiled.inductor_options(scan_module.SCAN_OPTIONS) == scan_module.SCAN_OPTIONS
    assert compiled.inductor_options({"no_such_option": 1, "cpp_wrapper": True}) == {"cpp_wrapper": True}
    seen = []
    real = torch.compile

    def spy(fn, **kw):
        seen.append(kw.get("options", {}))
        return real(fn, **kw)

    monkeypatch.setattr(torch, "compile", spy)
    model, ctl = biped_and_pd()
    blk = ScanBlock(ClosedLoop(model, ctl, GaitTrajectory().table(10, DT), 1), 8)
    assert seen == []  # made at its first use (with a package, never)
    blk._fn
    blk._fn
    assert len(seen) == 1
    assert seen[0]["cpp_wrapper"] is True and seen[0]["cpp_wrapper_build_separate"] is True
    assert seen[0]["aot_inductor.compile_wrapper_opt_level"] == "O2"
    assert seen[0]["unsafe_marked_cacheable_functions"] == scan_module.CACHE_SCAN
    assert seen[0]["cpp.enable_floating_point_contract_flag"] == "fast"  # (FUSED_MULTIPLY_ADDS)


def test_a_fixed_w_reaches_the_forward_laid_out_by_columns(monkeypatch):
    """A W that no step changes (train_w off) is read twice: as itself (the recurrent columns
    A_r) and as W_columns, the same values with each rollout's columns contiguous, which the
    forward's traced product reads (scan._hidden_input); each chunk gets its own rollouts' copy,
    laid out the same. The view's forward product is the network's, bit for bit, eagerly and
    in the traced forms. With train_w, W is carried and there is no copy."""
    from rnnctl import ops
    from rnnctl.sim import scan as scan_module

    monkeypatch.setattr(scan_module, "prefetch_vec_isa", lambda: None)
    model, ctl = biped_and_pd()
    B, H, X = 33, 50, 24
    net = seeded_net(B, 6, 6, H, init="paper")
    loop = ClosedLoop(model, ctl, GaitTrajectory().table(10, DT), B, None, net)
    block = ScanBlock(loop, 8, chunk=32)
    assert block._fixed == ("W", "W_columns") and "W" not in block._carried
    s = loop.init_state()
    assert all(t is net.W for t in block._block_args(s, 0)[2])  # the block's: W itself, laid out per chunk
    whole = ScanBlock(loop, 8, chunk=0)  # one chunk of the whole batch: laid out all the same
    chunks = [(block._chunk_args(i, block._block_args(s, 0))[2], p[0]) for i, p in enumerate(block._parts)]
    for fixed_t, rows in [(whole._chunk_args(0, whole._block_args(s, 0))[2], torch.arange(B))] + chunks:
        W, W_columns = fixed_t
        assert W.is_contiguous() and torch.equal(W, net.W[rows])
        assert torch.equal(W_columns, net.W[rows]) and W_columns.stride() == (H * X, 1, H)
    assert len(block._parts) == 2 and whole._parts[0][0] is None  # (so that both kinds above were checked)

    consts = scan_module._Constants(net)
    view = scan_module._view(consts, block._carried + block._fixed, tuple(getattr(net, n) for n in block._carried)
                             + scan_module.laid_out(block._fixed, block._block_args(s, 0)[2]))
    x = torch.randn(B, X, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    assert torch.equal(view._hidden_input(x), net._hidden_input(x))  # eager: W itself, the library product
    with ops.traced_forms():
        traced = view._hidden_input(x)
        assert torch.equal(traced, net._hidden_input(x))  # the same sums, in the same order
        view.W = torch.zeros_like(view.W)
        assert torch.equal(view._hidden_input(x), traced)  # read from W_columns, not W
    assert (traced - net._hidden_input(x)).abs().max() < 1e-13  # and the library's, to rounding

    trained = seeded_net(B, 6, 6, H, init="paper", train_w=True, lr_w=0.1)
    carried = ScanBlock(ClosedLoop(model, ctl, GaitTrajectory().table(10, DT), B, None, trained), 8, chunk=32)
    assert "W" in carried._carried and carried._fixed == ()


def test_a_scan_auto_chose_falls_back_like_one_asked_for(monkeypatch, capsys):
    """sim.compile=auto where the cost model picks the scan: the scan path runs (its warning
    names auto) and, without a compiler, the run is the eager one."""
    monkeypatch.setattr(compiled, "choose_mode", lambda *a, **k: ("scan", "auto: test"))  # (plan_run's)
    monkeypatch.setattr(compiled, "compiler_problem", lambda: "no usable C++ compiler (g++ not found)")
    res = run("auto")
    assert not res.compiled and "sim.compile=auto: no usable C++ compiler" in capsys.readouterr().err
    assert torch.equal(res.signals["theta"], run(False).signals["theta"])


def panda_runs(path: str) -> None:
    """The generic robot (robot=panda: RigidBodyModel from MJCF) eagerly and through the scan:
    the three case-2 faults and noisy angles, 200 steps (two blocks); torch.saves both runs'
    angles, RNN torques, divergence steps and metrics to path (the background check below).
    The networks also train W (train_w), so that the scan carries W here, where the biped's
    test above reads a fixed one (scan.carried_names); with lr_w = 1 the trained W moves the
    angles by about 8e-5 rad in 200 steps, far above the 1e-12 rad tolerance."""
    from rnnctl import ComputedTorquePD, Friction, MassFault, NonlinearFault, SensorFault, gains_from_frequency
    from rnnctl.robots import make_robot
    from rnnctl.sim import handwritten, nest, rigid
    from rnnctl.sim import replay as replay_module

    torch.set_default_dtype(torch.float64)
    called = set()  # what the replays' tapes call, compiled or loaded from disk (Tape.names)
    init = replay_module.Replay.__init__

    def noted(self, tape, *a, **kw):
        called.update(tape.names)
        init(self, tape, *a, **kw)

    replay_module.Replay.__init__ = noted  # (this process's own: a background run)
    model = make_robot("panda")
    ctl = ComputedTorquePD(model, DT, *gains_from_frequency(20.0, 1.0, DT))
    traj = GaitTrajectory(tuple(model.home().tolist()), (0.3,) * model.n)
    out = {}
    for compile, replay in ((False, "auto"), ("scan", "auto"), ("scan", False)):
        fs = FaultSet([Friction(), MassFault(links=(-1,), factor=2.0, onset=0.3),
                       NonlinearFault(joints=(4, 6), onset=0.6), SensorFault(noise_std=1e-3)], 2, robot=model)
        net = seeded_net(2, model.n, model.n, 50, init="zero_output", beta=0.3, train_w=True, lr_w=1.0)
        counts = handwritten.call_counts()
        r = simulate(model, ctl, traj, 200, 2, fs, net, compile=compile, record=("theta", "tauc"),
                     record_dtype=torch.float64, scan_replay=replay)
        calls = {op: n - counts[op] for op, n in handwritten.call_counts().items()}  # (the compiled scan's C++ ops)
        out[str(compile) + ("" if replay else "_unreplayed")] = {
            "theta": r.signals["theta"], "tauc": r.signals["tauc"], "compiled": r.compiled, "calls": calls,
                             "replayed": r.scan_replayed, "refused": r.scan_replay_refused,
                             "nest_called": nest.OP in called, "rigid_called": rigid.OP in called,
                             "diverged_step": r.diverged_step, "mse": [m["mse"] for m in r.metrics],
                             "recovery_time": [m["recovery_time"] for m in r.metrics]}
    torch.save(out, path)


@pytest.mark.slow  # compiles the Panda's scan: 2-3 minutes with an empty inductor cache, in the background
@pytest.mark.skipif(not HAVE_COMPILER, reason="no C++ compiler for inductor")
@pytest.mark.background("tests.test_scan:panda_runs")
def test_the_panda_scans_as_it_steps_eagerly(background_result):
    eager, scanned = background_result["False"], background_result["scan"]
    assert scanned["compiled"] and not eager["compiled"]
    # (neither eagerly nor replayed are the C++ ops called: the replay calls the kernels itself)
    assert not any(eager["calls"].values()) and not any(scanned["calls"].values())
    # sim.scan_replay=auto (the default): the rigid-body model's traced step has no library
    # products (rnnctl.ops), so its scan is replayed. (Its traced rigid-body terms made one
    # kernel of 475 arguments, more than the replay's own table holds; with them written by
    # hand, below, the widest has 65: test_replay checks a kernel wider than the table.)
    assert scanned["replayed"] and scanned["refused"] is None
    # its iteration calls the hand-written sensitivity nest (rnnctl.sim.nest, here for 7
    # joints) and the hand-written M and bias (rnnctl.sim.rigid: the controller's nominal
    # Panda and the true one, heavier from 0.3 s), whose kernels the replay calls as inductor's
    assert scanned["nest_called"] and scanned["rigid_called"]
    assert (eager["theta"] - scanned["theta"]).abs().max() < 1e-12  # rad
    ref = eager["tauc"]
    assert (ref - scanned["tauc"]).abs().max() <= 1e-9 * max(1.0, ref.abs().max().item())  # N m
    assert torch.equal(eager["diverged_step"], scanned["diverged_step"]) and bool((eager["diverged_step"] < 0).all())
    assert scanned["mse"] == pytest.approx(eager["mse"], rel=1e-10) and None not in eager["mse"]
    assert scanned["recovery_time"] == eager["recovery_time"]
    # sim.scan_replay=false: the compiled scan, which calls the same kernels through their C++
    # ops (rnnctl.sim.handwritten.CALL_OPS, scan.HAND_SCAN) in every step of its C++ loop: two
    # blocks of 100 steps, one chunk; M and the bias twice a step (the nominal and the true
    # robot), one solve and one nest
    unreplayed = background_result["scan_unreplayed"]
    assert unreplayed["compiled"] and not unreplayed["replayed"]
    assert unreplayed["calls"] == {"rnnctl::rigid_terms_call": 400, "rnnctl::spd_solve_call": 200,
                                   "rnnctl::sensitivity_nest_call": 200}
    assert (eager["theta"] - unreplayed["theta"]).abs().max() < 1e-12  # rad
    assert (ref - unreplayed["tauc"]).abs().max() <= 1e-9 * max(1.0, ref.abs().max().item())
    assert torch.equal(eager["diverged_step"], unreplayed["diverged_step"])
    assert unreplayed["mse"] == pytest.approx(eager["mse"], rel=1e-10)
    assert unreplayed["recovery_time"] == eager["recovery_time"]


def test_the_app_says_how_the_scan_cuts_the_batch(compose_cfg, tmp_path, monkeypatch, capsys):
    """sim.compile=scan sim.scan_chunk=2 on 3 rollouts: the header names the chunks and the
    threads taking them (no more than the chunks); without a compiler the run is eager."""
    from rnnctl.experiments.app import run as run_app
    from rnnctl.sim import scan as scan_module

    monkeypatch.setattr(compiled, "compiler_problem", lambda: "no usable C++ compiler (g++ not found)")
    monkeypatch.setattr(scan_module, "REPLAY_TAPES", False)  # (a kept tape would need no compiler: test_replay.py)
    cfg = compose_cfg("sim.compile=scan", "sim.scan_chunk=2", "sweep.seeds=2", "sim.steps=120", "sim.threads=8",
                      "experiment.plots=false", "sim.progress=false")
    run_app(cfg, tmp_path)
    out = capsys.readouterr()
    assert "2 thread(s), compiled scan in 2 chunks of 2" in out.out.splitlines()[0]
    assert "sim.compile=scan: no usable C++ compiler" in out.err
