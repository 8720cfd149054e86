"""sim.compile: the compiled step against the eager one, the choice of auto, the fallbacks."""
import os
import subprocess
import sys
import textwrap

import pytest
import torch

import rnnctl.sim.compiled as compiled
from rnnctl import ops
from rnnctl.robots.biped import BipedModel
from rnnctl.control.compensator import RNNCompensator
from rnnctl.sim.compiled import choose_compile, choose_mode, compiler_problem, normalize_setting
from rnnctl.experiments.config import ConfigError, SimConfig
from rnnctl.control.controller import ComputedTorquePD
from rnnctl.sim.faults import (ActuatorLoss, FaultSet, Friction, MassFault, NonlinearFault, SensorFault,
                           TorqueBias)
from rnnctl.sim.rollout import simulate
from rnnctl.sim.trajectory import GaitTrajectory
from tests.common import DT, KD, KP, biped_and_pd, dynamo_traces

HAVE_COMPILER = compiler_problem() is None
needs_compiler = pytest.mark.skipif(not HAVE_COMPILER, reason="no C++ compiler for inductor here")


def run(B, faults, compile, steps=200, beta=0.5, use_rnn=True, **comp_kw):
    model, ctl = biped_and_pd()
    comp = RNNCompensator(6, 6, 50, batch=B, beta=beta, generator=[torch.Generator().manual_seed(s) for s in range(B)],
                          **comp_kw)
    res = simulate(model, ctl, GaitTrajectory(), steps, B, FaultSet(faults, B), comp, use_rnn=use_rnn,
                   record=("theta", "tauc", "alpha", "r"), compile=compile)
    return res, comp


def case2_early(B):
    """The three case-2 faults, all inside 200 steps (1 s), with per-rollout onsets."""
    return [Friction(), MassFault(onset=torch.linspace(0.2, 0.4, B)), NonlinearFault(onset=torch.linspace(0.5, 0.7, B))]


@pytest.mark.slow
@needs_compiler
def test_compiled_equals_eager_case2(monkeypatch):
    """float64 theta of the compiled loop equals the eager loop's to 1e-12 rad over 200 steps
    with friction, the mass fault and F all acting (onsets per rollout), PD-only rollouts
    sharing the batch. (torch.compile's program, traced here: not one kept on disk, which the
    test below loads.)"""
    from torch._dynamo.utils import counters

    monkeypatch.setattr(compiled, "KEEP_STEPS", False)
    B = 4
    use = torch.tensor([True, True, True, False])
    eager, comp_e = run(B, case2_early(B), False, use_rnn=use)
    graphs = counters["stats"]["unique_graphs"]
    traces = dynamo_traces()
    comp, comp_c = run(B, case2_early(B), True, use_rnn=use)
    assert comp.compiled and not eager.compiled and comp.compile_s > 0
    assert (comp.compile_steps, eager.compile_steps) == (1, 0)  # the compiling call ran one step
    # torch's own counter: dynamo traced a graph for this run (a 'compiled' flag alone proves nothing)
    assert counters["stats"]["unique_graphs"] > graphs
    # ... in one trace: no restart of dynamo's analysis over the shared gains (compiled._traceable)
    assert dynamo_traces() == (traces[0] + 1, traces[1])
    th_e, th_c = eager.signals["theta"], comp.signals["theta"]
    assert (th_e - th_c).abs().max() <= 1e-12
    # ... and that graph is what ran: the fused kernels sum in another order, so the angles
    # differ from eager's in the last bits somewhere (measured: 9e-16 rad), never bit for bit.
    assert not torch.equal(th_e, th_c)
    assert (eager.final_state.theta - comp.final_state.theta).abs().max() <= 1e-12
    # Everything else the run produced, at the same tolerance scaled to its size.
    for name in ("tauc", "alpha", "r"):
        a, b = eager.signals[name], comp.signals[name]
        assert (a - b).abs().max() <= 1e-10 * max(1.0, float(a.abs().max())), name
    assert torch.allclose(comp_e.V, comp_c.V, rtol=0, atol=1e-10)
    assert torch.equal(comp_e.guard_count, comp_c.guard_count)
    for me, mc in zip(eager.metrics, comp.metrics):
        assert mc["mse"] == pytest.approx(me["mse"], rel=1e-9, abs=0)
    # The mass fault and F acted inside the 200 steps: without them the PD rollout ends elsewhere.
    friction_only, _ = run(B, [Friction()], False, use_rnn=use)
    assert float((friction_only.signals["theta"][-1, 3] - th_e[-1, 3]).abs().max()) > 1e-4


