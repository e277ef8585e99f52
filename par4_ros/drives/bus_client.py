"""The node's side of the bus process (bus_process.py): a DriveMaster's interface, served elsewhere.

BusClient starts `python -m par4_ros.drives.bus_process` with one end of a socket pair, and offers
what the can_bridge node uses of a DriveMaster: the requests (enable, disable, halt, reset_fault,
home, calibrate, boot, submit_trajectory, snapshot, ...), the state (measurement, mode, faults,
commanded, stats) and the trajectory player's questions (continuing, stream_delay). Each call is
one request and its answer; several threads may call at once (answers are matched by number). The
bus process never waits for this side: while a call is on its way, the bus runs on.

A bus process that ends (killed, crashed) leaves every later call failing with BusProcessGone, which
says how it ended; the drives, which consume the bus process's heartbeat, stop on their own.
"""
from __future__ import annotations

import itertools
import math
import os
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from typing import Any, Mapping, Optional

from .bridge_config import BridgeConfig

START_TIMEOUT = 60.0   # s for the bus process to import, build and report (a loaded CI machine)
CALL_TIMEOUT = 5.0     # s for a quick request; slow ones (enable, homing) get their own bound
PING_FRACTION = 0.2    # of node_timeout between keep-alive requests
# s a request may wait with no answer at all from the bus process before the node reports it stopped or
# starved (silent_for): a live one answers within milliseconds, its own heartbeat goes out every 20 ms
SILENCE_REPORTED = 1.0


class BusProcessGone(RuntimeError):
    """The bus process ended or stopped answering."""


class _Future:
    __slots__ = ("event", "ok", "value")

    def __init__(self):
        self.event = threading.Event()
        self.ok, self.value = False, None


class _Player:
    """The trajectory player's questions the node asks (playback.TrajectoryPlayer)."""

    def __init__(self, client: "BusClient"):
        self._client = client

    def continuing(self, now: float) -> bool:
        return self._client.request("player", "continuing", now)

    def expected_at(self, when: float):
        return self._client.request("player", "expected_at", when)

    def shift(self, delay: float) -> None:
        return self._client.request("player", "shift", delay)

    @property
    def stream_delay(self) -> float:
        return self._client.request("player", "stream_delay")


class _Sims:
    """Fault injection and arm traces of the simulated drives in the bus process."""

    def __init__(self, client: "BusClient"):
        self._client = client

    def __getattr__(self, name):
        def call(*args, **kwargs):
            return self._client.request("sims", name, *args, **kwargs)
        return call


