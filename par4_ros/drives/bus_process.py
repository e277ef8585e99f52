"""The bus process: the CANopen master (SYNC, RPDOs, TPDO reception, safety checks) and, when
simulating, the simulated drives, in a Python process of its own that imports no ROS (issue 14).

Why a process: in one interpreter the SYNC thread waits for the GIL behind rclpy, DDS callbacks,
message conversion and whatever else the node's process runs; a slow callback, a garbage collection
of the node's objects or a stopped node process then holds the bus. Here nothing but the bus runs:
- gc: everything built at start-up is frozen (gc.freeze), and so is whatever survives a young
  collection from then on (freeze_young_survivors), so collections only ever look at the young
  objects of the loop, never at the whole heap nor at the loop's histories; and the collector never
  runs on its own: the SYNC thread collects every few ticks, right after one (young_collections);
- memory locked (mlockall) and the SYNC thread SCHED_FIFO (`realtime_priority`) where the system
  permits it; where not, one line on stderr says so and the bus runs without;
- SIGINT is ignored (Ctrl-C in a terminal reaches the whole process group): the node closes the bus
  in order (quick stop, disable, NMT stop); if the node dies, the end of its connection does the same.

The node talks to this process over one socket (multiprocessing.connection framing, pickled
requests): whole trajectories go in ahead of time, states come out when the node asks for them.
The process never waits for the node: a node that stalls (SIGSTOP, a slow callback) only delays its
own requests, while the trajectory already here plays on. A node silent for `node_timeout` after the
last trajectory has ended is taken for gone: quick stop (a robot nobody can halt through ROS does not
stay enabled).

Started by bus_client.BusClient as `python -m par4_ros.drives.bus_process FD`.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import queue
import signal
import sys
import threading
import time
import traceback
from multiprocessing.connection import Connection
from typing import Any, Optional

# Requests the node may make: (kind, name) -> how it is served. Nothing else is reachable.
MASTER_CALLS = frozenset({"open", "boot", "enable", "disable", "halt", "reset_fault", "home", "calibrate", "fault",
                          "snapshot", "submit_trajectory", "lateness_percentile", "unhomed_joints",
                          "measurements_since", "submit_gripper_switch", "sync_plan_time"})
MASTER_ATTRIBUTES = frozenset({"measurement", "mode", "faults", "commanded", "fault_log", "booted", "boot_error",
                               "bus_state", "homed", "calibrated", "events", "sync_deadlines"})
PLAYER_CALLS = frozenset({"continuing", "expected_at", "shift"})
SIM_CALLS = frozenset({"inject_fault", "set_heartbeat", "freeze_tpdos", "record_arms", "arm_trace", "output_log",
                       "arm_samples", "extrapolated_periods", "backlog"})
# Served in a thread of their own: they wait for the drives (enable up to enable_timeout, homing ...).
SLOW = frozenset({"open", "boot", "enable", "reset_fault", "home", "calibrate"})
WATCHDOG_PERIOD = 0.05  # s between looks at the node's silence

MCL_CURRENT, MCL_FUTURE = 1, 2
YOUNG_COLLECTION_SPACING = 0.01  # s between the SYNC thread's collections (young_collections)
IDLE_COLLECTION = 1.0  # s without one of them before the watchdog thread collects instead


def lock_memory() -> str:
    """mlockall(MCL_CURRENT | MCL_FUTURE): no page of this process is swapped out or faulted in late."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            return f"memory not locked (mlockall: {os.strerror(ctypes.get_errno())}; needs CAP_IPC_LOCK or a " \
                   f"memlock limit above the process size)"
    except (OSError, AttributeError) as error:
        return f"memory not locked ({error})"
    return "memory locked"


def freeze_young_survivors(phase: str, info: dict) -> None:
    """gc callback: after each collection, what survived it is frozen, so no older generation ever holds
    anything to scan (a collection of generation 1 or 2 then looks at no more than one of generation 0).

    Measured at 1 kHz: the loop's histories (1024 Measurement objects, their tuples, the SYNC stamps)
    survive young collections and piled up in generation 1, whose collection, every 2.7 s in whichever
    thread allocates (the SYNC thread), took 1-2 ms: a missed period each time (8 of the 10 stalls
    the floor's twin on the same CPU did not have in 38 s). Frozen objects are still freed by reference
    counting when they die; what is given up is the collection of reference cycles that outlive a young
    collection (a cycle becomes garbage at once, as a failed request's exception and its frame, and is
    found by the next young collection unless one runs at that very moment)."""
    if phase == "stop":
        gc.freeze()


