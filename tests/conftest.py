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


# ---------------------------------------------------------------- background checks
# A test marked ``background("module:function")`` gets that function's result (what it
# torch.saves to the path it is given) through the ``background_result`` fixture. The function
# runs in a subprocess started as soon as the run's tests are collected, so that a check bound
# by a long compile (the Panda's scan, minutes with an empty inductor cache) overlaps the rest of
# the suite instead of adding its whole compile to the wall time (on 2 cores, only part of it:
# the suite's own compiles use both cores much of the time).
_BACKGROUND: dict[str, tuple] = {}


def _start_background(nodeid: str, target: str) -> None:
    import subprocess
    import sys
    import tempfile

    module, fn = target.split(":")
    out = Path(tempfile.mkdtemp(prefix="rnnctl-background-")) / "result.pt"
    code = f"import {module} as m; m.{fn}({str(out)!r})"
    # Its output goes to a file, not a pipe: a pipe nobody reads until the test runs would fill
    # and stall the subprocess.
    with open(out.with_name("output.txt"), "w") as log:
        proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    _BACKGROUND[nodeid] = (proc, out)


def pytest_collection_finish(session):
    if session.config.option.collectonly:
        return
    for item in session.items:
        mark = item.get_closest_marker("background")
        skipped = any(m.args and m.args[0] is True for m in item.iter_markers("skipif"))
        if mark is not None and not skipped and not any(True for _ in item.iter_markers("skip")):
            _start_background(item.nodeid, mark.args[0])


def pytest_sessionfinish(session):
    for proc, _ in _BACKGROUND.values():  # a run stopped early leaves nothing behind
        if proc.poll() is None:
            proc.kill()


@pytest.fixture
def background_result(request):
    import shutil

    import torch

    mark = request.node.get_closest_marker("background")
    if request.node.nodeid not in _BACKGROUND:  # not started at collection (run some other way)
        _start_background(request.node.nodeid, mark.args[0])
    proc, out = _BACKGROUND[request.node.nodeid]
    proc.wait(timeout=1800)
    text = out.with_name("output.txt").read_text(errors="replace")
    assert proc.returncode == 0, f"the background check {mark.args[0]} failed:\n{text[-4000:]}"
    result = torch.load(out, weights_only=True)
    shutil.rmtree(out.parent, ignore_errors=True)
    return result
