"""The machine's floor for the CAN benchmarks: what this machine allows a real-time loop.

Machine figures first (machine_stall_*): a probe in a process of its own (C if gcc is there, else
Python with gc off), SCHED_FIFO if permitted, spins on the monotonic clock and records the longest
gap between two reads and how often a gap exceeds 1 ms: the time the machine takes the CPU away from
a thread that never yields. No SYNC loop here can do better. It spins in windows of 20 ms with 2 ms
sleeps: a FIFO thread that never sleeps is throttled by the kernel itself (sched_rt_runtime_us,
950 ms of each second by default), a gap of 50 ms a second that is no stall of the machine and that
the SYNC thread, asleep most of each period, never meets.

The floor's twin (FloorTwin): a C program on the SYNC loop's schedule (same period, deadlines, CPU,
one priority above the SYNC thread) beside a stream, whose lateness and missed periods are the bar
the stream is held to (benchmarks/can.py).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time

from . import Figure

PROBE_WINDOW, PROBE_SLEEP = 0.020, 0.002  # s: spin, then sleep (91 % duty, under the RT throttle)
PROBE_PRIORITY = 80  # as the SYNC thread runs in stream()

# argv: seconds, priority, window, sleep. Prints: longest gap (s), gaps > 1 ms, s spun, 1 if FIFO.
_PROBE_C = r"""
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + t.tv_nsec * 1e-9; }
int main(int argc, char **argv) {
    if (argc < 5) return 2;
    double seconds = atof(argv[1]), window = atof(argv[3]), rest = atof(argv[4]);
    struct sched_param param = { .sched_priority = atoi(argv[2]) };
    int fifo = param.sched_priority > 0 && sched_setscheduler(0, SCHED_FIFO, &param) == 0;
    double start = now(), worst = 0.0, spun = 0.0;
    long over = 0;
    struct timespec pause = { 0, (long)(rest * 1e9) };
    while (now() - start < seconds) {
        double begin = now(), last = begin, end = begin + window, t;
        do {
            t = now();
            if (t - last > worst) worst = t - last;
            if (t - last > 1e-3) over++;
            last = t;
        } while (t < end);
        spun += last - begin;
        nanosleep(&pause, NULL);
    }
    printf("%.9f %ld %.6f %d\n", worst, over, spun, fifo);
    return 0;
}
"""

_PROBE_PY = """
import gc, os, sys, time
gc.disable()
seconds, priority, window, rest = float(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
fifo = 0
if priority > 0:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        fifo = 1
    except (AttributeError, OSError):
        pass
clock = time.monotonic
start = clock()
worst, over, spun = 0.0, 0, 0.0
while clock() - start < seconds:
    begin = last = clock()
    end = begin + window
    while True:
        t = clock()
        gap = t - last
        if gap > worst:
            worst = gap
        if gap > 1e-3:
            over += 1
        last = t
        if t >= end:
            break
    spun += last - begin
    time.sleep(rest)
print(worst, over, spun, fifo)
"""


# The floor: a C twin of the SYNC schedule (issue 14). Same period, SCHED_FIFO, the same
# sleep-until-deadline, running at the same time as the stream; its lateness and missed periods are
# what this machine allows any SYNC loop. argv: seconds, period, priority, CPU (-1: any), the monotonic
# time of a deadline of its schedule (0: a period from now; else the first one after now on that grid).
# Prints: p99 lateness (s), missed periods, ticks, 1 if FIFO, longest lateness (s).
# Its own bookkeeping must not cost the stream it measures: the record of lateness is touched before
# it takes real-time priority (no page faults on its schedule), and it gives the priority back before
# sorting it (a minute of ticks sorted at SCHED_FIFO one above the SYNC thread, on its CPU, held the
# stream off it for 5.8-12 ms as the twin ended: the longest stall of the 1 kHz figure, and ours only
# in name).
_TWIN_C = r"""
#define _GNU_SOURCE
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
static int cmp(const void *a, const void *b) { double x = *(const double *)a, y = *(const double *)b; return (x > y) - (x < y); }
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + t.tv_nsec * 1e-9; }
int main(int argc, char **argv) {
    if (argc < 4) return 2;
    double seconds = atof(argv[1]), period = atof(argv[2]);
    struct sched_param param = { .sched_priority = atoi(argv[3]) };
    int cpu = argc > 4 ? atoi(argv[4]) : -1;
    if (cpu >= 0) { cpu_set_t set; CPU_ZERO(&set); CPU_SET(cpu, &set); if (sched_setaffinity(0, sizeof set, &set)) return 3; }
    long capacity = (long)(seconds / period) + 16, n = 0, missed = 0, k = 1;
    double *late = malloc(capacity * sizeof(double));
    if (!late) return 4;
    memset(late, 0, capacity * sizeof(double));  /* every page faulted in now, before the schedule */
    int fifo = param.sched_priority > 0 && sched_setscheduler(0, SCHED_FIFO, &param) == 0;
    double start = now(), longest = 0.0;
    double grid = argc > 5 ? atof(argv[5]) : 0.0;
    if (grid > 0.0) { double t = start; start = grid; while (start + period <= t) start += period; while (start > t) start -= period; }
    while (n < capacity) {
        double deadline = start + k * period;
        if (deadline - start > seconds) break;
        struct timespec t = { (time_t)deadline, (long)((deadline - (time_t)deadline) * 1e9) };
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &t, NULL);
        double lateness = now() - deadline;
        if (lateness > longest) longest = lateness;
        if (lateness >= period) { long skipped = (long)(lateness / period); missed += skipped; k += skipped; lateness -= skipped * period; }
        late[n++] = lateness;
        k++;
    }
    struct sched_param normal = { .sched_priority = 0 };
    sched_setscheduler(0, SCHED_OTHER, &normal);
    qsort(late, n, sizeof(double), cmp);
    printf("%.9f %ld %ld %d %.9f\n", n ? late[(long)(0.99 * (n - 1))] : 0.0, missed, n, fifo, longest);
    return 0;
}
"""


def _compile(source: str, directory: str, name: str) -> str | None:
    compiler = shutil.which("gcc") or shutil.which("cc")
    if not compiler:
        return None
    path, binary = os.path.join(directory, name + ".c"), os.path.join(directory, name)
    with open(path, "w", encoding="ascii") as stream:
        stream.write(source)
    try:
        built = subprocess.run([compiler, "-O2", "-o", binary, path], capture_output=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    return binary if built.returncode == 0 else None


class FloorTwin:
    """The C twin of one stream's SYNC schedule, running beside it (None figures without a compiler).

    cpu: the CPU the bus process's threads run on (realtime_cpu), the twin then pinned there too: on this
    VM the host stalls each virtual CPU on its own, so a twin on the other CPU measures stalls the stream
    never met and misses the ones it did (side by side, unpinned: stalls at different times; pinned
    together: the same stalls, to the millisecond). There it runs one priority above the SYNC thread, so
    it never waits behind the bus process's own work (at the same priority it queues behind any SYNC
    tick still running at its deadline; under load 15 it then missed 580 periods to the stream's 162);
    and on the SYNC loop's own deadlines (grid: their origin, DriveMaster.sync_deadlines),
    over the stream's own window (bus_process_stream). The host's stalls here (1-3 ms, some longer) cost
    a period or not depending on where the deadlines fall: half a period out of phase (as it ran until
    2026-12-24 23:40; then on a SYNC's send stamp, 0.1-0.2 ms after its deadline) the twin and the
    stream sampled different instants, and the same stall counted for one and not for the other (misses
    a minute on either side by chance). At the shared deadline the twin goes first, for microseconds,
    and never waits behind a SYNC tick."""

    def __init__(self, period: float, seconds: float, priority: int, cpu: int = -1, grid: float = 0.0):
        self._directory = tempfile.TemporaryDirectory(prefix="par4_twin_")
        binary = _compile(_TWIN_C, self._directory.name, "twin")
        self.cpu = cpu
        self.process = None if binary is None else subprocess.Popen(
            [binary, str(seconds), str(period), str(priority), str(cpu), repr(grid)], stdout=subprocess.PIPE,
            text=True)

    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def result(self) -> dict | None:
        if self.process is None:
            return None
        try:
            out, _ = self.process.communicate(timeout=60)
            p99, missed, ticks, fifo, longest = out.split()
            return {"p99_ms": float(p99) * 1e3, "missed": int(missed), "ticks": int(ticks), "fifo": fifo == "1",
                    "max_ms": float(longest) * 1e3, "cpu": self.cpu}
        except (subprocess.SubprocessError, ValueError):
            self.process.kill()
            return None
        finally:
            self._directory.cleanup()


def _steal_and_total() -> tuple[int, int]:
    """(steal, all) jiffies of all CPUs so far (/proc/stat): the hypervisor's share, when it says."""
    with open("/proc/stat", encoding="ascii") as stat:
        return _steal_of(stat.readline())


def _steal_of(line: str) -> tuple[int, int]:
    """(steal, all) jiffies of one /proc/stat cpu line."""
    values = [int(v) for v in line.split()[1:]]
    return (values[7] if len(values) > 7 else 0), sum(values[:8])


def cpu_steal_and_total(cpu: int) -> tuple[int, int] | None:
    """(steal, all) jiffies of one CPU so far (/proc/stat's cpuN line; cpu < 0, not pinned: all CPUs),
    None where it is not listed."""
    try:
        if cpu < 0:
            return _steal_and_total()
        with open("/proc/stat", encoding="ascii") as stat:
            for line in stat:
                if line.startswith(f"cpu{cpu} "):
                    return _steal_of(line)
    except OSError:
        pass
    return None


def steal_percent(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """The hypervisor's share of a CPU's time between two cpu_steal_and_total readings."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return 100.0 * (after[0] - before[0]) / (after[1] - before[1])


def stall_probe(seconds: float = 10.0) -> dict | None:
    """Run the probe (see the module docstring); None if it could not run at all."""
    with tempfile.TemporaryDirectory(prefix="par4_probe_") as directory:
        command, language = [sys.executable, "-c", _PROBE_PY], "python"
        compiler = shutil.which("gcc") or shutil.which("cc")
        if compiler:
            source, binary = os.path.join(directory, "probe.c"), os.path.join(directory, "probe")
            with open(source, "w", encoding="ascii") as stream:
                stream.write(_PROBE_C)
            try:
                built = subprocess.run([compiler, "-O2", "-o", binary, source], capture_output=True, timeout=60)
                if built.returncode == 0:
                    command, language = [binary], "C"
            except (OSError, subprocess.SubprocessError):
                pass
        arguments = [str(seconds), str(PROBE_PRIORITY), str(PROBE_WINDOW), str(PROBE_SLEEP)]
        try:
            steal0, total0 = _steal_and_total()
        except (OSError, ValueError):
            steal0 = total0 = None
        try:
            done = subprocess.run(command + arguments, capture_output=True, text=True, timeout=seconds + 30)
            worst, over, spun, fifo = done.stdout.split()
            worst, over, spun, fifo = float(worst), int(over), float(spun), fifo == "1"
        except (OSError, subprocess.SubprocessError, ValueError):
            return None
        steal = None
        if steal0 is not None:
            try:
                steal1, total1 = _steal_and_total()
                steal = 100.0 * (steal1 - steal0) / max(total1 - total0, 1)
            except (OSError, ValueError):
                pass
    if spun <= 0:
        return None
    return {"max_ms": worst * 1e3, "per_min": over / spun * 60.0, "spun_s": spun, "fifo": fifo,
            "language": language, "steal_percent": steal}


def machine_figures(seconds: float) -> list[Figure]:
    try:
        probe = stall_probe(seconds)
    except Exception:  # the probe explains figures; it must never cost them
        probe = None
    if probe is None:
        return []
    scheduling = f"SCHED_FIFO {PROBE_PRIORITY}" if probe["fifo"] else "normal scheduling"
    how = (f"{probe['language']} probe, {scheduling}, "
           f"{probe['spun_s']:.1f} s spun in {PROBE_WINDOW * 1e3:.0f} ms windows (sleeping {PROBE_SLEEP * 1e3:.0f} ms "
           f"between: under the kernel's RT throttle)")
    steal = f"; hypervisor steal {probe['steal_percent']:.1f} % of CPU time meanwhile" \
        if probe["steal_percent"] is not None else ""
    return [
        Figure("machine_stall_max_ms", probe["max_ms"], "ms",
               f"longest time a loop that never yields lost the CPU ({how}){steal}: no SYNC loop on this "
               f"machine can beat it, so SYNC lateness up to this is the machine's, not the bridge's"),
        Figure("machine_stalls_over_1ms_per_min", probe["per_min"], "1/min",
               "how often that loop lost the CPU for more than 1 ms: the rate of missed-period risks "
               "at 1 kHz (and of > 0.5 ms lateness) that no SYNC loop here can avoid"),
    ]