def young_collections(master, spacing: Optional[float] = None) -> None:
    """No automatic collection in this process: the SYNC thread collects the young generation itself,
    right after a tick's work, every `spacing` s (YOUNG_COLLECTION_SPACING).

    The collector's own trigger counts allocations minus deallocations, and the loop's histories churn
    (each tick's Measurement, SYNC stamp and frames replace the oldest, about 3800 objects alive and
    young at 1 kHz): the count hardly moves, the young generation fills with them, and the collection
    that finally comes, every 1.5-2.5 s in whichever thread allocates, scanned them all: 1-2.4 ms with
    the interpreter lock held (perf at 20 kHz: gc_collect_main, visit_decref in the SYNC thread and the
    simulated drives' in the stream's stalls), a missed period at 1 kHz. Collected every few ticks, the
    young generation holds a few ticks' survivors (frozen after it, freeze_young_survivors)."""
    gc.disable()
    every = round((YOUNG_COLLECTION_SPACING if spacing is None else spacing) / master.config.sync_period)
    master.young_collection_every = max(1, every)


def no_huge_pages() -> str:
    """No transparent huge pages for this process (prctl PR_SET_THP_DISABLE): numpy asks for them
    (madvise) for every array of 4 MB or more, and on this kernel (defrag: madvise) a page fault in such
    an array compacts memory synchronously, with the interpreter lock held, and khugepaged collapses
    pages in it: measured, 16 MB of huge pages in a streaming bus process, and khugepaged holding the
    bus process's CPU for 1.09 ms in one of its stalls. Small pages cost the bus nothing it does."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.prctl(41, 1, 0, 0, 0) != 0:  # PR_SET_THP_DISABLE
            return f"huge pages not disabled (prctl: {os.strerror(ctypes.get_errno())})"
    except (OSError, AttributeError) as error:
        return f"huge pages not disabled ({error})"
    return "no transparent huge pages"


def die_with_parent() -> None:
    """SIGTERM this process when the node's process ends (Linux prctl PR_SET_PDEATHSIG), a second line of
    defence behind the end of the connection."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class BusServer:
    """Serves one node's requests against one DriveMaster (and its simulated drives)."""

    def __init__(self, connection: Connection, setup: dict[str, Any]):
        from ..model import Par4Model
        from . import factory

        self.connection = connection
        self._send_lock = threading.Lock()
        params, par4_params = setup["params"], setup.get("par4_params")
        self.node_timeout = float(setup.get("node_timeout", 0.0))
        self.model = Par4Model.from_parameters(par4_params if par4_params is not None else params)
        self.master, self.sims, self.note = factory.build(params, self.model, par4_params=par4_params,
                                                          simulate=setup.get("simulate"),
                                                          sim_node_ids=setup.get("sim_node_ids"))
        self.par4_params = par4_params
        self._last_heard = time.monotonic()
        self._silence_latched = False
        self._closed = threading.Event()
        self._submissions: queue.Queue = queue.Queue()  # trajectories, checked in the order they came

    # -- requests ---------------------------------------------------------------------------------
    def serve(self) -> None:
        watchdog = threading.Thread(target=self._watch_node, name="bus-node-watchdog", daemon=True)
        watchdog.start()
        threading.Thread(target=self._submit_in_order, name="bus-submit", daemon=True).start()
        while not self._closed.is_set():
            try:
                request = self.connection.recv()
            except (EOFError, OSError):
                break  # the node is gone: stop the drives safely
            self._last_heard = time.monotonic()
            identifier, kind, name = request[0], request[1], request[2]
            if name in SLOW:
                threading.Thread(target=self._answer, args=(request,), name=f"bus-{name}", daemon=True).start()
            elif name in ("submit_trajectory", "submit", "submit_gripper_switch"):
                # Off this loop (a trajectory's checks take 1.5-2 ms a piece, the torque model longer per
                # point), in a thread below the bus's own (submission_priority), but one after the other in
                # the order they came: each trajectory replaces what would start at or after its own start,
                # so a stream's next piece checked before the one it follows would be dropped by it, and
                # the piece after that refused (it starts elsewhere than the hole): a quick stop.
                # A halt or disable sent after it is served at once on this loop: the trajectory carries
                # the stop count of its arrival and is refused if one came meanwhile.
                # A gripper switch goes the same way, after the trajectories that came before it: mapped
                # onto the bus's clock with the stream delay that a late trajectory being checked is
                # about to set (its plan plays that much later), not with the one before it.
                identifier, kind, name, args, kwargs = request
                if name != "submit_gripper_switch":
                    kwargs = {**kwargs, "stop_count": self.master.stop_count}
                self._submissions.put((identifier, kind, name, args, kwargs))
            else:
                self._answer(request)
            if kind == "server" and name == "close":
                break
        self.close()

    def _submit_in_order(self) -> None:
        priority = self.master.config.realtime_priority
        try:
            if priority > 0 and os.sched_getscheduler(0) == os.SCHED_FIFO:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(submission_priority(priority)))
        except OSError as error:  # (this thread is the only one that answers submissions: it must run)
            self.master._event(f"trajectory checks at the bus threads' priority ({error})")
        while True:
            request = self._submissions.get()
            if request is None:
                return
            self._answer(request)

    def _answer(self, request) -> None:
        identifier, kind, name, args, kwargs = request
        try:
            value = (True, self._handle(kind, name, args, kwargs))
        except BaseException as error:  # noqa: BLE001 - every failure goes back to the caller
            value = (False, _portable(error))
        if identifier is None:
            return  # a notification: nobody waits
        try:
            with self._send_lock:
                self.connection.send((identifier, *value))
        except (OSError, ValueError):
            pass  # the node is gone; serve() sees it too

    def _handle(self, kind: str, name: str, args, kwargs):
        master = self.master
        if kind == "master" and name in MASTER_CALLS:
            if name == "open":
                if self.sims is not None:
                    self.sims.start()
                return master.open()
            return getattr(master, name)(*args, **kwargs)
        if kind == "get" and name in MASTER_ATTRIBUTES:
            with master.lock:
                value = getattr(master, name)
                return value.copy() if hasattr(value, "copy") and not isinstance(value, str) else value
        if kind == "player" and name in PLAYER_CALLS:
            if name == "shift":  # what missed periods do to the stream (tests); under the master's lock
                with master.lock:
                    return master.player.shift(*args)
            return getattr(master.player, name)(*args, **kwargs)
        if kind == "player" and name == "stream_delay":
            return master.player.stream_delay
        if kind == "sims" and name in SIM_CALLS:
            if self.sims is None:
                raise RuntimeError("no simulated drives (simulate: false)")
            return getattr(self.sims, name)(*args, **kwargs)
        if kind == "server":
            if name == "ping":
                return time.monotonic()
            if name == "stats":
                return self.stats()
            if name == "threads":
                # Which thread is which (for chrt, taskset, perf and the like): name -> native id
                return {thread.name: thread.native_id for thread in threading.enumerate()}
            if name == "stall_spans":
                # The SYNC loop's last stalls (deadline, when it woke) on the master clock: to line them up
                # with a scheduler trace or a log
                with master.lock:
                    return list(master._stall_spans)
            if name == "submit":
                # One round trip for the node: whether a stream was playing when the trajectory arrived
                # (a refused replacement of it quick-stops, the node decides), and the submission.
                arrival = kwargs.get("received_time")
                streaming = master.player.continuing(master.clock() if arrival is None else arrival)
                return (*master.submit_trajectory(*args, **kwargs), streaming)
            if name == "reconfigure":
                return self.reconfigure(*args)
            if name == "close":
                self.close()
                return True
        raise ValueError(f"bus process: unknown request {kind} {name}")

    def stats(self):
        """The loop statistics without the per-tick lateness (the percentile is a request of its own)."""
        import collections
        import copy

        stats = self.master.stats
        with self.master.lock:
            light = copy.copy(stats)
            light.lateness = collections.deque()
            light.latencies = collections.deque(stats.latencies)
            light.stalls = collections.deque(stats.stalls)
        return light

    def reconfigure(self, params: dict) -> tuple[bool, str]:
        """New run-time parameters (the node checked them): config, limits, feed-forward models."""
        from ..config import ConfigError
        from ..model import Par4Model
        from . import factory
        from .bridge_config import BridgeConfig

        try:
            config = BridgeConfig.from_parameters(params)
            model = Par4Model.from_parameters(params)
        except (ConfigError, ValueError, TypeError) as error:
            return False, str(error)
        master = self.master
        torque_model, trajectory_model = master.torque_model, master.trajectory_torque_model
        if config.feedforward != master.config.feedforward:
            motors, _ = factory.motor_models(params.get("sim", {}), params)
            torque_model = factory.feedforward_model(config, motors)
            trajectory_model = None
            if config.feedforward == "full":
                try:
                    trajectory_model = factory.DynamicsTorqueModel(model, params, torque_model)
                except Exception as error:  # the dynamics core missing or misconfigured
                    return False, f"feedforward full unavailable: {error}"
        with master.lock:
            master.torque_model, master.trajectory_torque_model = torque_model, trajectory_model
            master.config = config
            master.limits = model.limits
        return True, ""

    # -- the node's silence -------------------------------------------------------------------
    def _watch_node(self) -> None:
        """Quick stop once the node has been silent for node_timeout with no trajectory left to play."""
        while not self._closed.wait(WATCHDOG_PERIOD):
            self._collect_without_sync()
            if self.node_timeout <= 0:
                continue
            if self.connection.poll(0):
                # A request waiting to be read: the node has spoken, this process did not get to it yet
                # (silence is the node's, never this process's own delay).
                self._last_heard = time.monotonic()
            silent = time.monotonic() - self._last_heard
            if silent <= self.node_timeout:
                self._silence_latched = False
                continue
            master = self.master
            now = master.clock()
            with master.lock:
                last_sync = master._sync_stamps[-1][0] if master._sync_stamps else now
            if now - last_sync > 2 * master.config.sync_period:
                # This process itself was stalled: the SYNC loop has not yet shifted the stream by the
                # periods it missed, so "has the trajectory ended" cannot be told yet.
                continue
            if self._silence_latched or master.player.continuing(now):
                continue  # the trajectory it sent ahead plays to its end first
            from .status import Mode
            if master.mode == Mode.ENABLED:
                self._silence_latched = True
                master.fault(f"ROS node silent for {silent:.1f} s (node_timeout {self.node_timeout} s): "
                             f"quick stop")

    def _collect_without_sync(self) -> None:
        """The young generation's collection when the SYNC thread has not collected for a while: before
        open, while drives reboot, after a stop, while a kernel SYNC is lost (no automatic collection in
        this process, young_collections; reference cycles would otherwise pile up as long as that lasts)."""
        master = self.master
        if master.young_collection_every > 0 and time.monotonic() - master.young_collected_at > IDLE_COLLECTION:
            master.collect_young()

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        self._submissions.put(None)
        try:
            self.master.close()
        finally:
            if self.sims is not None:
                self.sims.stop()


