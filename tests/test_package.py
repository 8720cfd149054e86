"""The scan's compiled program as an AOTInductor package kept on disk (rnnctl.sim.package;
``simulate(compile="scan", scan_package=True)``, ``sim.scan_package=true``): its key, which
must change with every setting a trace bakes in and with nothing else; the check of a package
against the eager body; and a package's runs against the eager step (float64)."""
import os
import shutil
import threading
from types import SimpleNamespace

import pytest
import torch

from rnnctl import ClosedLoop, FaultSet, GaitTrajectory, make_fault, simulate
from rnnctl.sim.rollout import DEFAULT_RECORD
from rnnctl.sim import compiled, package
from rnnctl.sim.scan import SCAN_BLOCK, ScanBlock
from tests.common import DT, assert_scan_matches_eager, biped_and_pd, seeded_net

pytest.importorskip("torch._higher_order_ops.scan")
HAVE_COMPILER = compiled.compiler_problem() is None
STEPS, B = 250, 5  # as tests/test_scan.py: two blocks of 100 and 50 eager steps; a checkpoint at 100


def faults(batch=B, coulomb=0.5, dtype=torch.float64):  # case 2, early, and noisy angles
    return FaultSet([make_fault("friction", coulomb=coulomb), make_fault("mass", onset=0.3),
                     make_fault("nonlinear", onset=0.6), make_fault("sensor", noise_std=1e-3)], batch, dtype=dtype)


def net(batch=B, **kw):
    beta = torch.tensor([0.5, 0.5, 0.4, 0.3, 0.45, 0.5, 0.5][:batch], dtype=torch.float64)
    return seeded_net(batch, 6, 6, 50, init="zero_output", beta=kw.pop("beta", beta), **kw)


def first_block(batch=B, chunk=3, workers=2, signals=("theta", "e_next"), unroll=1, dtype=torch.float64,
                coulomb=0.5, dt=DT, kp_scale=1.0, use_rnn=True, need_d=False, metrics=False,
                **net_kw) -> tuple[ScanBlock, object]:
    """A ScanBlock of the biped with case 2 and a compensator, and the loop's first state (nothing
    compiled); metrics: with the metrics' sums in its carry, as simulate's scan has them."""
    model, ctl = biped_and_pd()
    if dtype != torch.float64 or dt != DT or kp_scale != 1.0:
        from rnnctl import BipedModel, ComputedTorquePD

        model = BipedModel.paper(dtype=dtype)
        ctl = ComputedTorquePD(model, dt, ctl.kp.to(dtype) * kp_scale, ctl.kd.to(dtype))
    comp = net(batch, **net_kw)
    if dtype != torch.float64:
        comp = comp.to(dtype)
    ref = GaitTrajectory().table(2 * SCAN_BLOCK, dt, dtype=dtype, device=torch.device("cpu"))
    loop = ClosedLoop(model, ctl, ref, batch, faults(batch, coulomb, dtype), comp, use_rnn=use_rnn, need_d=need_d)
    state = loop.init_state(None)
    comp.reset(u_prev=loop.rnn_input_of(state))
    acc = None
    if metrics:
        from rnnctl.sim.metrics import TrackingMetrics

        acc = TrackingMetrics(loop.faults.onsets(loop.steps * dt), dt, loop.steps * dt, loop.steps, n=loop.n)
    return ScanBlock(loop, SCAN_BLOCK, signals=signals, chunk=chunk, workers=workers, unroll=unroll,
                     metrics=acc), state


def key_of(**kw) -> str:
    blk, state = first_block(**kw)
    pkg = blk.make_package(state, 0)
    assert pkg.key is not None, pkg.why
    return pkg.key


