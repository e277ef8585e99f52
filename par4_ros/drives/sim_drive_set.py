"""The simulated drives of one bus: a SimulatedDrive (sim_drive.py) per node id on python-can's virtual
interface, the frames sent to them handled inline (as hardware answers) or by a receive thread, one
heartbeat thread for all; and send_garbage, malformed frames for the tests' robustness checks."""
from __future__ import annotations

import queue
import threading
import time
from typing import Iterable, Sequence

import can
import canopen

from .sim_drive import HEARTBEAT_WAKE, NMT_BOOTUP, SYNC_COB_ID, MotorModel, SimulatedDrive
from .sim_drive_loop import INTERNAL_RATE_HZ
from .units import JointScaling
from .virtual_bus import FastVirtualBus, _InlineReceiver

__all__ = ["ANSWER_DELAY", "SimulatedDriveSet", "send_garbage"]

# s after a SYNC went on the bus that the drives' answers to it do (TPDOs, heartbeats due), when a thread
# of their own handles the SYNC later: a drive answers within tens of microseconds; on the bus its
# frames then wait their turn (about 0.13 ms a frame at 1 Mbit/s), which this simulation leaves out
ANSWER_DELAY = 20e-6


class _StampedAnswers:
    """What canopen's Network sends the SDO server's answers through: the drive set's send, stamped
    ANSWER_DELAY after the request went on the bus (never in the future) where the drives' thread
    handled it late, as _sender stamps the other answers; None: now."""

    def __init__(self, drive_set: "SimulatedDriveSet"):
        self._drive_set = drive_set
        self.stamp: float | None = None  # set by the drives' thread around each request it hands canopen

    def send(self, msg: can.Message, timeout=None) -> None:
        stamp = self.stamp
        self._drive_set.send(msg.arbitration_id, bytes(msg.data), None if stamp is None else min(stamp, time.time()))