@pytest.mark.slow
@needs_compiler
def test_compiled_equals_eager_sensor_actuator_bias_and_divergence():
    """The other fault hooks (noisy sensor, actuator loss, torque bias) in gated form, and a
    rollout that diverges mid-run (frozen at the same step compiled and eager)."""
    B = 3
    faults = [Friction(), SensorFault(onset=0.1, bias=0.002, noise_std=1e-4), ActuatorLoss(onset=0.3),
              TorqueBias(onset=torch.tensor([0.2, 0.4, 0.05]), bias=torch.tensor([1.0, 2.0, 5e4]))]
    eager, _ = run(B, faults, False, steps=120)
    comp, _ = run(B, faults, True, steps=120)
    assert comp.compiled
    assert torch.equal(eager.diverged, comp.diverged) and bool(eager.diverged[2]) and not bool(eager.diverged[0])
    assert torch.equal(eager.diverged_step, comp.diverged_step)
    assert (eager.signals["theta"] - comp.signals["theta"]).abs().max() <= 1e-12


def test_ops_fusable_forms_match_the_library_calls():
    """The traced forms of rnnctl.ops (what torch.compile sees) against BLAS/LAPACK, run eagerly."""
    g = torch.Generator().manual_seed(0)
    A, Bm = torch.randn(5, 6, 7, generator=g), torch.randn(5, 7, 3, generator=g)
    x = torch.randn(5, 7, generator=g)
    R = torch.randn(5, 6, 6, generator=g)
    M = R @ R.transpose(1, 2) + 6 * torch.eye(6)
    rhs = torch.randn(5, 6, generator=g)
    wide, x_wide = torch.randn(5, 3, ops.UNROLL_MAX + 6, generator=g), torch.randn(5, ops.UNROLL_MAX + 6, generator=g)
    eager = (ops.matmul(A, Bm), ops.matvec(A, x), ops.matvec(wide, x_wide), ops.dot(x, x), ops.solve_spd(M, rhs))
    orig = ops.tracing
    try:
        ops.tracing = lambda: True
        # matvec: unrolled over the 7 columns, summed over the wide matrix's (two forms)
        fused = (ops.matmul(A, Bm), ops.matvec(A, x), ops.matvec(wide, x_wide), ops.dot(x, x),
                 ops.solve_spd(M, rhs))
        bad = M.clone()
        bad[1, 2, 2] = -1.0  # not positive definite: its row alone is non-finite
        x_bad = ops.solve_spd(bad, rhs)
    finally:
        ops.tracing = orig
    for a, b in zip(eager, fused):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-13)
    assert torch.allclose(M @ fused[4].unsqueeze(-1), rhs.unsqueeze(-1), rtol=0, atol=1e-12)
    assert not bool(torch.isfinite(x_bad[1]).all()) and bool(torch.isfinite(x_bad[[0, 2, 3, 4]]).all())


def test_ops_stored_makes_inductor_store_a_value_its_consumers_would_recompute(monkeypatch):
    """ops.stored: eagerly x itself; compiled, the per-row scalar a (a sqrt and a division) that
    a (B, N) update uses is written once into a (B,) buffer of its own, where without it
    inductor inlines a into the update's loop (computed again for every vector of the row), as
    it did with the conic rate in the network's update of V. The results are the same."""
    from torch._inductor.utils import run_and_get_code

    q = torch.rand(5, dtype=torch.float64) + 0.5
    P = torch.randn(5, 300, dtype=torch.float64)
    assert ops.stored(q) is q

    def update(q, P):
        a = ops.stored(torch.sqrt(q) / (1 + q))
        return P + a[:, None] * P

    want = P + (torch.sqrt(q) / (1 + q))[:, None] * P
    wrappers = {}
    for on in (True, False):
        monkeypatch.setattr(ops, "STORED", on)
        torch._dynamo.reset()
        got, code = run_and_get_code(torch.compile(update, fullgraph=True, dynamic=False), q, P)
        assert torch.allclose(got, want, rtol=1e-15, atol=0)
        wrappers[on] = "\n".join(code)
    torch._dynamo.reset()
    row_buffer = "empty_strided_cpu((5, ), (1, ), torch.float64)"
    assert row_buffer in wrappers[True] and row_buffer not in wrappers[False]