def test_the_key_is_the_same_for_the_same_configuration_whatever_its_tensors_hold():
    """Built twice, and with other values in the loop's tensors (the gains, the networks' beta):
    one key (one package serves them all: the tensors are its inputs); no memory address in it."""
    blk, state = first_block()
    pkg = blk.make_package(state, 0)
    assert pkg.key == key_of() == key_of(kp_scale=1.5) == key_of(beta=torch.full((B,), 0.2, dtype=torch.float64))
    assert key_of(batch=7) == pkg.key  # 7 rollouts in chunks of 3 as 5 are: the same program
    text = "\n".join(pkg.lines)
    assert "0x" not in text and "object at" not in text
    assert "loop.controller.dt=float:0.005" in pkg.lines  # Python values exactly (repr)
    # two chunks, the same structure, each its own tensors where they differ (beta, the seeds)
    first, second = pkg.current(0), pkg.current(1)
    assert len(first) == len(second) > 20 and [t.shape for t in first] == [t.shape for t in second]
    assert any(a is not b for a, b in zip(first, second))


@pytest.mark.parametrize("change", [dict(lr=0.2), dict(lam=0.5), dict(coulomb=0.6), dict(dt=0.004),
                                    dict(dtype=torch.float32), dict(batch=7, chunk=7), dict(chunk=5),
                                    dict(signals=("theta",)), dict(unroll=2), dict(law="fixed"),
                                    dict(train_w=True, lr_w=1.0)], ids=repr)
def test_the_key_changes_with_every_setting_a_trace_bakes_in(change):
    assert key_of(**change) != key_of()


def test_the_key_changes_with_rnnctls_module_values_torchs_settings_and_a_users_own_code(monkeypatch):
    from rnnctl import ops
    from rnnctl.sim.faults import Friction

    base = key_of()
    monkeypatch.setattr(ops, "UNROLL_MAX", 16)  # a module value a trace reads
    assert key_of() != base
    monkeypatch.undo()
    assert key_of() == base
    with torch._inductor.config.patch(max_autotune=True):
        assert key_of() != base
    monkeypatch.setitem(package.AOTI_OPTIONS, "aot_inductor.allow_stack_allocation", True)  # the build's own
    assert key_of() != base
    monkeypatch.undo()
    torch.set_num_threads(2 if torch.get_num_threads() != 2 else 1)  # inductor writes kernels for the threads
    try:
        assert key_of() != base
    finally:
        torch.set_num_threads(1)
    blk, state = first_block()

    class MyFriction(Friction):  # a user's own fault: its code is in the key
        def torque(self, *a, **k):
            return super().torque(*a, **k)

    lines = blk.make_package(state, 0).lines
    for part in blk._parts:  # (each chunk's loop is its own selection of the batch's)
        part[1].faults.faults[0].__class__ = MyFriction
    mine = blk.make_package(state, 0).lines
    assert mine != lines and any("MyFriction" in x and "torque:" in x for x in mine)


def test_rnnctls_source_keys_the_programs_less_the_layers_above_the_loop(tmp_path):
    """A change to the app or its reports (rnnctl.experiments, rnnctl.report) keeps every kept
    program's key; a change to the loop's source changes it; and a class of those layers that
    did reach a loop is keyed by its code, as a user's own is."""
    root = tmp_path / "rnnctl"
    shutil.copytree(package.Path(package.__file__).resolve().parents[1], root,
                    ignore=shutil.ignore_patterns("__pycache__", "data"))
    base = package.digest_of_source(root)
    assert base == package.source_digest()  # (the data files were never part of it)
    for above in ("experiments/plots.py", "report.py"):
        (root / above).write_text((root / above).read_text() + "\n# a change above the loop\n")
        assert package.digest_of_source(root) == base, above
    for under in ("sim/loop.py", "sim/nest.cpp", "control/compensator.py", "ops.py"):
        text = (root / under).read_text()
        (root / under).write_text(text + "\n// a change under the loop\n" if under.endswith(".cpp") else
                                  text + "\n# a change under the loop\n")
        changed = package.digest_of_source(root)
        assert changed != base, under
        base = changed
    from rnnctl.experiments.batch import RolloutSpec  # (any class of the app's layer)

    line = package._class_line(RolloutSpec)
    assert line.startswith("rnnctl.experiments.batch.RolloutSpec{") and ":" in line
    assert package._class_line(ClosedLoop) == "rnnctl.sim.loop.ClosedLoop"