class SimulatedDriveSet:
    """All simulated drives of one bus, with one heartbeat thread.

    inline (default): frames sent to the drives are handled in the sender's thread, at once, so the
    sender's thread also pays for the drives' work (a SYNC tick with four drives: about half its CPU
    time). The drives' answers go on the bus as usual. The lock-step drives (sim.lockstep) are inline:
    their physics advances one period per SYNC, in step with the master.

    Otherwise (off lock-step: drives on the wall clock, standing in for hardware) a thread of their
    own, sim-drives-rx, handles the frames in the order sent, as a drive's own processor would: the
    master's SYNC thread no longer waits for the simulated hardware, which then runs when the master
    leaves the CPU (in the bus process one real-time priority below SYNC, bus_process.realtime_setup).
    What a drive's hardware stamps, the thread takes from the frame, not from when it got to it: a
    SYNC's instant (the loop locks to it and samples the arm there) and a heartbeat's (the consumer
    of 0x1016); the answers to a SYNC (TPDOs, heartbeats due), and to an SDO request, carry the instant
    the drive would have put them on the bus, ANSWER_DELAY after the SYNC (the request), so the master pairs them with that SYNC however
    late the thread ran (DriveMaster._answered_sync)."""

    def __init__(self, drives: Sequence[SimulatedDrive], channel: str, interface: str = "virtual",
                 inline: bool = True):
        if interface != "virtual":
            raise ValueError("simulated drives run on python-can's 'virtual' interface only")
        self.drives = {drive.node_id: drive for drive in drives}
        if len(self.drives) != len(drives):
            raise ValueError("duplicate node ids among the simulated drives")
        self.bus = FastVirtualBus(channel=channel)
        self.inline = inline
        # off inline: (id, bytes, wall stamp, monotonic send time) or (can.Message, monotonic send time)
        self._deferred: queue.SimpleQueue = queue.SimpleQueue()
        self.lag = 0.0  # see backlog()
        from can.interfaces.virtual import channels_lock
        receiver = _InlineReceiver(self._handle, self._handle_frame) if inline else \
            _InlineReceiver(self._defer_message, self._defer_frame)  # enqueued in the sender's thread
        with channels_lock:
            self.bus.channel[self.bus.channel.index(self.bus.queue)] = receiver
            self.bus.queue = receiver
        # The SDO server's answers (canopen sends them through its Network's bus) are stamped as the other
        # answers of the drives' thread are (see _sender).
        self._sdo_answers = _StampedAnswers(self)
        self.network = canopen.Network(self._sdo_answers)
        for drive in drives:
            self.network.add_node(drive.local)
            # NMT and heartbeat are ours (for fault injection); canopen keeps only the SDO server.
            self.network.unsubscribe(0, drive.local.nmt.on_command)
            drive.local._write_callbacks.remove(drive.local.nmt.on_write)
        self.rpdo_owner: dict[int, SimulatedDrive] = {}
        # record_arms(): at each SYNC, (monotonic time, the position counts each drive answers with, its
        # arm angle q in rad): what the arms did, for tests and benchmarks in another process.
        self._arm_trace: list[tuple[float, tuple[int, ...], tuple[float, ...]]] | None = None
        self.send_lock = threading.Lock()
        self.ignored_frames = 0
        self.bad_frames = 0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._heartbeat_loop, name="sim-drives-hb", daemon=True)]
        self._receiver = None if inline else threading.Thread(target=self._receive_loop, name="sim-drives-rx",
                                                              daemon=True)
        if self._receiver is not None:
            self._threads.append(self._receiver)

    @classmethod
    def from_parameters(cls, params: dict, scaling: JointScaling, motors: Sequence[MotorModel],
                        node_ids: Sequence[int] | None = None, initial_positions: Sequence[float] | None = None,
                        channel: str | None = None, inline: bool = True) -> "SimulatedDriveSet":
        ids = list(node_ids if node_ids is not None else params["node_ids"])
        initial = list(initial_positions if initial_positions is not None else [0.0] * len(ids))
        drives = [SimulatedDrive(node_id, scaling.joint(k), motors[k], initial[k]) for k, node_id in enumerate(ids)]
        return cls(drives, channel or params["channel"], inline=inline)

    def send(self, cob_id: int, data: bytes, stamp: float | None = None) -> None:
        with self.send_lock:
            try:
                self.bus.send_frame(cob_id, data, stamp)  # (no can.Message of our own: virtual_bus.py)
            except can.CanError:
                pass  # a drive cannot do anything about its bus; the master sees the silence

    def _sender(self, wall_stamp: float, sent: float | None):
        """send() for the answers to a frame: inline (sent None) send itself; handled late by the drives'
        thread, stamped ANSWER_DELAY after the frame went on the bus (never in the future)."""
        if sent is None:
            return self.send
        answer_stamp = wall_stamp + ANSWER_DELAY

        def send(cob_id: int, data: bytes) -> None:
            self.send(cob_id, data, min(answer_stamp, time.time()))
        return send

    def start(self) -> "SimulatedDriveSet":
        """Power on: every drive boots (boot-up message) and the threads start."""
        for thread in self._threads:
            thread.start()
        for drive in self.drives.values():
            with drive.lock:
                drive.boot(self.send)
        return self

    def stop(self) -> None:
        self._stop.set()
        for thread in self._threads:
            if thread.is_alive():
                thread.join(timeout=1.0)
        self.bus.shutdown()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # -- fault injection ------------------------------------------------------------------------
    def inject_fault(self, node_id: int, code: int = 0x2310) -> None:
        drive = self.drives[node_id]
        with drive.lock:
            drive.inject_fault(code, self.send)

    def set_heartbeat(self, node_id: int, enabled: bool) -> None:
        self.drives[node_id].heartbeat_enabled = enabled

    def freeze_tpdos(self, node_id: int, frozen: bool = True) -> None:
        self.drives[node_id].tpdos_frozen = frozen

    def output_log(self, node_id: int) -> list[tuple[float, int]]:
        """(monotonic time, physical outputs) at each change of that drive's digital outputs (0x60FE)."""
        drive = self.drives[node_id]
        with drive.lock:
            return list(drive.output_log)

    def record_arms(self, on: bool = True, every: int = 1, sync_trace: bool = True, capacity: int = 0) -> None:
        """Start (afresh) or stop recording the arms at each SYNC (arm_trace, unless sync_trace is False)
        and, off lock-step, at every `every`-th step of each drive's own loop clock (arm_samples).
        A trace not needed is better not kept: its tuples grow the interpreter's arenas in the SYNC
        thread, and with memory locked each new 1 MiB arena costs 256 page faults (1-1.5 ms) in a tick.
        capacity: the samples per drive expected, their memory taken now (not grown during the stream)."""
        self._arm_trace = [] if on and sync_trace else None
        for drive in self.drives.values():
            series = (_series(capacity), _series(capacity)) if on else None
            with drive.lock:
                drive.samples = series
                drive.sample_every, drive.sample_count = max(1, int(every)), 0

    def arm_samples(self) -> list[tuple[Sequence[float], Sequence[float]]]:
        """Per drive (node id order): (times, arm angles rad) at every step of its loop since record_arms,
        on its own clock (monotonic; steps of 1 / INTERNAL_RATE_HZ, off lock-step only): the arm as it
        moved, not as the SYNCs happened to sample it. Copies of arrays (a memory copy: no list of a
        minute of floats built while the SYNC thread waits for the interpreter)."""
        from array import array

        out = []
        for node_id in sorted(self.drives):
            drive = self.drives[node_id]
            with drive.lock:
                times, q = drive.samples if drive.samples is not None else ((), ())
                out.append((array("d", times), array("d", q)))
        return out

    def extrapolated_periods(self) -> dict[int, int]:
        """Per node id: SYNC periods the drive bridged by extrapolation so far."""
        return {node_id: drive.extrapolated_periods for node_id, drive in self.drives.items()}

    def arm_trace(self) -> tuple[list[float], list[tuple[int, ...]], list[tuple[float, ...]]]:
        """(SYNC times (monotonic), position counts answered per drive, arm angles rad) since record_arms."""
        trace = list(self._arm_trace or ())
        return [t for t, _, _ in trace], [c for _, c, _ in trace], [q for _, _, q in trace]

    # -- threads --------------------------------------------------------------------------------
    def _defer_message(self, message: can.Message) -> None:
        self._deferred.put((message, time.monotonic()))

    def _defer_frame(self, cob_id: int, data: bytes, timestamp: float) -> None:
        self._deferred.put((cob_id, data, timestamp, time.monotonic()))

    def _receive_loop(self) -> None:
        """The drives' own thread (off inline): the frames in the order sent, and the heartbeat
        consumer's timer whenever it has caught up with them. Only then: a heartbeat still queued here
        was received in time, however late this thread gets to it."""
        get, pending = self._deferred.get, self._deferred.qsize
        next_check = 0.0
        while not self._stop.is_set():
            try:
                item = get(timeout=HEARTBEAT_WAKE)
            except queue.Empty:
                item = None
            if item is None:
                pass
            elif len(item) == 4:
                self.lag = max(self.lag, time.monotonic() - item[3])
                self._handle_frame(*item)
            elif len(item) == 2:
                self._handle(*item)
            else:
                item[0].set()  # drain()
            now = time.monotonic()
            if now >= next_check and not pending():
                next_check = now + HEARTBEAT_WAKE
                for drive in self.drives.values():
                    with drive.lock:
                        try:
                            drive.supervise(now, self.send)
                        except Exception:  # the drives' thread must not die: count it as handling does
                            self.bad_frames += 1

    def backlog(self) -> tuple[float, int]:
        """(the longest s a frame waited for the drives' thread since the last call, frames waiting now);
        (0, 0) inline. A wait longer than the master's tpdo_stale_periods is a quick stop, as a late
        drive's would be."""
        lag, self.lag = self.lag, 0.0
        return lag, self._deferred.qsize()

    def drain(self, timeout: float = 2.0) -> bool:
        """Wait until the drives have handled every frame sent to them so far (at once when inline);
        False if that took longer than `timeout` s. For tests that look at a drive after sending."""
        if self.inline:
            return True
        if not self._receiver.is_alive():
            return False
        done = threading.Event()
        self._deferred.put((done,))
        return done.wait(timeout)

    def _handle(self, message: can.Message, sent: float | None = None) -> None:
        if self._stop.is_set():
            return
        try:
            self._dispatch(message, sent)
        except Exception:  # a malformed frame must never stop the drives
            self.bad_frames += 1

    def _handle_frame(self, cob_id: int, data: bytes, timestamp: float, sent: float | None = None) -> None:
        """A standard data frame sent inline without a can.Message (FastVirtualBus.send_frame)."""
        if self._stop.is_set():
            return
        try:
            self._dispatch_frame(cob_id, data, timestamp, sent)
        except Exception:  # a malformed frame must never stop the drives
            self.bad_frames += 1

    def _dispatch(self, message: can.Message, sent: float | None = None) -> None:
        if message.is_extended_id or message.is_remote_frame or message.is_error_frame:
            self.ignored_frames += 1
            return
        self._dispatch_frame(message.arbitration_id, bytes(message.data), message.timestamp, sent)

    def _dispatch_frame(self, cob_id: int, data: bytes, timestamp: float, sent: float | None = None) -> None:
        """One frame for the drives; sent: when it went on the bus (monotonic) if handled later than
        that (the drives' own thread), None if now (inline)."""
        # Off inline, what the drives send in answer carries the instant they would have sent it (not
        # later than frames answering what came after it: the master's receive horizon is in order).
        # Built for the frames that are answered only (not for each RPDO).
        if cob_id == SYNC_COB_ID:
            send = self._sender(timestamp, sent)
            now = time.monotonic() if sent is None else sent
            for drive in self.drives.values():
                with drive.lock:
                    drive.on_sync(now, send)
                    # Heartbeats due go out with the SYNC answers too: a drive's heartbeat is its own
                    # hardware timer, never late behind the Python threads of a loaded machine (the
                    # heartbeat thread serves the times without SYNC).
                    self._heartbeat(drive, now, send)
            trace = self._arm_trace
            if trace is not None:
                drives = self.drives.values()
                trace.append((now, tuple(d._counts(d.q) for d in drives), tuple(d.q for d in drives)))
            return
        if cob_id == 0x000:
            if len(data) != 2:
                self.bad_frames += 1
                return
            command, target = data[0], data[1]
            for drive in self.drives.values():
                if target in (0, drive.node_id):
                    with drive.lock:
                        drive.on_nmt(command, self._sender(timestamp, sent))
            return
        node_id = cob_id & 0x7F
        if cob_id - node_id == 0x600 and node_id in self.drives:
            if not data:
                self.bad_frames += 1
                return
            with self.drives[node_id].lock:
                self._sdo_answers.stamp = None if sent is None else timestamp + ANSWER_DELAY
                try:
                    self.network.notify(cob_id, bytearray(data), timestamp)
                finally:
                    self._sdo_answers.stamp = None
            return
        for drive in self.drives.values():
            if cob_id in drive.rpdo_layouts:
                with drive.lock:
                    now, send = time.monotonic() if sent is None else sent, self._sender(timestamp, sent)
                    drive.rpdo_arriving(cob_id, now, send)
                    if not drive.on_rpdo(cob_id, data, sent):
                        self.bad_frames += 1
                    else:
                        drive.rpdo_received(cob_id, now, send)
                return
        if cob_id - node_id == 0x700 and node_id not in self.drives and len(data) == 1:
            # another node's heartbeat (the master's): the drives consume it (0x1016), as received
            now = time.monotonic() if sent is None else sent
            for drive in self.drives.values():
                with drive.lock:
                    drive.on_heartbeat(node_id, now, self._sender(timestamp, sent))
            return
        self.ignored_frames += 1

    def _heartbeat_loop(self) -> None:
        # Wakes when the next heartbeat is due (at most HEARTBEAT_WAKE apart, for drives that start
        # producing or change their period), not at a fixed fast rate: while SYNC runs, the heartbeats go
        # out with the SYNC answers, and each wake-up here takes the interpreter from the SYNC thread.
        wait = HEARTBEAT_WAKE
        while not self._stop.wait(wait):
            now = time.monotonic()
            due = now + HEARTBEAT_WAKE
            for drive in self.drives.values():
                with drive.lock:
                    if self.inline:
                        # the heartbeat consumer's timer without SYNC (off inline: the drives' thread, _receive_loop)
                        drive.supervise(now, self.send)
                    if self.inline or self._deferred.empty():
                        # (while frames wait for the drives' thread, its SYNC answers carry the heartbeats
                        # due: one sent now would overtake them, and the master reads the bus in order)
                        self._heartbeat(drive, now)
                    if drive.heartbeat_time > 0 and drive.heartbeat_enabled:
                        due = min(due, drive.next_heartbeat)
            wait = min(max(due - time.monotonic(), 0.0005), HEARTBEAT_WAKE)

    def _heartbeat(self, drive: SimulatedDrive, now: float, send=None) -> None:
        """The drive's heartbeat if one is due (caller holds drive.lock); send: self.send unless given."""
        period = drive.heartbeat_time
        if period <= 0 or not drive.heartbeat_enabled or drive.nmt_state == NMT_BOOTUP:
            return
        if now >= drive.next_heartbeat:
            drive.next_heartbeat = max(drive.next_heartbeat + period, now)
            (send or self.send)(0x700 + drive.node_id, bytes([drive.nmt_state]))


def _series(capacity: int):
    """An empty array of doubles with room for `capacity` appends: no reallocation while it fills, so
    a stream's samples cost the SYNC thread no page faults (with memory locked, each page of a growing
    buffer is faulted in by the append that grows it: measured, up to 74 in one 1 kHz tick, more as the
    arrays grow). CPython's array keeps its buffer when it shrinks by fewer than 16 items at a time,
    down to empty; were that to change, the array only grows as before."""
    from array import array

    series = array("d", bytes(8 * max(0, int(capacity))))
    while len(series) > 15:
        del series[-15:]
    del series[:]
    return series


def send_garbage(bus: can.BusABC, count: int, rng, avoid: Iterable[int] = (), interval: float = 0.0) -> int:
    """Send `count` random standard frames (random id outside `avoid`, random length and data)."""
    avoid = set(avoid)
    sent = 0
    while sent < count:
        cob_id = int(rng.integers(0, 0x800))
        if cob_id in avoid:
            continue
        length = int(rng.integers(0, 9))
        data = bytes(rng.integers(0, 256, size=length, dtype=int).tolist())
        bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
        sent += 1
        if interval:
            time.sleep(interval)
    return sent