class BusClient:
    """A DriveMaster in a process of its own; see the module docstring."""

    def __init__(self, params: Mapping[str, Any], par4_params: Optional[Mapping[str, Any]] = None,
                 simulate: Optional[bool] = None, sim_node_ids=None, node_timeout: float = 0.0):
        self.config = BridgeConfig.from_parameters(params)
        self.clock = time.monotonic  # CLOCK_MONOTONIC: the same clock in both processes
        self.node_timeout = float(node_timeout)
        self._futures: dict[int, _Future] = {}
        self._futures_lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._numbers = itertools.count(1)
        self._gone: Optional[str] = None
        self._closing = False
        self._answered_at = time.monotonic()  # when the bus process last answered anything
        self._unanswered_since: Optional[float] = None  # the first request sent since that answer
        ours, theirs = socket.socketpair()
        self.process = subprocess.Popen([sys.executable, "-m", "par4_ros.drives.bus_process", str(theirs.fileno())],
                                        pass_fds=[theirs.fileno()], close_fds=True)
        theirs.close()
        self._socket = ours
        self.connection = Connection(os.dup(ours.fileno()))
        self.connection.send({"params": dict(params), "par4_params": dict(par4_params) if par4_params else None,
                              "simulate": simulate, "sim_node_ids": sim_node_ids, "node_timeout": self.node_timeout})
        self._reader = threading.Thread(target=self._read, name="bus-client-rx", daemon=True)
        self._started = _Future()
        self._futures[0] = self._started
        self._reader.start()
        self.pid = self.process.pid
        self.note = ""
        self.realtime: list[str] = []  # what the bus process got of its real-time set-up, for people
        self.realtime_fifo = False     # whether its threads run SCHED_FIFO (realtime_setup)
        self.joint_names: tuple[str, ...] = ()
        self.sims = _Sims(self) if (self.config.simulate if simulate is None else simulate) else None
        self.player = _Player(self)
        self._pinger: Optional[threading.Thread] = None

    def wait_started(self, timeout: float = START_TIMEOUT) -> None:
        """Until the bus process has built the master (and drives); raises what it raised."""
        if not self._started.event.wait(timeout):
            raise BusProcessGone(f"bus process {self.pid} did not start within {timeout} s")
        if not self._started.ok:
            error = self._started.value
            raise error if isinstance(error, BaseException) else BusProcessGone(str(error))
        info = self._started.value
        self.note, self.realtime, self.joint_names = info["note"], info["realtime"], info["joint_names"]
        self.realtime_fifo = info["fifo"]
        if self.node_timeout > 0:
            self._pinger = threading.Thread(target=self._ping, name="bus-client-ping", daemon=True)
            self._pinger.start()

    # -- requests ---------------------------------------------------------------------------------
    def request(self, kind: str, name: str, *args, timeout: Optional[float] = CALL_TIMEOUT, **kwargs):
        if self._gone is not None:
            raise BusProcessGone(self._gone)
        number = next(self._numbers)
        future = _Future()
        with self._futures_lock:
            self._futures[number] = future
            if self._unanswered_since is None:
                # read here, under the lock the reader clears it under: an answer the reader takes in from now
                # on is newer than this (silent_for), and one taken in before has cleared it already
                self._unanswered_since = time.monotonic()
        try:
            with self._send_lock:
                self.connection.send((number, kind, name, args, kwargs))
        except (OSError, ValueError) as error:
            with self._futures_lock:
                self._futures.pop(number, None)
            raise BusProcessGone(self._gone or f"bus process {self.pid}: {error}") from None
        if not future.event.wait(timeout) and not self._answered_meanwhile(future):
            with self._futures_lock:
                self._futures.pop(number, None)
            raise BusProcessGone(self._gone or f"bus process {self.pid} did not answer {name} within {timeout} s")
        if not future.ok:
            raise future.value
        return future.value

    def _read(self) -> None:
        while True:
            try:
                number, ok, value = self.connection.recv()
            except (EOFError, OSError):
                break
            self._answered_at = time.monotonic()
            with self._futures_lock:
                self._unanswered_since = None
                future = self._futures.pop(number, None)
            if future is not None:
                future.ok, future.value = ok, value
                future.event.set()
        code = self.process.wait()
        self._gone = (f"bus process {self.pid} ended (exit code {code})" if not self._closing
                      else f"bus process {self.pid} closed")
        with self._futures_lock:
            pending, self._futures = list(self._futures.values()), {}
        for future in pending:
            future.ok, future.value = False, BusProcessGone(self._gone)
            future.event.set()

    def _answered_meanwhile(self, future: _Future) -> bool:
        """A request's time is up: is its answer here already? When this (node) process was itself stopped,
        the answer waits in the socket, or the reader, stopped too, has just taken it in and not yet handed
        it over: the bus process did answer, so no "did not answer" (a false alarm seen after a 6 s
        SIGSTOP of the node). Then it is given SILENCE_REPORTED more."""
        if not self._answer_waiting() and time.monotonic() - self._answered_at > SILENCE_REPORTED:
            return False  # nothing here, nothing taken in of late: the bus process is silent
        return future.event.wait(SILENCE_REPORTED)

    def silent_for(self) -> float:
        """s since the first request the bus process has not answered, nor anything after it (0 once it
        answers): how long it has been stopped or starved, known without asking it."""
        since = self._unanswered_since
        if since is None or self._gone is not None:
            return 0.0
        # Answered, not yet handed over: after a stop of this process (SIGSTOP) its threads go on in any
        # order, and the diagnostics can ask before the reader has taken in the answers waiting in the
        # socket (Connection keeps no buffer of its own: what the reader has not read is in the socket,
        # and poll() only looks), or has read one and not yet taken the lock to clear this.
        if self._answered_at >= since or self._answer_waiting():
            return 0.0
        return max(0.0, time.monotonic() - since)

    def _answer_waiting(self) -> bool:
        try:
            return self.connection.poll(0)
        except (OSError, ValueError):  # closed
            return False

    def _ping(self) -> None:
        """Keep-alive: the bus process's watchdog hears from this process while it runs."""
        interval = max(0.01, PING_FRACTION * self.node_timeout)
        while self._gone is None and not self._closing:
            try:  # (a frozen node process: this thread is frozen with it, and the bus process notices)
                self.request("server", "ping", timeout=max(1.0, self.node_timeout))
            except BusProcessGone:
                pass
            time.sleep(interval)

    @property
    def alive(self) -> bool:
        return self._gone is None

    @property
    def gone(self) -> Optional[str]:
        return self._gone

    @property
    def closing(self) -> bool:
        """close() was called: calls failing from now on are expected."""
        return self._closing

    # -- the DriveMaster interface the node uses --------------------------------------------------
    def open(self) -> None:
        return self.request("master", "open", timeout=START_TIMEOUT)

    def boot(self) -> None:
        return self.request("master", "boot", timeout=self._long())

    def enable(self, timeout: Optional[float] = None) -> tuple[bool, str]:
        wait = self.config.enable_timeout if timeout is None else timeout
        return self.request("master", "enable", timeout, timeout=wait + CALL_TIMEOUT)

    def disable(self) -> tuple[bool, str]:
        return self.request("master", "disable")

    def halt(self) -> tuple[bool, str]:
        return self.request("master", "halt")

    def reset_fault(self) -> tuple[bool, str]:
        return self.request("master", "reset_fault", timeout=self._long())

    def home(self) -> tuple[bool, str]:
        return self.request("master", "home", timeout=self._long() + 4 * self.config.homing_timeout)

    def calibrate(self) -> tuple[bool, str]:
        return self.request("master", "calibrate", timeout=self._long())

    def fault(self, cause: str) -> None:
        return self.request("master", "fault", cause)

    def snapshot(self, timeout: float = CALL_TIMEOUT) -> dict[str, Any]:
        return self.request("master", "snapshot", timeout=timeout)

    def measurements_since(self, tick: int, due: float = -math.inf, spacing: float = 0.0):
        return self.request("master", "measurements_since", tick, due, spacing)

    def submit_trajectory(self, times, positions, velocities=None, accelerations=None, start_time=None,
                          received_time=None, source=""):
        return self.request("master", "submit_trajectory", times, positions, velocities, accelerations,
                            start_time=start_time, received_time=received_time, source=source)

    def submit_in_stream(self, times, positions, velocities=None, accelerations=None, start_time=None,
                         received_time=None, source="") -> tuple:
        """submit_trajectory, and whether a stream was playing at received_time: (code, text, streaming)."""
        return self.request("server", "submit", times, positions, velocities, accelerations,
                            start_time=start_time, received_time=received_time, source=source)

    def submit_gripper_switch(self, due, grip, part_id="", source="") -> tuple[bool, str]:
        return self.request("master", "submit_gripper_switch", due, grip, part_id, source)

    def sync_plan_time(self, when=None, tick=None) -> tuple[int, float, float]:
        return self.request("master", "sync_plan_time", when, tick)

    def lateness_percentile(self, percentile: float, last=None) -> float:
        return self.request("master", "lateness_percentile", percentile, last=last)

    def reconfigure(self, params: Mapping[str, Any]) -> tuple[bool, str]:
        ok, reason = self.request("server", "reconfigure", dict(params))
        if ok:
            self.config = BridgeConfig.from_parameters(params)
        return ok, reason

    @property
    def stats(self):
        return self.request("server", "stats")

    def threads(self) -> dict[str, int]:
        """The bus process's threads: name -> native id (for chrt, taskset, perf record --tid ...)."""
        return self.request("server", "threads")

    def stall_spans(self) -> list[tuple[float, float]]:
        """The SYNC loop's last stalls (up to 256) as (deadline missed, when it woke), monotonic clock: to
        line them up with a scheduler trace or a log of your own."""
        return self.request("server", "stall_spans")

    def __getattr__(self, name):
        # measurement, mode, faults, commanded, fault_log, ...: read in the bus process
        if name.startswith("_"):
            raise AttributeError(name)
        from .bus_process import MASTER_ATTRIBUTES
        if name in MASTER_ATTRIBUTES:
            return self.request("get", name)
        raise AttributeError(name)

    def _long(self) -> float:
        c = self.config
        return CALL_TIMEOUT + 10 * c.boot_timeout + 60 * c.sdo_timeout + 2 * c.enable_timeout

    def close(self, timeout: float = 5.0) -> None:
        """Quick stop and disable the drives, NMT stop, end the bus process."""
        self._closing = True
        if self._gone is None and self.process.poll() is None:
            try:
                self.request("server", "close", timeout=timeout)
            except BusProcessGone:
                pass
        try:
            self.process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(timeout=timeout)
        for each in (self.connection, self._socket):
            try:
                each.close()
            except OSError:
                pass