def _portable(error: BaseException) -> BaseException:
    """The exception itself if it survives pickling, else a RuntimeError with its text."""
    import pickle

    try:
        pickle.loads(pickle.dumps(error))
        return error
    except Exception:  # noqa: BLE001
        return RuntimeError(f"{type(error).__name__}: {error}")


INTAKE_PRIORITY = 1  # SCHED_FIFO of the node's joint_trajectory thread beside a real-time bus process


def other_threads_priority(priority: int) -> int:
    """SCHED_FIFO priority of the bus process's threads other than SYNC's (realtime_setup)."""
    return max(1, priority - 1)


def submission_priority(priority: int) -> int:
    """SCHED_FIFO priority of the thread that checks the node's trajectories: one below the bus's other
    threads (the master's receive thread, the simulated drives'), never down to the node's intake thread's.
    A trajectory's checks (1.5-2 ms a piece, measured) must not hold off the simulated drives' thread:
    at the same priority SCHED_FIFO does not share a CPU by time, and each time the drives' thread
    wakes for a frame it waited for the interpreter lock behind them (up to 7-11 ms behind in a 30 s
    stream at 1 kHz). Only this thread: the loop that reads requests (and answers the node's state
    requests, joint_states among them) stays at the bus's priority; below it, two stacks on one loaded
    CPU served joint_states late."""
    other = other_threads_priority(priority)
    return min(other, max(INTAKE_PRIORITY + 1, other - 1))