def test_the_key_is_the_same_for_a_compensator_made_later_in_the_process():
    """torch numbers the hook handles of every module by one counter for the whole process (the
    compensator registers one), so a second run's network in one process (a sweep, seeds in
    turn) must not get a key of its own: one chunk (the loop's own network beside the carry)
    and the network itself."""
    assert key_of(chunk=B) == key_of(chunk=B)
    first, second = (package.describe({"net": net()})[0] for _ in range(2))
    assert first == second and any("_load_state_dict_post_hooks[h0]=function:" in x for x in first)


def test_the_key_does_not_depend_on_the_run_length_which_the_body_never_reads():
    """ClosedLoop.__untraced__: the reference table and the step count; the eager body runs a
    block with them gone from the chunks' loops."""
    blk, state = first_block()
    long_blk, long_state = first_block()
    long_blk.loop.ref = long_blk.loop.ref.repeat(3, 1)
    for part in long_blk._parts:
        part[1].ref, part[1].steps = long_blk.loop.ref, 3 * part[1].steps
    assert blk.make_package(state, 0).key == long_blk.make_package(long_state, 0).key
    args = blk._chunk_args(0, blk._block_args(state, 0))
    sub = blk._parts[0][1]
    del sub.ref, sub.steps
    from rnnctl import ops

    with torch.no_grad(), ops.traced_forms():
        (new_state, _), ys = blk._run_eager(sub, blk._parts[0][3], *args)
    assert ys[0].shape == (SCAN_BLOCK, 3, 6) and bool(torch.isfinite(new_state[0]).all())


def test_describe_writes_down_sharing_and_refuses_what_it_cannot_key():
    class Holder:
        pass

    t = torch.zeros(3, 2)
    h = Holder()
    h.a, h.b, h.view, h.d = t, t, t[1:], {"x": 1.5, "f": [t]}
    lines, places = package.describe({"h": h})
    assert len(places) == 2  # t (three places) and its view
    assert [len(p) for _, p in places] == [3, 1]
    assert "h.b=tensor#0" in lines and "h.d['f'][0]=tensor#0" in lines
    assert lines[1].endswith(":s0") and any(x.startswith("h.view=T(2, 2)(2, 1)+2:") and x.endswith(":s0") for x in lines)
    h.lock = threading.Lock()
    with pytest.raises(package.Unkeyable, match=r"h\.lock: a _thread\.lock"):
        package.describe({"h": h})
    del h.lock
    h.pair = (t, 1)
    with pytest.raises(package.Unkeyable, match="tensor inside a tuple"):
        package.describe({"h": h})


def test_agree_tells_a_package_of_another_configuration_from_rounding():
    x = torch.linspace(-3, 3, 7, dtype=torch.float64)
    nan = torch.tensor([float("nan"), 1.0], dtype=torch.float64)
    assert package.agree((x + 1e-13, nan), (x, nan)) is None  # rounding, NaN where eager has NaN
    assert package.agree((x + 1e-6,), (x,)) == pytest.approx(1e-6 - 1e-10 - 1e-8 * 0.0, rel=0.1)
    assert package.agree((nan.nan_to_num(),), (nan,)) == float("inf")
    assert package.agree((torch.tensor([1, 2]),), (torch.tensor([1, 3]),)) == float("inf")
    assert package.agree((x.float(),), (x,)) == float("inf")  # another dtype


