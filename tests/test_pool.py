"""rnnctl.sim.pool: the buffer pool the compiled scan allocates from (its use inside a scan,
and that a scan with it equals one without bit for bit: tests/test_scan.py)."""
import threading

import pytest
import torch

from rnnctl.sim import compiled, pool

pytestmark = pytest.mark.skipif(compiled.compiler_problem() is not None, reason="no C++ compiler to build the pool")


def test_small_buffers_come_from_the_pool_inside_the_context_and_from_torch_after_it():
    start = pool.stats()
    with pool.pooled_buffers():
        x = torch.arange(10, dtype=torch.float64)
        for _ in range(100):
            x = x * 1.0 + 1.0  # a new buffer every operation, the one before freed
        inside = pool.stats()
        assert x.data_ptr() % 64 == 0  # aligned as torch's own CPU buffers
        big = torch.zeros((1 << 20) // 8 + 1, dtype=torch.float64)  # past the largest pooled size
        assert pool.stats()["hits"] == inside["hits"] and pool.stats()["misses"] == inside["misses"]
    assert inside["installs"] == start["installs"] + 1
    assert inside["hits"] - start["hits"] >= 150  # reused, not newly allocated
    assert inside["misses"] - start["misses"] <= 10
    assert torch.equal(x, torch.arange(10, dtype=torch.float64) + 100) and big.abs().sum() == 0
    after = pool.stats()
    assert after["cached"] == 0  # what the pool held is freed at the context's end
    y = torch.ones(10) * 2  # torch's allocator again: the pool counts nothing
    assert (pool.stats()["hits"], pool.stats()["misses"]) == (after["hits"], after["misses"])
    del x  # a pooled buffer freed after the pool was taken out goes back to the heap
    with pool.pooled_buffers():  # nested contexts share one installation
        with pool.pooled_buffers():
            z = y + 1
        z = z + 1
    assert pool.stats()["installs"] == after["installs"] + 1 and torch.equal(z, torch.full((10,), 4.0))


def test_threads_allocate_from_the_pool_at_once():
    results = {}

    def work(i):
        v = torch.full((7,), float(i), dtype=torch.float64)
        for _ in range(2000):
            v = v * 1.0 + 1.0
        results[i] = v

    with pool.pooled_buffers():
        threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    for i in range(4):
        assert torch.equal(results[i], torch.full((7,), i + 2000.0, dtype=torch.float64))


def test_a_pool_that_cannot_be_built_is_left_out_after_one_line(monkeypatch, tmp_path, capsys):
    pool.library()  # (waits for a build that a ScanBlock may have started in the background)
    monkeypatch.setattr(pool, "_lib", None)
    monkeypatch.setattr(pool, "_problem", None)
    monkeypatch.setattr(pool, "SOURCE", tmp_path / "missing.cpp")
    with pool.pooled_buffers():
        x = torch.ones(3) + 1
    assert torch.equal(x, torch.full((3,), 2.0))
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "buffer pool is off" in err[0]
    with pool.pooled_buffers():  # said once
        pass
    assert capsys.readouterr().err == "" and pool.stats()["installs"] == 0
