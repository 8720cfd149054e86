"""The compiled scan kept on disk (rnnctl.sim.kept, scan.KEEP_PROGRAMS): stored by the run that
compiles it, loaded by a later one without dynamo's trace and with the same bits, and a kept
file that fails (broken, or whose first block misses the eager body's) said in one line,
removed and compiled again."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from rnnctl import ops
from rnnctl.sim import compiled, kept, package
from rnnctl.sim import scan as scan_module
from rnnctl.sim.scan import ScanBlock
from tests.common import assert_scan_matches_eager, dynamo_traces
from tests.test_scan import run

needs_kept = pytest.mark.skipif(not kept.available(), reason="this torch has no ahead-of-time torch.compile")
needs_compiler = pytest.mark.skipif(compiled.compiler_problem() is not None, reason="no C++ compiler for inductor")


@pytest.fixture
def fresh_programs(monkeypatch, tmp_path):
    """An empty rnnctl cache (tmp_path) and no programs held by this process (those held before
    are given back after)."""
    monkeypatch.setenv("RNNCTL_CACHE_DIR", str(tmp_path))
    held = (scan_module.SHARED_PROGRAMS, kept.PROGRAMS)
    saved = [dict(h) for h in held]
    for h in held:
        h.clear()
    yield tmp_path
    for h, s in zip(held, saved):
        h.clear()
        h.update(s)


class _StandIn:
    """A stand-in for an ahead-of-time program (nothing compiled): the block's eager body."""

    def __init__(self, block: ScanBlock):
        self.block, self.calls = block, 0

    def __call__(self, *args):
        self.calls += 1
        with torch.no_grad(), ops.traced_forms():  # (the forms a trace takes: rnnctl.ops)
            return self.block._run_eager(*args)

    def save_compiled_function(self, path):
        Path(path).write_bytes(b"stand-in")


@needs_kept
def test_the_kept_program_is_stored_then_held_then_loaded_and_a_failing_file_is_replaced(monkeypatch, capsys,
                                                                                       fresh_programs):
    """ScanBlock's use of rnnctl.sim.kept, with a stand-in for the compile (fast): the first
    run stores its program, a second in this process holds it, a third after the process forgot
    it loads it from the file (its first steps checked against the eager body's); a file that
    does not load, and one whose check misses, are said in one line, removed and compiled
    again; a program of this process in SHARED_PROGRAMS comes first."""
    blocks, made, loads = [], [], []
    open_kept = ScanBlock._open_kept

    def noting(self, block_args):
        blocks.append(self)
        return open_kept(self, block_args)

    def stand_in_compile(fn, options, args):
        made.append(_StandIn(blocks[-1]))
        return made[-1]

    def stand_in_load(path, options):
        loads.append(path)
        if Path(path).read_bytes() != b"stand-in":
            raise RuntimeError("not a program")
        return _StandIn(blocks[-1])

    monkeypatch.setattr(ScanBlock, "_open_kept", noting)
    monkeypatch.setattr(kept, "compile", stand_in_compile)
    monkeypatch.setattr(kept, "load", stand_in_load)
    monkeypatch.setattr(compiled, "compiler_problem", lambda: None)
    eager = run(False)
    first = run("scan")
    assert first.scan_kept == "stored" and len(made) == 1 and made[0].calls == 2  # two blocks of 100, one chunk
    (path,) = (fresh_programs / "scan-programs").glob("scan-*.bin")
    assert path.read_bytes() == b"stand-in" and "kept_scan=1" in path.with_suffix(".txt").read_text()
    assert_scan_matches_eager(eager, first)
    held = run("scan")
    assert held.scan_kept == "held" and len(made) == 1 and made[0].calls == 4 and not loads
    kept.PROGRAMS.clear()
    loaded = run("scan")
    assert loaded.scan_kept == "loaded" and loads == [path] and len(made) == 1
    for name, v in first.signals.items():
        assert torch.equal(v, loaded.signals[name]), name
    # a broken file: said, removed, compiled and stored again
    kept.PROGRAMS.clear()
    path.write_bytes(b"garbage")
    capsys.readouterr()
    redone = run("scan")
    assert f"sim.scan: the kept program {path.name} failed (RuntimeError: not a program); removing it and " \
           "compiling the scan again" in capsys.readouterr().err
    assert redone.scan_kept == "stored" and len(made) == 2 and path.read_bytes() == b"stand-in"
    # one whose first block misses the eager body's (a configuration its key missed)
    kept.PROGRAMS.clear()
    monkeypatch.setattr(package, "agree", lambda got, want: 0.5)
    missed = run("scan")
    assert f"sim.scan: the kept program {path.name} failed (RuntimeError: missed the eager scan by 0.5 past its " \
           "tolerance)" in capsys.readouterr().err
    assert missed.scan_kept == "stored" and len(made) == 3
    # a program of this process for the block (torch.compile's, guarded: SHARED_PROGRAMS) serves
    # it before any kept one; with KEEP_PROGRAMS off the kept ones are not asked at all
    for keep in (True, False):
        monkeypatch.setattr(scan_module, "KEEP_PROGRAMS", keep)
        blocks.clear()
        block = _a_block()
        shared = scan_module.SHARED_PROGRAMS[block._share_key + (torch.get_num_threads(),)] = _StandIn(block)
        block(block.loop.init_state(), 0)
        assert block.kept is None and shared.calls == 1 and len(made) == 3 and len(blocks) == int(keep)