def test_a_configuration_that_cannot_be_keyed_gets_torch_compiles_program_after_one_line(capsys):
    blk, state = first_block()
    blk._parts[0][1].lock = threading.Lock()  # in the first chunk's loop
    assert blk._open_package(blk._block_args(state, 0)) is None
    err = capsys.readouterr().err
    assert "sim.scan_package: cannot key the configuration (loop.lock: a _thread.lock)" in err
    assert "compiling with torch.compile instead" in err and blk.package is None


def test_a_package_that_failed_to_build_is_not_built_again_in_the_process(monkeypatch, capsys):
    """A build that fails (a C++ compiler's error, say) costs a cold compile: the next run of the
    same configuration in the process (a sweep, a benchmark's repeats) goes to torch.compile at once."""
    tries = []

    def failing(self, *a, **k):
        tries.append(self.key)
        raise RuntimeError("CppCompileError: C++ compile error\nthe compiler's output")

    monkeypatch.setattr(package.ScanPackage, "program", failing)
    monkeypatch.setattr(package, "FAILED_BUILDS", {})
    for _ in range(2):
        blk, state = first_block()
        assert blk._open_package(blk._block_args(state, 0)) is None and blk.package is None
    assert len(tries) == 1 and list(package.FAILED_BUILDS) == tries
    err = capsys.readouterr().err.splitlines()
    assert "no package (RuntimeError: CppCompileError: C++ compile error); compiling with torch.compile" in err[0]
    assert "its build failed earlier in this process" in err[1]
    blk, state = first_block(coulomb=0.7)  # another configuration is tried
    blk._open_package(blk._block_args(state, 0))
    assert len(tries) == 2


def test_a_build_leaves_the_options_in_its_key_as_they_were(monkeypatch, tmp_path):
    """AOTInductor writes options of its own into the dict of options it is handed (torch 2.13);
    handed AOTI_OPTIONS itself, the next run in the process got another key and built again."""
    def build(exported, package_path, inductor_configs):
        inductor_configs["aot_inductor.package"] = True
        raise RuntimeError("stopped before compiling")

    monkeypatch.setattr(torch.export, "export", lambda *a, **k: None)
    monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", build)
    monkeypatch.setattr(package, "package_dir", lambda: tmp_path)
    blk, state = first_block()
    pkg = blk.make_package(state, 0)
    _, sub, _, consts = blk._parts[0]
    with pytest.raises(RuntimeError, match="stopped before compiling"):
        pkg._build(sub, consts, blk._chunk_args(0, blk._block_args(state, 0)))
    assert package.AOTI_OPTIONS == {} and key_of() == pkg.key


@pytest.mark.skipif(not HAVE_COMPILER, reason="no C++ compiler")
def test_a_library_built_again_at_the_same_path_is_the_new_one(tmp_path):
    """A stale package removed and built again in the same process: dlopen would give back the
    library it holds by that name, so package._open_library opens the new file under its own."""
    import subprocess

    from torch._inductor.cpp_builder import get_cpp_compiler

    lib = tmp_path / "scan-x.so"

    def build(value: int) -> None:
        src = tmp_path / f"v{value}.c"
        src.write_text(f"int value(void) {{ return {value}; }}\n")
        out = tmp_path / f"v{value}.so"
        subprocess.run([get_cpp_compiler(), "-x", "c", "-shared", "-fPIC", str(src), "-o", str(out)], check=True)
        os.replace(out, lib)

    build(1)
    assert package._open_library(lib).value() == 1
    build(2)
    assert package._open_library(lib).value() == 2
    assert package._open_library(lib).value() == 2


def test_scan_package_must_be_a_bool():
    model, ctl = biped_and_pd()
    with pytest.raises(ValueError, match="scan_package must be True or False"):
        simulate(model, ctl, GaitTrajectory(), 10, 1, compile="scan", scan_package="yes")