def test_ops_einsum_traced_form_and_the_rigid_body_terms_through_it():
    """ops.einsum's traced form (a broadcast product and a sum) against torch.einsum, for the
    contractions the rigid-body model makes and two more; a form it does not take is refused
    with a message naming what it takes; the Panda's M and bias through the traced forms against
    the eager ones (library products), float64."""
    from rnnctl.robots import make_robot

    g = torch.Generator().manual_seed(0)
    cases = (("bd,Bdxy->Bbxy", (8, 8), (5, 8, 6, 6)), ("Bix,Bjx->Bij", (5, 7, 6), (5, 7, 6)),
             ("bi,Bix->Bbx", (8, 7), (5, 7, 6)), ("ij,jk->ki", (3, 4), (4, 2)), ("ij,kl->ijkl", (2, 3), (4, 5)))
    for eq, sa, sb in cases:
        a = torch.randn(*sa, generator=g, dtype=torch.float64)
        b = torch.randn(*sb, generator=g, dtype=torch.float64)
        with ops.traced_forms():
            got = ops.einsum(eq, a, b)
        want = torch.einsum(eq, a, b)
        assert got.shape == want.shape and torch.allclose(got, want, rtol=1e-12, atol=1e-13), eq
    with ops.traced_forms(), pytest.raises(ValueError, match="ops.einsum's traced form takes"):
        ops.einsum("...ij,jk->...ik", torch.ones(2, 3, 4), torch.ones(4, 5))
    model = make_robot("panda", dtype=torch.float64)
    q = torch.randn(6, model.n, generator=g, dtype=torch.float64)
    qd = torch.randn(6, model.n, generator=g, dtype=torch.float64)
    scale = 1 + torch.rand(6, model.n_links, generator=g, dtype=torch.float64)
    M, bias = model.terms(q, qd, scale)
    with ops.traced_forms():
        M_t, bias_t = model.terms(q, qd, scale)
    assert torch.allclose(M_t, M, rtol=1e-12, atol=1e-12) and torch.allclose(bias_t, bias, rtol=1e-12, atol=1e-11)