@needs_kept
def test_a_configuration_that_cannot_be_keyed_is_compiled_as_without_kept_programs(monkeypatch, capsys,
                                                                                    fresh_programs):
    """An unkeyable configuration (rnnctl.sim.package.configuration says why) and a torch without
    the ahead-of-time path run torch.compile's program, without a word."""
    calls = []
    monkeypatch.setattr(kept, "compile", lambda *a: calls.append(a))
    monkeypatch.setattr(package, "configuration", lambda parts, settings: package.Configuration(None, "stand-in", [], []))
    block = _a_block()
    assert block._open_kept(block._block_args(block.loop.init_state(), 0)) is None
    monkeypatch.setattr(kept, "available", lambda: False)
    assert block._open_kept(block._block_args(block.loop.init_state(), 0)) is None
    assert not calls and not list(fresh_programs.glob("**/*.bin")) and not capsys.readouterr().err


def _a_block() -> ScanBlock:
    from rnnctl import ClosedLoop, GaitTrajectory
    from rnnctl.sim.scan import SCAN_BLOCK
    from tests.common import DT, biped_and_pd

    model, ctl = biped_and_pd()
    return ScanBlock(ClosedLoop(model, ctl, GaitTrajectory().table(300, DT), 2), SCAN_BLOCK, signals=("theta",))


# a run resumed in a process of its own (float64 by default, as the tests' processes: the
# default dtype is part of a key)
FRESH_RUN = """
import json, sys
import torch
torch.set_default_dtype(torch.float64)
from tests.test_scan import run
from tests.common import dynamo_traces
r = run("scan", checkpoint_every=100, start_state=torch.load(sys.argv[1], weights_only=False), scan_chunk=3, threads=2)
print(json.dumps({"kept": r.scan_kept, "traces": dynamo_traces()[0], "theta": r.signals["theta"].sum().item(),
                  "chunks": [r.scan_chunk, r.threads]}))
"""


