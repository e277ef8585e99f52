"""The memory probe tells Python objects, C allocations and the allocator's free memory apart (no ROS)."""
import ctypes
import json
import time

import pytest

from par4_ros import memory_probe
from par4_ros.memory_probe import MemoryProbe, probe_from_environment, release_free_memory, sample_memory

def _libc():
    libc = memory_probe._LIBC
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    return libc


glibc = pytest.mark.skipif(memory_probe._LIBC is None, reason="needs glibc's mallinfo2 (glibc >= 2.33)")


def test_python_objects_kept_show_as_python_blocks():
    before = sample_memory()
    kept = [object() for _ in range(200_000)]
    after = sample_memory()
    assert after.python_blocks - before.python_blocks >= 190_000
    del kept


@glibc
def test_a_c_allocation_shows_in_use_and_not_as_python_blocks():
    libc = _libc()
    before = sample_memory()
    blocks = (ctypes.c_void_p * 10_000)()  # one Python object, 10,000 C blocks of 4 kB
    for k in range(len(blocks)):
        blocks[k] = libc.malloc(4096)  # 40 MB below the mmap threshold: in the arenas
    during = sample_memory()
    for block in blocks:
        libc.free(block)
    after = sample_memory()
    assert during.malloc_in_use_mb - before.malloc_in_use_mb == pytest.approx(40.96, abs=2.0)
    assert abs(during.python_blocks - before.python_blocks) < 1_000
    # freed: no longer in use, kept by the allocator (until trimmed) or given back
    assert after.malloc_in_use_mb - before.malloc_in_use_mb < 2.0


def test_the_probe_writes_a_line_per_period_until_stopped(tmp_path):
    probe = probe_from_environment("trajectory", {"PAR4_MEMORY_PROBE": str(tmp_path),
                                                  "PAR4_MEMORY_PROBE_PERIOD": "0.05"})
    deadline = time.monotonic() + 10.0
    path = tmp_path / "trajectory.jsonl"
    while time.monotonic() < deadline and (not path.exists() or len(path.read_text().splitlines()) < 3):
        time.sleep(0.02)
    probe.stop()
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    assert len(rows) >= 3
    assert all(rows[k + 1]["time"] > rows[k]["time"] for k in range(len(rows) - 1))
    assert rows[0]["rss_mb"] > 1.0 and rows[0]["threads"] >= 2
    count = len(rows)
    time.sleep(0.2)
    assert len(path.read_text().splitlines()) == count  # stopped


@pytest.mark.parametrize("period", ["0", "-1", "nan", "inf", "soon"])
def test_a_bad_period_is_one_line_and_no_probe(tmp_path, capsys, period):
    assert probe_from_environment("kinematics", {"PAR4_MEMORY_PROBE": str(tmp_path),
                                                 "PAR4_MEMORY_PROBE_PERIOD": period}) is None
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "kinematics: PAR4_MEMORY_PROBE ignored" in err


def test_unset_means_no_probe():
    assert probe_from_environment("kinematics", {}) is None
    with pytest.raises(ValueError):
        MemoryProbe("/tmp/x.jsonl", period=0.0)


@glibc
def test_release_free_memory_returns_what_the_heap_held():
    libc = _libc()
    blocks = (ctypes.c_void_p * 20_000)()
    for k in range(len(blocks)):
        blocks[k] = libc.malloc(4096)
    for k in range(len(blocks) - 1):  # the last one pins the heap's top: only trim can return the rest
        libc.free(blocks[k])
    held = sample_memory()
    assert held.malloc_free_mb > 60.0
    assert release_free_memory()
    after = sample_memory(trim=True)
    assert after.rss_mb < held.rss_mb - 40.0 and after.rss_after_trim_mb < held.rss_mb - 40.0
    assert after.malloc_in_use_mb == pytest.approx(held.malloc_in_use_mb, abs=1.0)
    libc.free(blocks[-1])
