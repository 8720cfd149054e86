"""The intra-op thread policy of sim.threads=auto (the measurements are in rnnctl/sim/threads.py)."""
import json
import os
import subprocess
import sys
import time

import pytest
from omegaconf import OmegaConf

from rnnctl.sim import threads
from rnnctl.sim.threads import MIN_BATCH_FOR_THREADS, choose_threads, concurrent_jobs_of, cpu_ticks, other_load
from tests.common import biped_and_pd


def test_small_batches_take_one_thread_and_large_ones_the_free_cores():
    assert choose_threads("auto", 33, cores=2, load=0.0) == 1  # the default run
    assert choose_threads("auto", MIN_BATCH_FOR_THREADS - 1, cores=16, load=0.0) == 1
    assert choose_threads("auto", 1024, cores=2, load=0.0) == 2
    assert choose_threads("auto", 1024, cores=2, load=1.7) == 1  # a busy machine: no collapse
    assert choose_threads("auto", 1024, cores=16, load=4.0) == 12
    assert choose_threads("auto", 1024, cores=8, load=0.0, concurrent_jobs=4) == 2
    assert choose_threads("auto", 1024, cores=2, load=0.0, concurrent_jobs=2) == 1
    assert choose_threads("auto", 1024, cores=2, load=9.0) == 1  # never below one


def test_the_scans_threads_take_chunks_from_two_chunks_on():
    """With the scan (chunks=...) a thread takes whole chunks: two chunks of a small batch
    already pay, one chunk never does, and never more threads than chunks."""
    assert choose_threads("auto", 64, cores=2, load=0.0, chunks=2) == 2
    assert choose_threads("auto", 64, cores=16, load=0.0, chunks=2) == 2
    assert choose_threads("auto", 1024, cores=2, load=0.0, chunks=1) == 1
    assert choose_threads("auto", 1024, cores=2, load=1.7, chunks=32) == 1  # busy: the free cores, as before
    assert choose_threads("auto", 1024, cores=8, load=0.0, chunks=32, concurrent_jobs=4) == 2
    assert choose_threads("3", 64, cores=2, chunks=2) == 3  # as asked (ScanBlock caps it at the chunks)


def test_cpu_ticks_sums_only_the_cpus_asked_for(tmp_path):
    stat = tmp_path / "stat"
    stat.write_text("cpu  30 0 30 300 0 0 0 0 0 0\n"  # (the machine's sum: never read)
                    "cpu0 10 1 2 100 3 1 1 2 0 0\n"
                    "cpu1 20 0 5 200 0 0 0 0 0 0\n"
                    "cpu12 7 0 0 50 0 0 0 0 0 0\n"
                    "intr 12345 0 0\n")
    assert cpu_ticks(frozenset({0}), str(stat)) == (10 + 1 + 2 + 1 + 1 + 2, 17 + 100 + 3)
    assert cpu_ticks(frozenset({1, 12}), str(stat)) == (25 + 7, 225 + 57)
    assert cpu_ticks(frozenset({3}), str(stat)) is None  # none of them listed
    assert cpu_ticks(frozenset({0}), str(tmp_path / "missing")) is None