@pytest.mark.slow  # compiles the scan ahead of time (about 25 s with an empty inductor cache)
@needs_kept
@needs_compiler
def test_a_kept_scan_equals_eager_and_a_fresh_process_loads_it_untraced(fresh_programs, tmp_path):
    """The real compile, in chunks of 3 (the second padded) on two threads: the stored run
    equals eager (within the scan's tolerance); a run resumed at its checkpoint (step 100) in a
    fresh process loads the kept program without a dynamo trace and gives the uninterrupted
    run's bits."""
    saved = {}
    eager = run(False)
    traces = dynamo_traces()[0]
    stored = run("scan", checkpoint_every=100, on_checkpoint=lambda k, st: saved.setdefault(k, st), scan_chunk=3,
                 threads=2)
    assert stored.scan_kept == "stored" and dynamo_traces()[0] == traces + 1
    assert (stored.scan_chunk, stored.threads) == (3, 2)
    assert_scan_matches_eager(eager, stored)
    torch.save(saved[100], tmp_path / "at100.pt")
    fresh = subprocess.run([sys.executable, "-c", FRESH_RUN, str(tmp_path / "at100.pt")], capture_output=True,
                           text=True, timeout=300, env={**os.environ, "RNNCTL_CACHE_DIR": str(fresh_programs)},
                           cwd=Path(__file__).parents[1])
    assert fresh.returncode == 0, fresh.stderr[-2000:]
    got = json.loads(fresh.stdout.strip().splitlines()[-1])
    assert got == {"kept": "loaded", "traces": 0, "theta": stored.signals["theta"].sum().item(), "chunks": [3, 2]}, \
        _keys_differ(fresh_programs / "scan-programs")


def _keys_differ(kept_dir: Path) -> str:
    """How the programs kept under ``kept_dir`` differ in what they were keyed by (their .txt)."""
    import difflib

    about = sorted(kept_dir.glob("*.txt"), key=lambda p: p.stat().st_mtime)
    if len(about) < 2:
        return f"{len(about)} program(s) kept"
    return "\n".join(difflib.unified_diff(about[0].read_text().splitlines(), about[-1].read_text().splitlines(),
                                          lineterm="", n=0))


def test_a_kept_program_whose_guards_refuse_a_call_hands_it_to_torch_compiles_program(capsys):
    """kept.Guarded with stand-ins: a call refused by the kept program's guards, and the calls
    after it, run by the fallback (made once, after one line); any other failure is raised."""
    calls, made = [], []

    def program(x):
        calls.append(x)
        if x < 0:
            raise RuntimeError("GuardManager check failed, reason: stand-in")
        return x + 1

    def make():
        made.append(1)
        return lambda x: x + 2

    guarded = kept.Guarded(program, make)
    assert guarded(1) == 2 and not made
    assert guarded(-1) == 1 and made == [1]
    assert "sim.scan: the kept program's guards refused a block (GuardManager check failed, reason: stand-in); " \
           "compiling it with torch.compile" in capsys.readouterr().err
    assert guarded(1) == 3 and made == [1] and calls == [1, -1]

    def broken(x):
        raise RuntimeError("another failure")

    with pytest.raises(RuntimeError, match="another failure"):
        kept.Guarded(broken, make)(1)
    assert made == [1]


def _doubled(x):
    return x * 2


@pytest.mark.slow  # compiles a one-kernel function twice (a few seconds)
@needs_kept
@needs_compiler
def test_torchs_ahead_of_time_program_refuses_another_layout_in_the_words_guarded_catches(capsys):
    """The real thing: an ahead-of-time program of this torch refuses a tensor of another shape
    with the RuntimeError kept.Guarded hands to torch.compile's program."""
    program = kept.compile(_doubled, {}, (torch.ones(3),))
    with pytest.raises(RuntimeError, match="GuardManager check failed"):
        program(torch.ones(4))
    guarded = kept.Guarded(program, lambda: torch.compile(_doubled, fullgraph=True, dynamic=False))
    assert torch.equal(guarded(torch.ones(3)), torch.full((3,), 2.0))
    assert torch.equal(guarded(torch.ones(4)), torch.full((4,), 2.0))
    assert "the kept program's guards refused a block" in capsys.readouterr().err