def trajectory_intake_priority(realtime_priority: int, bus_fifo: bool) -> tuple[int, str]:
    """(SCHED_FIFO priority of the node's joint_trajectory thread or 0, why 0 where real time was asked for).

    Real time only below every thread of the bus process: realtime_priority must put its other threads
    above INTAKE_PRIORITY (from 3 up), and the bus process must say it got SCHED_FIFO (`bus_fifo`, from
    realtime_setup): refused, it runs at normal priority, and a real-time intake would run above it."""
    if realtime_priority <= 0:
        return 0, ""
    if not bus_fifo:
        return 0, "the bus process runs without SCHED_FIFO, and the intake must not run above it"
    if other_threads_priority(realtime_priority) <= INTAKE_PRIORITY:
        return 0, (f"realtime_priority {realtime_priority} runs the bus process's other threads at "
                   f"{other_threads_priority(realtime_priority)}, not above SCHED_FIFO {INTAKE_PRIORITY} (from 3 up)")
    return INTAKE_PRIORITY, ""


def realtime_setup(priority: int, cpu: int = -1) -> tuple[list[str], bool]:
    """What this process could get of a real-time set-up (notes, said in one line on stderr), and whether
    it got SCHED_FIFO (what is decided on: the notes are for people).

    With a priority, every thread of this process runs SCHED_FIFO: the threads created from here on
    inherit priority - 1, and the SYNC thread raises itself to `priority` (streaming.py). All of them,
    not the SYNC thread alone: a thread of normal priority holding the GIL would be preempted by any
    other process on the machine while the SYNC thread waits for that very GIL.

    With a cpu (>= 0), every thread of this process runs on that CPU: set here for the threads there are
    (numpy's BLAS pool, started when it was imported) and before the bus's own start (threads inherit
    the affinity of the thread that creates them). Measured on this VM: the host
    stalls each virtual CPU on its own (bursts of about 3 ms on a 100 ms grid); an interpreter whose
    threads are spread over both CPUs waits whenever either one is stalled while it holds the lock, and
    the floor's twin on the other CPU does not see those stalls at all. On one CPU it meets that CPU's."""
    notes = [lock_memory(), no_huge_pages()]
    fifo = False
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(other_threads_priority(priority)))
            fifo = True
            notes.append(f"SCHED_FIFO: SYNC thread {priority}, the other threads {other_threads_priority(priority)}")
        except (AttributeError, OSError) as error:
            notes.append(f"SCHED_FIFO {priority} not permitted ({error}): normal scheduling")
    if cpu >= 0:
        try:
            os.sched_setaffinity(0, {cpu})
            for thread in os.listdir("/proc/self/task"):
                try:
                    os.sched_setaffinity(int(thread), {cpu})
                except ProcessLookupError:
                    pass  # ended meanwhile
            notes.append(f"all threads on CPU {cpu}")
        except (AttributeError, OSError, ValueError) as error:
            notes.append(f"CPU {cpu} not available ({error}): threads on any CPU")
    return notes, fifo