def package_runs(path: str) -> None:
    """Eagerly, then through a package built in an empty cache (chunks of 3 on two threads: one
    package, both chunks), then again (loaded), then resumed from the checkpoint at 100 (loaded);
    then a package of another configuration put under this one's key. Counts the hand-written
    kernels' calls of the build's run (the package calls their C shims). torch.saves what the
    test below checks."""
    import os
    import tempfile

    os.environ["RNNCTL_CACHE_DIR"] = tempfile.mkdtemp(prefix="rnnctl-test-packages-")
    from rnnctl.sim import pool
    from rnnctl.sim import scan as scan_module

    blocks, init = [], ScanBlock.__init__

    def noting_init(self, *a, **k):
        init(self, *a, **k)
        blocks.append(self)

    ScanBlock.__init__ = noting_init
    model, ctl = biped_and_pd()
    use = torch.tensor([False, True, True, True, True])

    def run(compile, **kw):  # (the package's program, or the compiled scan: not the replay)
        return simulate(model, ctl, GaitTrajectory(), STEPS, B, faults(), net(), compile=compile, use_rnn=use,
                        record_dtype=torch.float64, scan_replay=False, **kw)

    out, saved = {}, {}

    def plain(r) -> dict:  # (what torch.load(weights_only=True) takes back)
        return {"signals": r.signals, "metrics": r.metrics, "diverged_step": r.diverged_step, "compiled": r.compiled,
                "scan_chunk": r.scan_chunk, "threads": r.threads}

    from rnnctl.sim import handwritten

    calls = scan_module.HAND_SCAN and handwritten.calls_supported()
    counted = handwritten.call_counts if calls else dict
    out["eager"] = plain(run(False))
    pooled, before = pool.stats()["hits"], counted()
    kw = dict(scan_package=True, scan_chunk=3, threads=2, checkpoint_every=100)
    import contextlib
    import io

    told = {}
    for name, extra in (("built", dict(on_checkpoint=lambda k, st: saved.setdefault(k, st))), ("loaded", {})):
        with contextlib.redirect_stderr(io.StringIO()) as err:  # (a progress bar: the word that a build starts)
            out[name] = plain(run("scan", progress=True, **extra, **kw))
        told[name] = [line for line in err.getvalue().splitlines() if line.startswith("rnnctl: ")]
        if name == "built":
            out["pool_hits"] = pool.stats()["hits"] - pooled
            out["calls_built"] = {k: v - before[k] for k, v in counted().items()}  # (the hand-written kernels' C shims)
    out["calls_supported"] = calls
    out["told"] = told
    out["resumed"] = plain(run("scan", start_state=saved[100], **kw))
    out["how"] = [(b.package is not None and b.package.built, b.package is not None and b.package.loaded,
                   b._compiled is None) for b in blocks]
    out["files"] = sorted(p.name for p in package.package_dir().iterdir())
    # stale packages: the built one under the key of a configuration with another sigmoid slope
    # or law (the same inputs and outputs, other values: the check against eager), and of other
    # signals (other outputs: the load)
    built = blocks[0].package

    def no_build(*a, **k):
        raise RuntimeError("not built in this test")

    said = io.StringIO()
    same = dict(signals=DEFAULT_RECORD, use_rnn=use, need_d=True, metrics=True)  # as simulate's scan above
    for name, change in (("slope", dict(lam=0.5, **same)), ("law", dict(lr=0.3, law="fixed", **same)),
                         ("signals", dict(signals=("theta", "e_next")))):
        blk, state = first_block(**change)
        other = blk.make_package(state, 0)
        shutil.copy(built.path, other.path)
        other._build = no_build
        sub, consts = blk._scan_loops[0], blk._parts[0][3]  # (the loop the package traces)
        args = blk._block_args(state, 0)
        try:
            with contextlib.redirect_stderr(said):
                other.program(sub, consts, blk._chunk_args(0, args))
            out[name] = "accepted"
        except RuntimeError as exc:
            out[name] = str(exc)
        out[name + "_removed"] = not other.path.exists()
        out[name + "_key_differs"] = other.key != built.key
    out["stderr"] = said.getvalue()
    out["scan_pool"] = scan_module.SCAN_POOL
    torch.save(out, path)