def test_auto_never_compiles_the_projects_runs():
    # The default run (33 rollouts), the sweeps (224, 448) and a large batch, on the threads
    # sim.threads=auto gives them on 2 cores: a compile would not pay (rnnctl/sim/compiled.py).
    for B, steps in ((33, 1000), (224, 1000), (448, 1000), (4096, 1000), (1, 1000)):
        threads = 2 if B >= 256 else 1
        assert choose_mode("auto", B, steps, threads=threads, scan_threads=min(2, -(-B // 32)))[0] == "eager", B
        if B < 4096:  # (on one thread 4096 x 1000 is near the line where the scan pays)
            assert choose_compile("auto", B, steps)[0] is False, B
    on, why = choose_compile("auto", 1, 200_000)
    assert on and "saves" in why
    assert choose_compile("auto", 1, 200_000, device="cuda")[0] is False
    assert choose_compile(True, 33, 10)[0] and not choose_compile("false", 1, 10**7)[0]
    assert choose_mode("scan", 4096, 10)[0] == "scan" and choose_mode(True, 4096, 10)[0] == "step"


def test_auto_takes_the_path_that_ends_soonest_among_those_that_pay(monkeypatch):
    """Over a grid of runs: auto's mode is eager unless a compiled path saves AUTO_MARGIN of
    its cold compile, and then the one whose run plus cold compile is the shortest; the
    compiled step only on one thread; a rigid-body robot's longer compile makes it more
    careful (its cold compile, RIGID_SCAN_COLD_COMPILE_S, is the longer)."""
    from types import SimpleNamespace

    from rnnctl.sim.compiled import AUTO_MARGIN, cold_compile_s, estimate_step_s

    def grid(replay: bool = False) -> set:
        seen = set()
        for B in (1, 4, 16, 33, 64, 256, 1024, 4096):
            for steps in (1000, 10_000, 42_500, 56_000, 100_000, 10**6):
                for threads in (1, 2):
                    eager = steps * estimate_step_s("eager", B, threads)
                    runs = {"scan": steps * estimate_step_s("replay" if replay else "scan", B, threads)}
                    if threads == 1:
                        runs["step"] = steps * estimate_step_s("step", B)
                    cold = {m: cold_compile_s(m, replay=replay) for m in runs}
                    paying = {m: r + cold[m] for m, r in runs.items() if eager - r >= AUTO_MARGIN * cold[m]}
                    want = min(paying, key=paying.get) if paying else "eager"
                    got = choose_mode("auto", B, steps, threads=threads, replay=replay)[0]
                    assert got == want, (B, steps, threads, replay)
                    seen.add(got)
        return seen

    # As measured, the replayed scan runs faster than the compiled step at every B and compiles
    # about as long: the step never ends first. The compiled scan not replayed compiles half as
    # long again as the step (on the Zen 1 VM, 2026-12-22), so for one rollout the step pays
    # first over a range of lengths (100,000 steps of the grid). With a replay that compiled for
    # 10 minutes the step would end first there too.
    assert grid(replay=True) == {"eager", "scan"} and grid() == {"eager", "step", "scan"}
    assert choose_mode("auto", 1, 100_000)[0] == "step" and choose_mode("auto", 1, 100_000, replay=True)[0] == "scan"
    monkeypatch.setattr(compiled, "REPLAY_COLD_COMPILE_S", 600.0)
    assert grid(replay=True) == {"eager", "step", "scan"}
    monkeypatch.undo()
    # The replayed scan (the biped's, under sim.scan_replay=auto) pays tens of thousands of
    # steps sooner than the compiled scan: 75,000 steps of one rollout compile only replayed
    # (without the replay the compiled step would be taken, from about 82,000 steps).
    assert choose_mode("auto", 1, 75_000, replay=True)[0] == "scan" and choose_mode("auto", 1, 75_000)[0] == "eager"
    assert all(estimate_step_s("replay", B, n) < estimate_step_s("scan", B, n) for B in (1, 16, 1024) for n in (1, 2))
    assert choose_mode("auto", 1, 10**6)[0] == "scan" and choose_mode("auto", 1, 10**6, threads=2)[0] == "scan"
    assert estimate_step_s("scan", 33) < estimate_step_s("scan", 64)  # 33: two chunks of 17, not 32 + 32
    panda, big = SimpleNamespace(n=7), SimpleNamespace(n=14)
    assert cold_compile_s("scan", panda) > cold_compile_s("scan") and cold_compile_s("scan", big) == 4 * cold_compile_s(
        "scan", panda)
    # (not replayed: the Panda's compiled scan and step compile longer than the biped's)
    assert choose_mode("auto", 1, 130_000)[0] != "eager" and choose_mode("auto", 1, 130_000, robot=panda)[0] == "eager"
    with pytest.raises(ValueError, match="mode"):
        estimate_step_s("jit", 1)
    with pytest.raises(ValueError, match="auto"):
        normalize_setting("maybe")


def test_plan_run_gives_the_threads_of_the_mode_it_chose():
    """plan_run (what simulate and the app's header both use): the scan's threads take its
    chunks (never more threads than chunks), the eager step's are choose_threads'; threads=None
    leaves torch's count."""
    from rnnctl.sim.compiled import plan_run

    assert plan_run("auto", 2, 64, 10**6)[::2] == ("scan", 2)  # four chunks of 16, the threads taking them in turn
    assert plan_run("auto", 2, 16, 10**6)[::2] == ("scan", 2)  # one chunk of 16, cut in two for two threads
    assert plan_run("auto", 2, 15, 10**6)[::2] == ("scan", 1)  # (not into chunks of fewer than 8)
    assert plan_run("auto", 2, 64, 1000)[::2] == ("eager", 2)  # (2 asked for: 2, as choose_threads)
    assert plan_run("false", "1", 4096, 10**6)[::2] == ("eager", 1)
    assert plan_run("scan", 3, 4096, 10, chunk=0)[::2] == ("scan", 1)  # chunk 0: the batch in one piece
    assert plan_run("auto", None, 1, 1000)[2] == torch.get_num_threads()
    # sim.scan_replay: every robot's scan is costed replayed under auto and true (the biped's
    # and the rigid-body model's traced steps have no library products), none under false
    from types import SimpleNamespace

    from rnnctl.sim.compiled import replay_expected

    biped = biped_and_pd()[0]
    assert replay_expected("auto", biped) and replay_expected(True, biped) and not replay_expected(False, biped)
    assert replay_expected("auto", SimpleNamespace(n=7)) and replay_expected("auto", None)
    assert not replay_expected(False, SimpleNamespace(n=7))
    assert plan_run("auto", 1, 1, 75_000, robot=biped, replay="auto").mode == "scan"
    assert plan_run("auto", 1, 1, 75_000, robot=biped, replay=False).mode == "eager"


def test_config_key():
    assert SimConfig().compile == "auto" and SimConfig(compile=True).compile == "true"
    assert SimConfig(compile="scan").compile == "scan"
    with pytest.raises(ConfigError, match="sim.compile must be auto, true, false or scan"):
        SimConfig(compile="fast")


def test_no_compiler_falls_back_with_one_line(monkeypatch, capsys):
    monkeypatch.setattr(compiled, "compiler_problem", lambda: "no usable C++ compiler (g++ not found)")
    faults = [Friction()]
    res, _ = run(2, faults, True, steps=30)
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["rnnctl: warning: sim.compile: no usable C++ compiler (g++ not found); running eagerly"]
    eager, _ = run(2, faults, False, steps=30)
    assert not res.compiled and torch.equal(res.signals["theta"], eager.signals["theta"])


def test_failing_compile_falls_back_with_one_line(monkeypatch, capsys):
    def broken(self, s, k):
        raise RuntimeError("inductor: C++ compile failed\nlong log ...")

    monkeypatch.setattr(compiled, "compiler_problem", lambda: None)
    monkeypatch.setattr(compiled.CompiledStep, "__call__", broken)
    res, _ = run(2, [Friction()], True, steps=30)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rnnctl: warning: torch.compile failed (RuntimeError: inductor: C++ "
                                               "compile failed); running eagerly")
    eager, _ = run(2, [Friction()], False, steps=30)
    assert not res.compiled and torch.equal(res.signals["theta"], eager.signals["theta"])


@pytest.mark.slow
def test_a_machine_without_a_compiler(tmp_path):
    """In a process whose PATH holds no C++ compiler, compile=True warns once and runs eagerly."""
    code = textwrap.dedent("""
        import torch
        from rnnctl import BipedModel, ComputedTorquePD, FaultSet, GaitTrajectory, gains_from_frequency, simulate
        from rnnctl.sim.compiled import compiler_problem
        assert compiler_problem() is not None
        m = BipedModel.paper()
        res = simulate(m, ComputedTorquePD(m, 0.005, *gains_from_frequency(20.0, 1.0, 0.005)), GaitTrajectory(), 20,
                       1, FaultSet.paper_case(1, 1), None, record=(), compile=True)
        print("compiled", res.compiled)
    """)
    env = {k: v for k, v in os.environ.items() if k not in ("CXX", "CC")}
    env["PATH"] = str(tmp_path)  # an empty directory: no g++, no c++, no clang++
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "compiled False"
    warnings = [line for line in p.stderr.splitlines() if line.startswith("rnnctl:")]
    assert len(warnings) == 1 and "no usable C++ compiler" in warnings[0] and "running eagerly" in warnings[0]


@needs_compiler
def test_the_vector_isa_probe_runs_once_in_the_background():
    """compiled.prefetch_vec_isa, in a fresh process (where inductor has not probed yet): the
    probe runs on another thread and fills inductor's cache, so that the compile that needs it
    reads it; once it has run, nothing more is started. The thread imports no module (the
    caller's thread imported them): imports racing the compile's own can fail."""
    code = textwrap.dedent("""
        import sys, threading
        from torch._inductor import cpu_vec_isa
        from rnnctl.sim.compiled import prefetch_vec_isa
        probe = cpu_vec_isa.valid_vec_isa_list
        assert probe.cache_info().currsize == 0
        thread = prefetch_vec_isa()
        assert thread is not None and thread is not threading.current_thread()
        started = set(sys.modules)
        thread.join(120)
        assert not thread.is_alive()
        assert set(sys.modules) == started, sorted(set(sys.modules) - started)  # none imported on the thread
        info = probe.cache_info()
        print(info.currsize, info.misses, prefetch_vec_isa() is None, probe() == probe(), probe.cache_info().misses)
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["1", "1", "True", "True", "1"]  # probed once, by the thread; then only read


@pytest.mark.slow
@needs_compiler
class _FakeBuilder:
    """A stand-in for inductor's CppBuilder: build() notes its thread and, for the two compiles,
    waits at a barrier that only two builds running at once pass."""

    def __init__(self, path, barrier=None, log=None):
        self.path, self.barrier, self.log = str(path), barrier, log

    def get_target_file_path(self):
        return self.path

    def build(self):
        import threading

        if self.barrier is not None:
            self.barrier.wait(timeout=10)  # BrokenBarrierError unless the other compile runs meanwhile
        self.log.append((os.path.basename(self.path), threading.get_ident()))
        open(self.path, "w").close()


def test_the_two_cpp_files_compile_at_once_then_link(tmp_path, monkeypatch):
    """parallel_cpp_build: inductor's build worker is replaced while it lasts (and restored);
    the wrapper's and the kernels' compiles of a three-step build run at the same time (a
    barrier of two would break otherwise), the link after both; a built file is not rebuilt."""
    import threading

    from torch._inductor import codecache

    monkeypatch.setattr(compiled, "usable_cores", lambda: 2)  # (on one core it leaves inductor's worker)
    original = codecache._worker_compile_cpp
    with compiled.parallel_cpp_build():
        assert codecache._worker_compile_cpp is compiled._compile_two_then_link
    assert codecache._worker_compile_cpp is original
    log, barrier = [], threading.Barrier(2)
    three = [_FakeBuilder(tmp_path / "main.o", barrier, log), _FakeBuilder(tmp_path / "kernels.o", barrier, log),
             _FakeBuilder(tmp_path / "lib.so", None, log)]
    compiled._compile_two_then_link(str(tmp_path / "lock"), three)
    assert sorted(n for n, _ in log[:2]) == ["kernels.o", "main.o"] and log[2][0] == "lib.so"
    assert log[0][1] != log[1][1]  # two threads
    log.clear()
    compiled._compile_two_then_link(str(tmp_path / "lock"), three)  # all built: nothing runs
    assert log == []
    one = [_FakeBuilder(tmp_path / "header.gch", None, log)]
    compiled._compile_two_then_link(str(tmp_path / "lock"), one)  # any other build: as inductor's own
    assert [n for n, _ in log] == ["header.gch"]


def test_aotinductors_objects_compile_at_once_and_the_link_waits_for_them(monkeypatch):
    """parallel_object_builds (the package's build): inductor's CppBuilder.build, patched while it
    lasts (and restored); two compile-only builds asked for one after the other run at the same
    time (a barrier of two breaks otherwise), the next other build (the link) after both, a build
    of another thread as before; a failed compile is raised."""
    import threading

    from torch._inductor.cpp_builder import CppBuilder

    log, barrier = [], threading.Barrier(2)

    def build(self):
        if self._compile_only and self.name != "weights.o":
            barrier.wait(timeout=10)
        if self.name == "broken.o":
            raise RuntimeError("C++ compile error")
        log.append((self.name, threading.get_ident()))

    class Fake:
        def __init__(self, name):
            self.name, self._compile_only = name, name.endswith(".o")  # (as CppBuilder sets them)
            self._sources_args = name.replace(".o", ".cpp") if name != "weights.o" else "weights.S"

    from torch._inductor.cpp_builder import CppTorchOptions

    real = CppBuilder(name="k", sources="/tmp/k.cpp", output_dir="/tmp", BuildOption=CppTorchOptions(compile_only=True))
    assert real._compile_only is True and real._sources_args.split() == ["/tmp/k.cpp"]  # what the patch reads
    monkeypatch.setattr(compiled, "usable_cores", lambda: 2)
    monkeypatch.setattr(CppBuilder, "build", build)
    with compiled.parallel_object_builds():
        CppBuilder.build(Fake("wrapper.o"))
        CppBuilder.build(Fake("kernels.o"))
        CppBuilder.build(Fake("weights.o"))  # (an assembler file: after both, on this thread)
        CppBuilder.build(Fake("lib.so"))
        other = threading.Thread(target=CppBuilder.build, args=(Fake("probe.so"),))
        other.start()
        other.join()
    assert CppBuilder.build is build
    assert sorted(n for n, _ in log[:2]) == ["kernels.o", "wrapper.o"] and log[0][1] != log[1][1]
    assert [n for n, _ in log[2:]] == ["weights.o", "lib.so", "probe.so"]
    assert log[2][1] == log[3][1] == threading.get_ident() and log[4][1] not in (log[0][1], log[1][1], log[2][1])
    barrier.reset()
    with pytest.raises(RuntimeError, match=r"C\+\+ compile error"):
        with compiled.parallel_object_builds():
            CppBuilder.build(Fake("broken.o"))
            CppBuilder.build(Fake("kernels.o"))
    assert CppBuilder.build is build


def test_compiled_checkpoint_and_resume_reproduce_the_uninterrupted_run():
    """A compiled run stopped at a checkpoint and resumed (compiled again) ends where the
    uninterrupted compiled run ends: the compensator's state crosses the compiled boundary."""
    B, steps = 4, 80
    use = torch.tensor([True, True, True, False])
    model, ctl = biped_and_pd()

    def go(**kw):
        comp = RNNCompensator(6, 6, 50, batch=B, beta=0.5,
                              generator=[torch.Generator().manual_seed(s) for s in range(B)])
        res = simulate(model, ctl, GaitTrajectory(), steps, B, FaultSet(case2_early(B), B), comp, use_rnn=use,
                       record=("theta", "tauc", "alpha", "r"), compile=True, **kw)
        return res, comp

    saved = {}
    full, comp_full = go(checkpoint_every=30, on_checkpoint=lambda k, st: saved.setdefault(k, st))
    assert sorted(saved) == [30, 60, 80]  # and after the last step
    resumed, comp_res = go(start_state=saved[30])
    assert full.compiled and resumed.compiled
    assert torch.equal(full.final_state.theta, resumed.final_state.theta)
    assert torch.equal(full.signals["theta"], resumed.signals["theta"])
    assert torch.equal(comp_full.V, comp_res.V)


def test_float32_onsets_switch_at_the_same_step_in_every_path():
    """A float32 onset of 1.7 s is 1.70000005 s: the step at t = 340 Ts = 1.7 s is before it.
    The all-rollouts shortcut (phase), the per-rollout mask (active) and the tensor time of
    the compiled loop must all agree on that, or a compiled float32 run switches a step early."""
    for onset in (1.7, torch.tensor([1.7, 2.0])):
        fs = FaultSet([MassFault(onset=onset)], 2, dtype=torch.float32)
        f = fs.faults[0]
        for k, on0 in ((339, False), (340, False), (341, True)):
            t = k * DT
            assert bool(f.active(t)[0]) is on0
            assert bool(f.active(torch.tensor(k).to(torch.float64) * DT)[0]) is on0
            scale = fs.mass_scale(t)
            assert (scale is not None and float(scale[0, 1]) == 1.5) is on0


@pytest.mark.slow
@needs_compiler
def test_compiled_float32_follows_the_eager_loop_across_the_mass_onset():
    model = BipedModel.paper(dtype=torch.float32)
    ctl = ComputedTorquePD(model, DT, KP, KD)
    out = {}
    for c in (False, True):
        comp = RNNCompensator(6, 6, 50, batch=2, beta=0.5, dtype=torch.float32,
                              generator=[torch.Generator().manual_seed(s) for s in range(2)])
        out[c] = simulate(model, ctl, GaitTrajectory(), 360, 2, FaultSet.paper_case(2, 2, dtype=torch.float32),
                          comp, record=("theta",), compile=c)
    assert out[True].compiled
    assert (out[False].signals["theta"] - out[True].signals["theta"]).abs().max() <= 1e-5


@pytest.mark.slow
@needs_compiler
def test_the_compiled_step_kept_on_disk_is_loaded_untraced_and_equals_eager(monkeypatch, tmp_path, capsys):
    """The first CompiledStep of a configuration keeps its program on disk (rnnctl.sim.kept);
    a later process's loads it without a dynamo trace, checks its first step against the eager
    step, and runs the same bits; in the same process it is held. A broken file, or one whose
    first step misses eager, is said in one line, removed and compiled and kept again."""
    from torch._dynamo.utils import counters

    from rnnctl import ClosedLoop, CompiledStep
    from rnnctl.sim import kept, package

    monkeypatch.setenv("RNNCTL_CACHE_DIR", str(tmp_path))
    model, ctl = biped_and_pd()
    B, steps = 2, 80

    def loop():
        comp = RNNCompensator(6, 6, 50, batch=B, beta=0.5, generator=[torch.Generator().manual_seed(s) for s in range(B)])
        faults = [Friction(), MassFault(onset=torch.tensor([0.1, 0.15])), NonlinearFault(onset=torch.tensor([0.2, 0.3]))]
        return ClosedLoop(model, ctl, GaitTrajectory().table(steps, DT), B, FaultSet(faults, B), comp)

    def thetas(step=None):
        lp = loop()
        s, out = lp.init_state(), []
        step = CompiledStep(lp) if step is None else step
        for k in range(steps):
            s, _ = step(s, k) if step != "eager" else lp.step(s, k)
            out.append(s.theta)
        return torch.stack(out), step

    def fresh_process():  # (what a new process holds: no program yet)
        monkeypatch.setattr(kept, "PROGRAMS", kept.HeldPrograms(8))

    eager, _ = thetas("eager")
    fresh_process()
    stored, first = thetas()
    assert first.kept == "stored" and len(list((tmp_path / "scan-programs").glob("*.bin"))) == 1
    assert (stored - eager).abs().max() <= 1e-12 and not torch.equal(stored, eager)  # (compiled: fused sums)
    fresh_process()
    graphs = counters["stats"]["unique_graphs"]
    loaded, second = thetas()
    assert second.kept == "loaded" and counters["stats"]["unique_graphs"] == graphs  # no trace
    assert torch.equal(loaded, stored)
    held, third = thetas()
    assert third.kept == "held" and torch.equal(held, stored)
    (path,) = (tmp_path / "scan-programs").glob("*.bin")
    capsys.readouterr()
    path.write_bytes(b"not a program")
    fresh_process()
    again, fourth = thetas()
    said = capsys.readouterr().err
    assert f"sim.compile: the kept step {path.name} failed" in said and "removing it and compiling the step again" in said
    assert fourth.kept == "stored" and path.stat().st_size > 100 and torch.equal(again, stored)
    fresh_process()
    monkeypatch.setattr(package, "agree", lambda got, want: 0.5)  # (as a program of a configuration the key missed)
    missed, fifth = thetas()
    assert "its first step missed the eager step's by 0.5 past the tolerance" in capsys.readouterr().err
    assert fifth.kept == "stored" and torch.equal(missed, stored)
    monkeypatch.setattr(compiled, "KEEP_STEPS", False)
    plain, sixth = thetas()
    assert sixth.kept == "compiled" and (plain - eager).abs().max() <= 1e-12


def test_compiled_step_refuses_a_foreign_state_before_compiling():
    from rnnctl import ClosedLoop, CompiledStep

    model, ctl = biped_and_pd()
    loop = ClosedLoop(model, ctl, GaitTrajectory().table(10, DT), 2)
    other = ClosedLoop(model, ctl, GaitTrajectory().table(10, DT), 3)
    step = CompiledStep(loop)
    with pytest.raises(ValueError, match="a state of this loop"):
        step(other.init_state(), 0)
    with pytest.raises(ValueError, match="0 <= k < 10"):
        step(loop.init_state(), 10)