def test_other_load_takes_out_this_process_and_reuses_a_fresh_sample(monkeypatch):
    """The busy share of the usable CPUs over the sample, less this process's own CPU time (its
    threads are not "other"), served again for LOAD_REUSE_S; the load average where /proc/stat
    cannot be read."""
    hz = os.sysconf("SC_CLK_TCK")
    samples = iter([(1000, 4000), (1000 + 3 * hz // 10, 4000 + 4 * hz // 10)])  # 0.4 CPU-s, 0.3 busy
    clock = iter([5.0, 5.0 + 0.1])  # this process's CPU s: 0.1 of the busy 0.3 were its own
    calls = []

    def ticks(cpus):
        calls.append(cpus)
        return next(samples)

    monkeypatch.setattr(threads, "_last_load", None)
    monkeypatch.setattr(threads, "usable_cpus", lambda: frozenset({0, 1}))
    monkeypatch.setattr(threads, "cpu_ticks", ticks)
    fake_time = type("FakeTime", (), {"monotonic": staticmethod(time.monotonic), "sleep": staticmethod(lambda s: None),
                                      "process_time": staticmethod(lambda: next(clock))})
    monkeypatch.setattr(threads, "time", fake_time)  # (threads' own name only: not the time module)
    assert other_load() == pytest.approx(2 * (0.3 - 0.1) / 0.4)  # 1.0: one of the two CPUs
    assert other_load() == pytest.approx(1.0) and len(calls) == 2  # reused: no second sample
    assert choose_threads("auto", 1024, cores=2) == 1
    monkeypatch.setattr(threads, "_last_load", None)
    monkeypatch.setattr(threads, "cpu_ticks", lambda cpus: None)
    monkeypatch.setattr(threads.os, "getloadavg", lambda: (3.5, 2.0, 1.0))
    assert other_load() == 3.5


def test_the_load_is_looked_at_only_where_a_second_thread_could_run(monkeypatch):
    from rnnctl.sim.compiled import plan_run

    looked = []
    monkeypatch.setattr(threads, "usable_cores", lambda: 2)
    monkeypatch.setattr(threads, "other_load", lambda: looked.append(1) or 0.0)
    assert plan_run("false", "auto", 64, 1000).threads == 1 and not looked  # eager below 256: one thread
    assert plan_run("true", "auto", 64, 1000).threads == 1 and not looked
    assert choose_threads("auto", 1024, concurrent_jobs=2) == 1 and not looked  # one core a job
    assert plan_run("auto", "auto", 33, 1000).mode == "eager" and not looked  # the default run: no scan on free cores
    plan_run("scan", "auto", 64, 1000)  # four chunks of 16: two threads if both cores are free
    assert len(looked) == 1
    assert plan_run("auto", "auto", 64, 10**6).mode == "scan" and len(looked) == 2  # the scan pays: how many cores?


def test_a_scan_that_does_not_pay_on_free_cores_pays_on_none():
    """plan_run under auto first plans as if every core were free, and looks at the load only
    where that plan takes the scan: sound where fewer free cores never make the scan pay."""
    from rnnctl.sim.compiled import choose_mode

    for batch in (1, 2, 8, 16, 17, 33, 64, 65, 100, 255, 256, 1000, 1024, 4096):
        for steps in (10, 100, 1000, 3000, 10**4, 3 * 10**4, 10**5, 10**6):
            for cores, eager in ((2, 1), (2, 2), (4, 1), (16, 1), (16, 8)):
                modes = [choose_mode("auto", batch, steps, threads=eager, scan_threads=n, replay=replay)[0]
                         for n in range(1, cores + 1) for replay in (True, False)]
                # once the scan is taken with n threads, it is taken with any more
                for r in (0, 1):
                    per_n = modes[r::2]
                    first = per_n.index("scan") if "scan" in per_n else cores
                    assert all(m == "scan" for m in per_n[first:]), (batch, steps, cores, eager, per_n)


def test_a_look_at_the_load_changes_no_programs_key(monkeypatch):
    """The sample other_load keeps is run-time state: a kept tape's or program's key
    (rnnctl.sim.package.environment) must be the same whether a process has looked or not."""
    from rnnctl.sim import package

    monkeypatch.setattr(threads, "_last_load", None)
    before = package.environment()
    monkeypatch.setattr(threads, "_last_load", (1.0, frozenset({0}), 0.5))
    assert package.environment() == before


@pytest.mark.skipif(not os.path.exists("/proc/stat") or not hasattr(os, "sched_setaffinity"),
                    reason="reads Linux's /proc/stat")
def test_other_load_sees_a_process_that_has_just_started_spinning(monkeypatch):
    """A competitor of a second ago is seen at once (the 1-minute load average shows a fraction
    of it), on a CPU this process may use."""
    monkeypatch.setattr(threads, "_last_load", None)
    cpu = min(threads.usable_cpus())
    spin = subprocess.Popen([sys.executable, "-c", f"import os; os.sched_setaffinity(0, {{{cpu}}}); "
                             "print('on', flush=True)\nwhile True: pass"], stdout=subprocess.PIPE, text=True)
    try:
        assert spin.stdout.readline().strip() == "on"
        assert other_load() >= 0.7  # (CPU `cpu` busy whoever else runs there; 10 ticks +- 1 of 0.1 s)
    finally:
        spin.kill()
        spin.wait()


def test_explicit_settings_are_kept():
    assert choose_threads("0", 1, cores=6) == 6 and choose_threads(0, 1, cores=6) == 6
    assert choose_threads("3", 1, cores=2) == 3


class _Mode:
    def __init__(self, name):
        self.name = name


def test_concurrent_jobs_under_each_launcher(monkeypatch):
    monkeypatch.setattr("rnnctl.sim.threads.usable_cores", lambda: 2)

    def hc(mode, launcher):
        cfg = OmegaConf.create({"launcher": launcher})
        return type("HC", (), {"mode": _Mode(mode), "launcher": cfg.launcher})()

    assert concurrent_jobs_of(None) == 1
    assert concurrent_jobs_of(hc("RUN", {})) == 1
    assert concurrent_jobs_of(hc("MULTIRUN", {"_target_": "hydra._internal.core_plugins.basic_launcher.BasicLauncher"})) == 1
    joblib = "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher"
    assert concurrent_jobs_of(hc("MULTIRUN", {"_target_": joblib, "n_jobs": -1})) == 2
    assert concurrent_jobs_of(hc("MULTIRUN", {"_target_": joblib, "n_jobs": 8})) == 2  # never above the cores
    local = "hydra_plugins.hydra_submitit_launcher.submitit_launcher.LocalLauncher"
    assert concurrent_jobs_of(hc("MULTIRUN", {"_target_": local})) == 2
    slurm = "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert concurrent_jobs_of(hc("MULTIRUN", {"_target_": slurm})) == 1


@pytest.mark.slow
def test_a_joblib_multirun_runs_each_job_on_one_thread(tmp_path):
    from tests.test_app import _cli

    p = _cli("-m", "hydra/launcher=joblib", "rnn.beta=0.3,0.6", "sim.steps=50", "sweep.seeds=1",
             "experiment.plots=false", "sim.progress=false", f"hydra.sweep.dir={tmp_path}")
    assert p.returncode == 0, p.stderr[-2000:]
    for job in "01":
        assert json.loads((tmp_path / job / "timing.json").read_text())["torch_threads"] == 1


def test_simulate_applies_the_thread_policy_and_restores_the_callers_setting():
    """The library's run is as fast as the CLI's: simulate takes sim.threads' policy itself."""
    import torch

    from rnnctl import FaultSet, GaitTrajectory, simulate

    model, ctl = biped_and_pd()
    seen = []
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        def probe(k, state):
            seen.append(torch.get_num_threads())

        res = simulate(model, ctl, GaitTrajectory(), 20, 2, FaultSet([], 2), record=(), checkpoint_every=5,
                       on_checkpoint=probe)
        assert seen and set(seen) == {1} and res.threads == 1  # auto: one thread below 256 rollouts
        assert torch.get_num_threads() == 2  # the caller's setting, back
        seen.clear()
        res = simulate(model, ctl, GaitTrajectory(), 20, 2, record=(), checkpoint_every=5, on_checkpoint=probe,
                       threads=None)
        assert set(seen) == {2} and res.threads == 2  # None: left as the caller has it
        with pytest.raises(ValueError, match="threads must be 'auto'"):
            simulate(model, ctl, GaitTrajectory(), 20, 2, threads="many")
    finally:
        torch.set_num_threads(before)
