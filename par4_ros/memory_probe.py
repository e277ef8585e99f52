"""Where a process's memory goes, sampled while it runs: for soaks that must tell a leak from an allocator.

A process's resident memory (VmRSS) can grow for three different reasons, each with its own remedy:
Python objects that are kept (a leak in our code: `sys.getallocatedblocks()` grows), memory that C
code (rclpy, the rmw, numpy) allocates and keeps (glibc's bytes in use grow while Python's blocks do
not), or memory that was freed but that glibc keeps in its arenas for later (its free bytes grow,
and `malloc_trim(0)` gives them back). `MemorySample` reads all three; `MemoryProbe` writes one
JSON line per period to a file, in a thread of its own, so a soak can say which one grew.

glibc's `mallinfo2()` (glibc >= 2.33) sums every arena: `arena` + `hblkhd` are the bytes glibc got
from the kernel (heap and mmap'd blocks), `uordblks` + `hblkhd` the bytes in use, `fordblks` the free
bytes it holds. On another C library (musl) those fields are None.

Turned on for a node by the environment: `PAR4_MEMORY_PROBE=DIR` writes DIR/<program>.jsonl every
`PAR4_MEMORY_PROBE_PERIOD` s (default 60; tools/soak.py sets both). `PAR4_MEMORY_PROBE_TRIM=1` also
calls `malloc_trim(0)` after each sample and records the RSS after it: what the allocator held.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import gc
import json
import os
import pathlib
import re
import sys
import threading
import time

__all__ = ["MemorySample", "MemoryProbe", "sample_memory", "probe_from_environment", "release_free_memory"]


class _MallInfo2(ctypes.Structure):
    # glibc's struct mallinfo2: ten size_t fields, in this order (malloc.h)
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
                 "fordblks", "keepcost")]


def _libc():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "mallinfo2") else None


_LIBC = _libc()
if _LIBC is not None:
    _LIBC.mallinfo2.restype = _MallInfo2
    _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
    _LIBC.malloc_trim.restype = ctypes.c_int


@dataclasses.dataclass(frozen=True)
class MemorySample:
    time: float                    # s, time.monotonic()
    rss_mb: float                  # VmRSS
    python_blocks: int             # sys.getallocatedblocks(): Python objects' memory blocks alive
    gc_objects: int                # objects the cycle collector tracks
    threads: int                   # threads of the process (from /proc)
    malloc_in_use_mb: float | None   # glibc: uordblks + hblkhd
    malloc_free_mb: float | None     # glibc: fordblks (freed, kept in the arenas)
    malloc_system_mb: float | None   # glibc: arena + hblkhd (got from the kernel)
    rss_after_trim_mb: float | None = None

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _status_field(text: str, name: str) -> int:
    found = re.search(rf"^{name}:\s+(\d+)", text, re.MULTILINE)
    return int(found.group(1)) if found else 0


def _rss_mb() -> float:
    try:
        return _status_field(pathlib.Path("/proc/self/status").read_text(), "VmRSS") / 1024.0
    except OSError:
        return float("nan")


def release_free_memory() -> bool:
    """Give the memory glibc holds free back to the kernel (malloc_trim(0)); False where there is no
    glibc. Worth it after work whose arrays were large (a goal's plan: several MB of samples): glibc
    raises its mmap threshold to the largest block freed so far, so later large arrays come from its
    heap and stay resident when freed, and the RSS of a long-running node drifts up with the goals'
    working sets (issue 16's soak). ctypes releases the GIL during the call (a few ms)."""
    if _LIBC is None:
        return False
    _LIBC.malloc_trim(0)
    return True


def sample_memory(trim: bool = False) -> MemorySample:
    """One sample of this process. trim=True also gives glibc's free memory back (malloc_trim(0))
    and records the RSS after it."""
    try:
        status = pathlib.Path("/proc/self/status").read_text()
    except OSError:
        status = ""
    mb = 1.0 / (1024.0 * 1024.0)
    in_use = free = system = None
    if _LIBC is not None:
        info = _LIBC.mallinfo2()
        in_use, free, system = ((info.uordblks + info.hblkhd) * mb, info.fordblks * mb,
                                (info.arena + info.hblkhd) * mb)
    after = _rss_mb() if trim and release_free_memory() else None
    return MemorySample(time=time.monotonic(), rss_mb=_status_field(status, "VmRSS") / 1024.0,
                        python_blocks=sys.getallocatedblocks(), gc_objects=len(gc.get_objects()),
                        threads=_status_field(status, "Threads"), malloc_in_use_mb=in_use,
                        malloc_free_mb=free, malloc_system_mb=system, rss_after_trim_mb=after)


class MemoryProbe:
    """Writes a sample_memory() as one JSON line to `path` every `period` s until stop()."""

    def __init__(self, path: str | os.PathLike, period: float = 60.0, trim: bool = False):
        if not (0.0 < period <= 86400.0):
            raise ValueError(f"memory probe period must be in (0, 86400] s, got {period!r}")
        self.path = pathlib.Path(path)
        self.period = float(period)
        self.trim = bool(trim)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="par4-memory-probe", daemon=True)

    def start(self) -> "MemoryProbe":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)

    def _run(self) -> None:
        with open(self.path, "a", encoding="utf-8") as out:
            while True:
                out.write(json.dumps(sample_memory(self.trim).as_dict()) + "\n")
                out.flush()
                if self._stop.wait(self.period):
                    return


def probe_from_environment(program: str, environ=os.environ) -> MemoryProbe | None:
    """The probe PAR4_MEMORY_PROBE asks for (None when unset); a bad period is one line on stderr
    and no probe: a diagnostic never stops a node."""
    directory = environ.get("PAR4_MEMORY_PROBE", "")
    if not directory:
        return None
    try:
        period = float(environ.get("PAR4_MEMORY_PROBE_PERIOD", "60"))
        probe = MemoryProbe(pathlib.Path(directory) / f"{program}.jsonl", period,
                            trim=environ.get("PAR4_MEMORY_PROBE_TRIM", "") == "1")
    except ValueError as error:
        print(f"{program}: PAR4_MEMORY_PROBE ignored: {error}", file=sys.stderr, flush=True)
        return None
    return probe.start()