@pytest.mark.slow  # builds a package: about a minute with an empty cache, in the background
@pytest.mark.skipif(not HAVE_COMPILER, reason="no C++ compiler for inductor")
@pytest.mark.background("tests.test_package:package_runs")
def test_a_package_runs_as_eager_and_a_second_run_loads_it(background_result):
    r = {k: SimpleNamespace(**v) if k in ("eager", "built", "loaded", "resumed") else v
         for k, v in background_result.items()}
    assert r["how"][:3] == [(True, False, True), (False, True, True), (False, True, True)]  # never torch.compile
    assert r["told"] == {"built": ["rnnctl: building the closed-loop scan's AOTInductor package (sim.compile=scan; "
                                   "about 40 s with a cold inductor cache, less with a warm one; a later run of this "
                                   "configuration loads it from disk)"], "loaded": []}
    for name in ("built", "loaded", "resumed"):
        assert r[name].compiled and r[name].scan_chunk == 3 and r[name].threads == 2
    assert_scan_matches_eager(r["eager"], r["built"])
    for name, v in r["built"].signals.items():  # loaded: the same program, the same bits
        assert torch.equal(v, r["loaded"].signals[name]), name
        assert torch.equal(v, r["resumed"].signals[name]), name
    assert r["built"].metrics == r["loaded"].metrics == r["resumed"].metrics
    assert r["pool_hits"] > 1000 or not r["scan_pool"]  # its buffers came from rnnctl.sim.pool
    if r["calls_supported"]:  # the package called the hand-written kernels through their C shims:
        # two chunks through two blocks of 100 steps, and the check's eager first block of chunk 0
        assert r["calls_built"] == {"rnnctl::rigid_terms_call": 0, "rnnctl::spd_solve_call": 500,
                                    "rnnctl::sensitivity_nest_call": 500}
    assert len([f for f in r["files"] if f.endswith(".so")]) == 1 and any(f.endswith(".txt") for f in r["files"])
    for name in ("slope", "law", "signals"):  # a stale package is refused, removed, and built again (here: not)
        assert r[name + "_key_differs"] and r[name] == "not built in this test" and r[name + "_removed"], name
    said = r["stderr"].splitlines()
    assert len(said) == 3 and all("removing it and building it again" in x for x in said)
    assert "missed the eager scan by" in said[0] and "missed the eager scan by" in said[1]
    # (its 21 tensors of state and the networks', 3 of the metrics' sums, 10 signals and emax;
    # the other block's 21 and 2 signals)
    assert "failed (the program returns 35 tensors, the block 23)" in said[2]


def test_the_module_values_are_read_while_another_thread_imports():
    """A ScanBlock's background builds (the pool's library, the replay's loop) import modules
    while the main thread keys its configuration: package.module_values reads sys.modules and
    the modules' dicts as copies, so the key is made (before, 'dictionary changed size during
    iteration' left the replay's tape unkept: seen in tests/test_replay.py under CI)."""
    import sys
    import types

    stop, errors = threading.Event(), []

    def importer():  # modules coming and going, as imports add them
        i = 0
        while not stop.is_set():
            name = f"rnnctl_test_dummy_{i % 50}"
            sys.modules[name] = types.ModuleType(name)
            sys.modules.pop(f"rnnctl_test_dummy_{(i + 25) % 50}", None)
            i += 1

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # (the threads take turns as often as they can)
    thread = threading.Thread(target=importer, daemon=True)
    thread.start()
    try:
        want = package.module_values()
        for _ in range(300):
            try:
                assert package.module_values() == want
            except RuntimeError as exc:
                errors.append(exc)
    finally:
        stop.set()
        thread.join()
        sys.setswitchinterval(interval)
        for name in [m for m in sys.modules if m.startswith("rnnctl_test_dummy_")]:
            del sys.modules[name]
    assert not errors, errors[:1]