def main(argv: Optional[list[str]] = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the node closes us in order
    die_with_parent()
    connection = Connection(int(argv[0]))
    server: Optional[BusServer] = None

    def terminate(*_):
        if server is not None:
            server.close()
        os._exit(0)

    signal.signal(signal.SIGTERM, terminate)
    try:
        setup = connection.recv()
        from .bridge_config import BridgeConfig
        config = BridgeConfig.from_parameters(setup["params"])
        notes, fifo = realtime_setup(config.realtime_priority, config.realtime_cpu)
        server = BusServer(connection, setup)
    except BaseException as error:  # noqa: BLE001 - said to the node, which reports it (in one line)
        try:
            connection.send((0, False, _portable(error)))
        except OSError:
            pass
        from ..config import ConfigError
        if not isinstance(error, (ConfigError, ValueError)):
            traceback.print_exc()  # unexpected: the whole story
        return 1
    print(f"[can_bridge bus process {os.getpid()}] " + "; ".join(notes), file=sys.stderr, flush=True)
    # Everything built so far lives as long as the process: out of the collector's sight.
    gc.collect()
    gc.freeze()
    gc.callbacks.append(freeze_young_survivors)
    young_collections(server.master)
    connection.send((0, True, {"pid": os.getpid(), "note": server.note, "realtime": notes, "fifo": fifo,
                     "joint_names": tuple(server.master.joint_names)}))
    server.serve()
    return 0


if __name__ == "__main__":
    sys.exit(main())
