import os
from pathlib import Path

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True, scope="module")
def _float64_default():
    """Tensors made without a dtype are float64 in the tests (physics and derivative checks),
    restored afterwards so that no test module changes another's default."""
    import torch

    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


@pytest.fixture(autouse=True)
def _no_shared_scan_programs():
    """Each test starts without the scan programs an earlier test of its worker compiled
    (rnnctl.sim.scan.SHARED_PROGRAMS, and the kept ones it holds: rnnctl.sim.kept.PROGRAMS), so
    that what a test sees compile does not depend on the tests before it in its process."""
    import sys

    for name, held in (("rnnctl.sim.scan", "SHARED_PROGRAMS"), ("rnnctl.sim.kept", "PROGRAMS")):
        module = sys.modules.get(name)
        if module is not None:
            getattr(module, held).clear()
    yield


@pytest.fixture
def compose_cfg():
    """compose(overrides) -> the validated AppConfig, through Hydra's compose API."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from rnnctl.experiments.config import register_configs, to_app_config

    register_configs()

    def _compose(*overrides):
        GlobalHydra.instance().clear()
        with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
            return to_app_config(compose("config", overrides=list(overrides)))

    yield _compose
    GlobalHydra.instance().clear()


# ---------------------------------------------------------------- parallel workers
def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (the project's default, pyproject.toml): one worker a core this process may
    use, at most 4 (each worker holds its own torch and inductor, and the compile-bound tests
    use two cores already); on one core none, the tests then run in this process."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return 0 if cores < 2 else min(cores, 4)


# ---------------------------------------------------------------- background checks
# A test marked ``background("module:function")`` gets that function's result (what it
# torch.saves to the path it is given) through the ``background_result`` fixture. The function
# runs in a subprocess started as soon as the run's tests are collected, so that a check bound
# by a long compile (the Panda's scan, minutes with an empty inductor cache) overlaps the rest of
# the suite instead of adding its whole compile to the wall time (on 2 cores, only part of it:
# the suite's own compiles use both cores much of the time).
#
# With parallel workers (pytest-xdist) every worker collects every test, and the test may run
# in a worker other than the one that started its check. So the checks live in one directory
# of the run, made by the main process before the workers start (they inherit it through the
# environment): the first worker to claim a check's folder starts it, the subprocess writes its
# exit status there when it ends, and whichever worker runs the test waits for that file. The
# main process stops what is still running and removes the directory when the run ends.
_RUN_DIR = "RNNCTL_TEST_BACKGROUND_DIR"
# The status is written without rnnctl (not its io.write_text), so that a check whose imports
# fail still reports their traceback as a status, not as a process gone without one.
_RUNNER = """
import os, sys, traceback
from pathlib import Path
folder = Path(sys.argv[1])
rc = 1
try:
    import {module} as m
    m.{fn}(str(folder / "result.pt"))
    rc = 0
except BaseException:
    traceback.print_exc()
finally:
    (folder / "rc.part").write_text(str(rc))
    os.replace(folder / "rc.part", folder / "rc")
sys.exit(rc)
"""


def _is_worker(config) -> bool:
    return hasattr(config, "workerinput")


def pytest_configure(config):
    if not _is_worker(config):
        import tempfile

        os.environ[_RUN_DIR] = tempfile.mkdtemp(prefix="rnnctl-background-")


def pytest_unconfigure(config):
    if _is_worker(config) or not os.environ.get(_RUN_DIR):
        return
    import shutil
    import signal

    run_dir = Path(os.environ.pop(_RUN_DIR))
    for pid_file in run_dir.glob("*/pid"):  # a run stopped early leaves nothing behind
        if not (pid_file.parent / "rc").exists():
            try:
                os.kill(int(pid_file.read_text()), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass
    shutil.rmtree(run_dir, ignore_errors=True)


def _check_dir(nodeid: str) -> Path:
    import hashlib

    return Path(os.environ[_RUN_DIR]) / hashlib.sha1(nodeid.encode()).hexdigest()[:16]


def _start_background(nodeid: str, target: str) -> None:
    """Start the check unless another worker of this run has (the folder is the claim)."""
    import subprocess
    import sys

    from rnnctl.experiments.io import write_text

    folder = _check_dir(nodeid)
    try:
        folder.mkdir(parents=True)
    except FileExistsError:
        return
    module, fn = target.split(":")
    # Its output goes to a file, not a pipe: a pipe nobody reads until the test runs would fill
    # and stall the subprocess.
    with open(folder / "output.txt", "w") as log:
        proc = subprocess.Popen([sys.executable, "-c", _RUNNER.format(module=module, fn=fn), str(folder)], cwd=ROOT,
                                stdout=log, stderr=subprocess.STDOUT)
    write_text(folder / "pid", str(proc.pid))  # whole or absent for a worker reading it


def pytest_collection_finish(session):
    if session.config.option.collectonly:
        return
    for item in session.items:
        mark = item.get_closest_marker("background")
        skipped = any(m.args and m.args[0] is True for m in item.iter_markers("skipif"))
        if mark is not None and not skipped and not any(True for _ in item.iter_markers("skip")):
            _start_background(item.nodeid, mark.args[0])


def _wait_for(folder: Path, timeout_s: float = 1800.0) -> int:
    import time

    deadline = time.monotonic() + timeout_s
    while not (folder / "rc").exists():
        pid_file = folder / "pid"
        if pid_file.exists() and not _alive(int(pid_file.read_text())) and not (folder / "rc").exists():
            return -1  # killed before it could write its status
        if time.monotonic() > deadline:
            return -2
        time.sleep(0.2)
    return int((folder / "rc").read_text())


def _alive(pid: int) -> bool:
    try:
        waited, _ = os.waitpid(pid, os.WNOHANG)  # our own child: reap it, or it stays a zombie
        return waited == 0
    except ChildProcessError:  # another worker's child
        try:  # a zombie (ended, not yet reaped by its parent) counts as ended
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except (FileNotFoundError, IndexError):
            return False
        except OSError:  # no /proc: ask the kernel whether the pid exists
            try:
                os.kill(pid, 0)
                return True
            except ProcessLookupError:
                return False


@pytest.fixture
def background_result(request):
    import torch

    mark = request.node.get_closest_marker("background")
    folder = _check_dir(request.node.nodeid)
    if not folder.exists():  # not started at collection (run some other way)
        _start_background(request.node.nodeid, mark.args[0])
    rc = _wait_for(folder)
    text = (folder / "output.txt").read_text(errors="replace")
    status = {-1: "it ended without a status: killed?", -2: "no status within 30 minutes"}.get(rc, f"exit {rc}")
    assert rc == 0, f"the background check {mark.args[0]} failed ({status}):\n{text[-4000:]}"
    return torch.load(folder / "result.pt", weights_only=True)
