"""The CANopen master of the Par4's four CiA 402 drives: boot, configuration, SYNC/PDO loop, safety.

Threads: one receive thread (every frame is validated, routed or counted) and one SYNC thread. The SYNC
thread runs on absolute deadlines of a monotonic clock (sleep for the bulk, spin for the last
`busy_wait` seconds). Each tick: SYNC, safety checks, then one RPDO per drive with the controlword,
the target position and the torque feed-forward.

Timing semantics (what the drives see):
- Targets are evaluated on the bridge's clock for the instant the drive's interpolated reference
  reaches them (two periods after the tick: latched at the next SYNC, reached one interpolation
  period later), so the arm follows the trajectory on time.
- A tick later than a whole period counts the skipped periods as missed and does not catch up with a
  burst of frames. During the gap the drives hold the last target. The trajectory clock pauses for the
  missed periods (every queued trajectory is shifted by them), so the next RPDO carries the next
  planned setpoint: the drives see the planned sequence, late, never a jump. Tick-to-tick steps stay
  within max_step_per_period in any case (the last line of defence below).
- Every setpoint is clipped to the joint limits and step-limited before it is sent; clipping counts.
- A TPDO is paired with the SYNC it answers (by its receive timestamp), not with the tick current when
  the receive thread gets to it, so its following error compares the position with the right target.
  Its measurement time (DriveStatus.sample_time) is that SYNC's send time.
- Silence (stale TPDOs, heartbeat loss) is judged on bus time the receive thread has processed (the
  receive horizon: the receive time of the newest frame handled, or the end of a wait that brought
  nothing), never on the time the thread happens to get to the frames: a starved receive thread does
  not fake a loss; once it catches up, a drive that really went silent is found. Stale TPDOs count
  SYNCs sent, heartbeat silence only time this process ran (its stalls silence simulated drives).
  A receive thread that has not caught up for RECEIVE_BLIND_LIMIT (or two heartbeat timeouts) is a
  fault of its own.
- joint states: `measurement`, the newest complete set of the drives' answers to one SYNC.
Safety: stale TPDOs for tpdo_stale_periods, heartbeat loss, EMCY, a drive in FAULT, following error
above the limit, a failed send -> quick stop of all drives in the same tick (or the next, if the send
failed), latched causes, recovery with reset_fault() and enable(). Drives are only enabled by enable().
"""
from __future__ import annotations

import bisect
import collections
import itertools
import math
import struct
import threading
import time
from typing import Any, Callable, Optional

import can
import numpy as np

from ..model import Par4Model
from . import cia402, emcy, ip_buffer, loopback
from .cia402 import State
from .status import BootError, DriveStatus, LoopStats, Measurement, Mode  # noqa: F401
from .boot import NMT_STOP, BootMixin
from .bridge_config import (DRIVE_MODES, FEEDFORWARD_MODES, INTERFACES, OPTIONAL_STRINGS,  # noqa: F401 (public)
                            BridgeConfig, load_can_parameters)
from .buffered_stream import BufferedStreamMixin
from .drive_setup import DriveSetup
from .gripper import GripperOutputConfig, SwitchSchedule
from .homing import HomingMixin
from .kernel_sync import KernelSyncMixin
from .sdo import SdoChannel, SdoError
from .streaming import RPDO_FORMAT, SYNC_COB_ID, StreamingMixin  # noqa: F401 (public names)
from .supervision import SupervisionMixin
from .playback import JointTrajectory, TrajectoryPlayer
from .units import JointScaling

# s: frame timestamps older than this at processing are taken for another time base (hardware clocks)
RECEIVE_AGE_LIMIT = 10.0
# s: two clock reads further apart than this were split by a thread switch: no offset from them
CLOCK_PAIR_LIMIT = 20e-6
MEASUREMENT_HISTORY = 1024  # complete TPDO sets kept (2 s at 500 Hz) for measurements_since
NMT_STATES = {0x00: "BOOTUP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}
TPDO1_FORMAT = struct.Struct("<Hih")  # statusword, position actual, torque actual
TPDO2_FORMAT = struct.Struct("<ib")   # velocity actual, modes of operation display
BUS_STATES = {can.BusState.ACTIVE: "ACTIVE", can.BusState.PASSIVE: "PASSIVE", can.BusState.ERROR: "BUS_OFF"}
BUS_STATE_POLL = 0.05  # s between reads of the interface's bus state
CAN_ERR_CRTL, CAN_ERR_BUSOFF, CAN_ERR_RESTARTED = 0x004, 0x040, 0x100  # SocketCAN error classes
CAN_ERR_CRTL_PASSIVE = 0x30  # data[1]: RX or TX error passive
RECENT_TICKS = 2000  # the lateness percentile in snapshots (diagnostics): of the last this many ticks


def _sent_time(sync_stamp: tuple[float, int]) -> float:
    return sync_stamp[0]


class ActuatorTorqueModel:
    """Feed-forward of the decoupled actuator: tau = I_act qdd + b qd - g_amp cos q (N.m at the arm)."""

    def __init__(self, inertia, gravity_torque=0.0, viscous_friction=0.0):
        self.inertia = np.asarray(inertia, dtype=float)
        self.gravity_torque = float(gravity_torque)
        self.viscous_friction = float(viscous_friction)

    def __call__(self, q, qd, qdd) -> np.ndarray:
        return self.inertia * qdd + self.viscous_friction * qd - self.gravity_torque * np.cos(q)


class DriveMaster(BootMixin, HomingMixin, StreamingMixin, BufferedStreamMixin, KernelSyncMixin, SupervisionMixin):
    """Boot, configure and stream four CiA 402 drives; see the module docstring."""

    def __init__(self, config: BridgeConfig, scaling: JointScaling, model: Par4Model,
                 bus: Optional[can.BusABC] = None, torque_model: Optional[Callable] = None,
                 clock: Callable[[], float] = time.monotonic, setups: Optional[list[DriveSetup]] = None,
                 torque_limits=None, gripper: Optional[GripperOutputConfig] = None):
        self.config = config
        # The tool's gripper on a drive's digital output (0x60FE:01 in RPDO2; gripper.py), if any.
        self.gripper = gripper if gripper is not None else GripperOutputConfig()
        self.scaling = scaling
        self.limits = model.limits
        self.joint_names = tuple(model.joint_names)
        self.torque_model = torque_model if config.feedforward != "none" else None
        self.clock = clock
        self.bus = bus
        self._owns_bus = bus is None
        self.drives = [DriveStatus(node_id, name) for node_id, name in zip(config.node_ids, self.joint_names)]
        self._by_node = {d.node_id: d for d in self.drives}
        self._index = {d.node_id: k for k, d in enumerate(self.drives)}
        # Per joint (direction, zero offset, counts per rad, arm N.m per per-mille) as plain floats: the
        # receive thread converts 8 TPDOs per SYNC period, numpy scalars would cost more than the frame.
        self._rx_scale = [(float(scaling.direction[k]), float(scaling.zero_offset[k]),
                           float(scaling.counts_per_radian[k]),
                           float(scaling.gear_ratio[k] * scaling.rated_torque[k]) / 1000.0)
                          for k in range(len(self.drives))]
        # Per joint (direction, motor N.m per per-mille of the drive x 1000), for the RPDOs' torque offsets.
        self._tx_torque = [(float(scaling.direction[k]), float(scaling.gear_ratio[k] * scaling.rated_torque[k]))
                           for k in range(len(self.drives))]
        self._sdo: dict[int, SdoChannel] = {}
        # Per joint: EDS, identity, extra SDO writes, homing (drive_setup.DriveSetup).
        self.setups = setups if setups is not None else [DriveSetup() for _ in self.drives]
        # N.m at the arm, for the drives' max torque 0x6072 (factory: the dynamics' torque limits).
        self.torque_limits = np.asarray(torque_limits if torque_limits is not None else [70.0] * len(self.drives), float)
        self.homed = [False] * len(self.drives)       # by a homing run (drives with a homing method)
        self.calibrated = False                        # zero offsets from the calibration file (absolute encoders)
        self.bus_state = "ACTIVE"                      # python-can bus state: ACTIVE, PASSIVE, BUS_OFF
        self._trace = None                             # python-can logger of every frame (trace_file)
        self.lock = threading.RLock()
        self.player = TrajectoryPlayer()
        self.outputs = SwitchSchedule()  # the gripper's switches, on the stream's clock (shift, clear)
        if self.gripper.enabled:
            self.player.switches = self.outputs
        self.stats = LoopStats()
        self.mode = Mode.DISABLED
        # Halts, disables and faults so far: a trajectory sent before one of them is never played after it
        # (the bus process checks trajectories in a queue of their own, a halt is served at once)
        self.stop_count = 0
        self.faults: list[str] = []          # latched causes (empty: no fault)
        self.events: collections.deque = collections.deque(maxlen=100)  # (time, text) for diagnostics
        self.fault_log: collections.deque = collections.deque(maxlen=100)  # (tick, monotonic time, cause)
        self.booted = False
        self.boot_error = ""
        self._emcy_pending: list[emcy.Emergency] = []
        self._fault_reset_ticks = 0
        self._tick = 0                         # SYNCs sent
        n = len(self.drives)
        self.commanded = np.full(n, math.nan)  # last target sent, rad
        self.commanded_velocity = np.zeros(n)
        self.commanded_torque = np.zeros(n)
        self._targets = collections.deque(maxlen=8)  # (tick, targets rad or None) for following errors
        # (master-clock time just before the SYNC went out, tick): a TPDO is the answer to the newest SYNC
        # sent before its receive time, however late the receive thread gets to it. About a second of
        # them, so a receive thread that catches up after a long stall still pairs its frames right.
        self._sync_stamps: collections.deque = collections.deque(maxlen=1024)
        self._sync_delays: collections.deque = collections.deque(maxlen=1024)  # (tick, stream delay)
        # The newest complete set of TPDOs (every drive's answers to one SYNC); see _collect.
        self.measurement: Optional[Measurement] = None
        # The complete sets of the last MEASUREMENT_HISTORY SYNCs, for a node that publishes them late
        # (its process stalled): every sample still goes out, with its own stamp (measurements_since).
        self._measurements: collections.deque = collections.deque(maxlen=MEASUREMENT_HISTORY)
        self._set_all = frozenset((k, pdo) for k in range(n) for pdo in (0, 1))
        self._set_tick, self._set_time, self._set_missing, self._set_values = -1, math.nan, set(), None
        self._stall_spans: collections.deque = collections.deque(maxlen=256)  # (start, end) master clock
        # (origin, period) of the SYNC loop's deadlines, origin + k * period (master clock), once it runs
        self.sync_deadlines: Optional[tuple[float, float]] = None
        # Missed periods the drives bridge by extrapolation (streaming._sync_loop); 0: the stream pauses.
        self.extrapolation_periods = int(config.extrapolation_time / config.sync_period + 1e-9)
        self._step_periods = 1  # periods the next setpoint's step limit spans (more after bridged periods)
        # ip_buffered: periods the records go ahead (0 with lock-step drives: factory.build), the newest
        # record's time and the records sent (buffered_stream.py)
        self.buffer_lead_periods = config.ip_buffer_periods if self.buffered else 0
        self._record_time: Optional[float] = None
        self._records: collections.deque = collections.deque(maxlen=ip_buffer.MAX_BUFFER_SIZE + 8)
        self._gap_tick = -1     # the first SYNC after bridged missed periods (streaming._missed)
        self._last_sent_counts: Optional[np.ndarray] = None
        self._playing: Optional[JointTrajectory] = None
        self._enabled_all = False
        self._enable_holds: dict = {}  # joint -> position it holds while the others enable (streaming.py)
        self._stop = threading.Event()
        self._rx_thread: Optional[threading.Thread] = None
        self._sync_thread: Optional[threading.Thread] = None
        self._send_lock = threading.Lock()
        self.rpdo_listeners: list[Callable[[int, np.ndarray, np.ndarray, float], None]] = []
        # feedforward 'full': (times, q, qd, qdd) (N, 4) -> torques (N, 4), e.g. factory.DynamicsTorqueModel.
        self.trajectory_torque_model: Optional[Callable] = None

    # ---------------------------------------------------------------------------------- setup
    def open(self) -> None:
        """Open the bus (unless one was given) and start receiving."""
        if self.bus is None:
            if self.config.interface == "virtual":
                from .sim_drive import FaultableVirtualBus
                self.bus = FaultableVirtualBus(channel=self.config.channel)
            else:
                loopback.register()
                self.bus = can.Bus(interface=self.config.interface, channel=self.config.channel,
                                   bitrate=self.config.bitrate)
        if self.config.trace_file and self._trace is None:
            self._trace = can.Logger(self.config.trace_file)
            self._trace_lock = threading.Lock()
        for drive in self.drives:
            self._sdo[drive.node_id] = SdoChannel(drive.node_id, f"drive {drive.node_id} ({drive.joint_name})",
                                                  self._send, timeout=self.config.sdo_timeout)
        self._rx_thread = threading.Thread(target=self._receive_loop, name="can-master-rx", daemon=True)
        self._rx_thread.start()

    def close(self) -> None:
        """Quick stop anything moving, disable, stop the threads, close the bus (if ours)."""
        if self._sync_thread is not None and self._sync_thread.is_alive():
            with self.lock:
                self.outputs.clear()  # no gripper switch plays during the shutdown (the output stays)
                if self.mode == Mode.ENABLED:
                    self.mode = Mode.QUICK_STOP
                    self._event("shutting down: quick stop")
            deadline = self.clock() + 0.5
            while self.clock() < deadline and any(d.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)
                                                  for d in self.drives):
                time.sleep(0.005)
            # Then the power stages off (disable voltage) for a few periods before SYNC stops.
            with self.lock:
                self.mode = Mode.DISABLED
            deadline = self.clock() + 0.2
            while self.clock() < deadline and any(d.state not in (State.SWITCH_ON_DISABLED, State.FAULT, State.UNKNOWN)
                                                  for d in self.drives):
                time.sleep(0.005)
        self.stop_sync()
        if self.booted and self.bus is not None:
            try:
                self._nmt(NMT_STOP)  # our drives only (unless nmt_broadcast)
            except Exception:  # a bus that is already gone
                pass
            with self.lock:
                self.booted = False
                self._event("shut down: drives disabled and NMT stopped")
        self._stop.set()
        if self._rx_thread is not None:
            self._rx_thread.join(timeout=1.0)
        if self._trace is not None:
            with self._trace_lock:
                self._trace.stop()
                self._trace = None
        if self._owns_bus and self.bus is not None:
            self.bus.shutdown()

    # ---------------------------------------------------------------------------------- requests
    def enable(self, timeout: Optional[float] = None) -> tuple[bool, str]:
        """Bring every drive to OPERATION_ENABLED, holding the current position; wait up to timeout."""
        with self.lock:
            if not self.booted:
                return False, f"drives not booted: {self.boot_error or 'boot pending'}"
            if self.faults:
                return False, "fault latched (" + "; ".join(self.faults) + "): call reset_fault first"
            if self.mode == Mode.HOMING:
                return False, "homing in progress"
            wrong = [f"drive {d.node_id} ({d.joint_name}) shows mode {d.mode_display} in 0x6061"
                     for d in self.drives if d.mode_display != self.operating_mode]
            if wrong:
                return False, ("not enabled: " + "; ".join(wrong) + f"; the bridge needs {self.operating_mode} "
                               f"({cia402.MODE_NAMES[self.operating_mode]})")
            if self.mode != Mode.ENABLED:
                self.player.clear()
                self._enabled_all = False
                self._enable_tick = self._tick
                self.mode = Mode.ENABLED
                self._event("enable requested")
        deadline = self.clock() + (self.config.enable_timeout if timeout is None else timeout)
        while self.clock() < deadline:
            with self.lock:
                if self.faults:
                    return False, "fault during enable: " + "; ".join(self.faults)
                if self.mode != Mode.ENABLED:
                    return False, "enable interrupted (halt or disable)"
                if self._enabled_all:
                    return True, "all drives OPERATION_ENABLED"
            time.sleep(0.002)
        with self.lock:
            states = ", ".join(f"{d.node_id}: {d.state.name}" for d in self.drives)
            self.mode = Mode.DISABLED
            self.stop_count += 1
            self._event(f"enable timed out ({states})")
        return False, f"enable timed out after {self.config.enable_timeout} s ({states})"

    def disable(self) -> tuple[bool, str]:
        with self.lock:
            self.mode = Mode.DISABLED if not self.faults else Mode.QUICK_STOP
            self.stop_count += 1
            self.player.clear()
            self._event("disable requested")
        return True, "drives disabled (power stage off)"

    def halt(self) -> tuple[bool, str]:
        with self.lock:
            self.mode = Mode.QUICK_STOP
            self.stop_count += 1
            self.player.clear()
            self._event("halt requested: quick stop")
        return True, "quick stop commanded"

    def reset_fault(self) -> tuple[bool, str]:
        """Clear latched faults whose cause is gone and reset drive faults; then enable() again."""
        if not self.booted:
            try:
                self.boot()
            except BootError as error:
                return False, f"boot failed again: {error}"
            return True, "drives booted; call enable"
        # A drive that rebooted (power cycle, watchdog) is PRE-OPERATIONAL with its defaults: configure it again.
        ok, reconfigured = self.reconfigure_rebooted()
        if not ok:
            return False, reconfigured
        with self.lock:
            persisting = self._present_causes(self.clock(), for_reset=True)
            if persisting:
                return False, "cause still present: " + "; ".join(persisting)
            faulted = any(d.state in (State.FAULT, State.FAULT_REACTION_ACTIVE) for d in self.drives)
            if (not self.faults and not self._emcy_pending and not faulted and not reconfigured
                    and self.mode != Mode.QUICK_STOP):
                # Nothing to reset: as a CiA 402 drive ignores a fault reset outside FAULT, the drives are
                # left as they are (an enabled robot, a playing trajectory stay so).
                return True, "no fault to reset: drives left as they are"
            self.faults = []
            self._emcy_pending.clear()
            self._fault_reset_ticks = 3  # fault reset rising edge, held a few periods
            # The drives' TPDOs report FAULT until the reset edge has reached them.
            self._reset_grace_until = self.clock() + max(10 * self.config.sync_period, 0.05)
            self.mode = Mode.DISABLED
            self.stop_count += 1
            self._event("fault reset")
        return True, "faults cleared" + (f" ({reconfigured})" if reconfigured else "") + "; call enable"

    def fault(self, cause: str) -> None:
        """Latch a fault: quick stop of all drives from this tick on."""
        with self.lock:
            self._latch(cause)

    # ---------------------------------------------------------------------------------- status
    def snapshot(self) -> dict[str, Any]:
        """A consistent copy of everything the node publishes."""
        with self.lock:
            return {
                "drives": [DriveStatus(**{f: getattr(d, f) for f in d.__dataclass_fields__}) for d in self.drives],
                "heartbeat_ok": [self._heartbeat_alive(d, self._rx_horizon) for d in self.drives],
                "mode": self.mode, "enabled": self._enabled_all and self.mode == Mode.ENABLED,
                "faults": list(self.faults), "booted": self.booted, "boot_error": self.boot_error,
                "commanded": self.commanded.copy(), "commanded_torque": self.commanded_torque.copy(),
                "events": list(self.events), "ticks": self.stats.ticks, "missed": self.stats.missed_periods,
                "clamped": self.stats.clamped_setpoints, "unknown_frames": self.stats.unknown_frames,
                "malformed_frames": self.stats.malformed_frames, "send_failures": self.stats.send_failures,
                "rejected": self.stats.trajectories_rejected, "late": self.stats.trajectories_late,
                "accepted": self.stats.trajectories_accepted, "playing": self.player.busy,
                "playing_source": self.player.source_at(self.clock()),
                "stream_delay": self.player.stream_delay, "streaming": self.player.continuing(self.clock()),
                "late_p99": self.lateness_percentile(99, last=RECENT_TICKS),
                "gripper": ({"joint": self.gripper.joint, "bit": self.gripper.bit, "on": self.outputs.state,
                             "pending": len(self.outputs.pending), "applied": self.outputs.applied,
                             "planned": self.outputs.planned}
                            if self.gripper.enabled else None),
                "bus_state": self.bus_state, "error_frames": self.stats.error_frames, "homed": [
                    (self.homed[k] if setup.homing_method else self.calibrated) for k, setup in enumerate(self.setups)],
            }

    def lateness_percentile(self, percentile: float, last: Optional[int] = None) -> float:
        """Of every tick kept (up to 200 000), or of the `last` ones (cheap enough to ask often)."""
        lateness = self.stats.lateness
        if hasattr(lateness, "recent"):
            values = lateness.recent(last)  # (status.SampleRing: a copy of the buffer, no Python loop)
        elif last is None:
            values = np.array(lateness)
        else:
            values = np.fromiter(itertools.islice(reversed(lateness), last), float)
        return float(np.percentile(values, percentile)) if len(values) else math.nan

    def _event(self, text: str) -> None:
        self.events.append((time.time(), text))

    # ---------------------------------------------------------------------------------- bus I/O
    def _send(self, cob_id: int, data: bytes) -> Optional[float]:
        """Send one frame; the interface's own time of the send (our virtual bus: `sent_at`, monotonic)
        where it tells it, else None."""
        send_frame = getattr(self.bus, "send_frame", None)
        if send_frame is not None and self._trace is None:
            # Our virtual bus (simulated drives): the frame without a can.Message (virtual_bus.py)
            with self._send_lock:
                return send_frame(cob_id, data)
        message = can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)
        with self._send_lock:
            self.bus.send(message)
            sent_at = getattr(self.bus, "sent_at", None)
        if self._trace is not None:
            message.timestamp = time.time()
            self._log_frame(message)
        return sent_at

    def _log_frame(self, message: can.Message) -> None:
        with self._trace_lock:
            if self._trace is not None:
                self._trace(message)

    def _poll_bus_state(self) -> None:
        """python-can's bus state (interfaces that report one): error passive warns, bus off quick-stops."""
        try:
            state = self.bus.state
        except Exception:  # interfaces without a state
            return
        self._set_bus_state(BUS_STATES.get(state, "ACTIVE"))

    def _set_bus_state(self, name: str) -> None:
        if name == self.bus_state:
            return
        with self.lock:
            previous, self.bus_state = self.bus_state, name
            self._event(f"CAN bus state {previous} -> {name}")
            if name == "BUS_OFF":
                self._latch("CAN bus off (the controller stopped sending): quick stop")

    def _on_error_frame(self, message: can.Message) -> None:
        """A controller's error frame (SocketCAN error classes in the id: linux/can/error.h)."""
        data = bytes(message.data)
        with self.lock:
            self.stats.error_frames += 1
        error_class = message.arbitration_id
        if error_class & CAN_ERR_BUSOFF:
            self._set_bus_state("BUS_OFF")
        elif error_class & CAN_ERR_CRTL and len(data) > 1 and data[1] & CAN_ERR_CRTL_PASSIVE:
            self._set_bus_state("PASSIVE")
        elif error_class & CAN_ERR_RESTARTED:
            self._set_bus_state("ACTIVE")

    def _receive_loop(self) -> None:
        next_state_poll = 0.0
        while not self._stop.is_set():
            if self.clock() >= next_state_poll:
                next_state_poll = self.clock() + BUS_STATE_POLL
                self._poll_bus_state()
            # While SYNC runs, a silent bus (every drive lost) must still move the receive horizon
            # on within a period: wait for a frame no longer than half of one.
            wait = 0.5 * self.config.sync_period if self._sync_thread is not None else 0.05
            waiting_since = self.clock()
            try:
                message = self.bus.recv(timeout=wait)
            except can.CanError:
                continue
            except Exception:  # a closed bus at shutdown
                if self._stop.is_set():
                    return
                continue
            if message is None:
                # recv gives up only once the whole wait has passed with nothing received: every frame
                # received before its end has been handled. (Not the clock now: this thread may have
                # been preempted since, with frames queuing up unread; but an interface may give up early.)
                self._rx_horizon = min(waiting_since + wait, self.clock())
                continue
            received = self._receive_time(message)
            if self._trace is not None:
                self._log_frame(message)
            try:
                self._dispatch(message, received)
            except Exception:  # nothing a frame carries may stop reception
                with self.lock:
                    self.stats.malformed_frames += 1
            # Frames come in order: everything received up to this one has been handled.
            self._rx_horizon = received

    def _receive_time(self, message: can.Message) -> float:
        """When the frame was received, on the master clock.

        python-can stamps frames with the wall clock when they are received (virtual bus: when
        sent; socketcan: by the kernel), mapped here with the offset of the two clocks read back to
        back: a TPDO comes a fraction of a period after its SYNC, so the mapping must be good to
        microseconds (a pair of reads split by a thread switch keeps the previous offset). Stamps
        from another time base (hardware clocks of some interfaces) or from the future: the
        processing time."""
        before = self.clock()
        wall = time.time()
        now = self.clock()
        if now - before < CLOCK_PAIR_LIMIT or self._wall_offset is None:
            self._wall_offset = wall - 0.5 * (before + now)
        stamp = message.timestamp
        if stamp and 0.0 <= wall - stamp < RECEIVE_AGE_LIMIT:
            return min(stamp - self._wall_offset, now)
        return now

    def _dispatch(self, message: can.Message, received: Optional[float] = None) -> None:
        cob_id, data = message.arbitration_id, bytes(message.data)
        if received is None:
            received = self._receive_time(message)
        if message.is_error_frame:
            return self._on_error_frame(message)
        if message.is_extended_id or message.is_remote_frame:
            with self.lock:
                self.stats.unknown_frames += 1
            return
        if cob_id == SYNC_COB_ID and self.kernel_sync:
            return self._on_sync_frame(received)  # the periodic task's SYNC, received back (kernel_sync.py)
        function, node_id = cob_id & 0x780, cob_id & 0x7F
        drive = self._by_node.get(node_id)
        if drive is None or node_id == 0:
            with self.lock:
                self.stats.unknown_frames += 1
            return
        if function == 0x180:
            if len(data) != TPDO1_FORMAT.size:
                return self._malformed()
            statusword, position, torque = TPDO1_FORMAT.unpack(data)
            direction, zero, counts_per_rad, torque_scale = self._rx_scale[self._index[node_id]]
            state = cia402.decode_statusword(statusword)
            with self.lock:
                drive.statusword, drive.state = statusword, state
                drive.position_counts = position
                drive.position = direction * (position - zero) / counts_per_rad
                drive.torque = direction * torque * torque_scale
                drive.tpdo_tick, drive.sample_time = self._answered_sync(received)
                drive.tpdo_count += 1
                self._collect(self._index[node_id], 0, drive.tpdo_tick, drive.sample_time,
                              drive.position, drive.torque)
        elif function == 0x280:
            if len(data) != TPDO2_FORMAT.size:
                return self._malformed()
            direction, _, counts_per_rad, _ = self._rx_scale[self._index[node_id]]
            velocity, mode_display = TPDO2_FORMAT.unpack(data)
            with self.lock:
                drive.velocity = direction * velocity / counts_per_rad
                drive.mode_display = mode_display
                tick, when = self._answered_sync(received)
                drive.mode_tick = tick
                self._collect(self._index[node_id], 1, tick, when, drive.velocity)
        elif function == 0x700:
            if len(data) != 1 or data[0] not in NMT_STATES:
                return self._malformed()
            with self.lock:
                drive.nmt_state = NMT_STATES[data[0]]
                if data[0] == 0x00:
                    # A boot-up at any time: after its configuration, the drive lost it (defaults, PRE-OPERATIONAL)
                    # and an incremental encoder its zero; reset_fault configures it again.
                    drive.booted = True
                    drive.last_heartbeat = None
                    if drive.configured:
                        drive.configured, drive.rebooted = False, True
                        self.homed[self._index[node_id]] = False
                    if self.booted:
                        self._latch(f"drive {node_id} ({drive.joint_name}) rebooted (boot-up message): "
                                    f"call reset_fault to configure it again")
                else:
                    drive.last_heartbeat = received
        elif function == 0x080:
            try:
                emergency = emcy.decode(node_id, data)
            except ValueError:
                return self._malformed()
            with self.lock:
                drive.last_emcy_code, drive.last_emcy_text = emergency.code, emergency.text
                if not emergency.is_reset:
                    self._emcy_pending.append(emergency)
        elif function == 0x580:
            if len(data) != 8:
                return self._malformed()
            self._sdo[node_id].on_response(data)
        else:
            # Our own RPDO id, an SDO request or anything else from another node on the bus.
            with self.lock:
                self.stats.unknown_frames += 1

    def _answered_sync(self, received: float) -> tuple[int, float]:
        """(tick, SYNC time) of the SYNC a TPDO received at `received` (master clock) answers: the
        newest sent before it (caller holds the lock).

        The receive thread may get to a frame periods after it arrived (GIL, scheduling): labelling it
        with the tick current at processing time would pair the measured position with a later target,
        a following error of speed x periods that is not there. Interfaces whose timestamps are not
        usable have their frames received at processing time (_receive_time): the current tick."""
        if not self._sync_stamps:
            return self._tick, received
        sync = self._sync_before(received)
        if sync is None:  # older than the SYNCs kept: measured before `received` at least
            return self._sync_stamps[0][1] - 1, received
        return sync[1], sync[0]

    def _tick_at(self, when: float) -> int:
        """The newest SYNC (tick) sent at or before `when` (master clock; caller holds the lock)."""
        if not self._sync_stamps:
            return self._tick
        sync = self._sync_before(when)
        return self._sync_stamps[0][1] - 1 if sync is None else sync[1]

    def _sync_before(self, when: float) -> Optional[tuple[float, int]]:
        stamps = self._sync_stamps
        if stamps[-1][0] <= when:  # the usual case: the receive thread keeps up
            return stamps[-1]
        if len(stamps) > 1 and stamps[-2][0] <= when:  # the next: the receive horizon one SYNC behind
            return stamps[-2]
        index = bisect.bisect_right(stamps, when, key=_sent_time) - 1
        return stamps[index] if index >= 0 else None

    def _collect(self, k: int, pdo: int, tick: int, when: float, *values: float) -> None:
        """Gather the TPDOs (pdo 0: position, torque; 1: velocity) of drive k answering SYNC `tick`;
        once all drives' have come, that set is the newest Measurement (caller holds the lock)."""
        if tick != self._set_tick:
            if tick < self._set_tick:
                return  # an answer to an older SYNC than the set being gathered: that one is incomplete
            self._set_tick, self._set_time, self._set_missing = tick, when, set(self._set_all)
            self._set_values = np.full((3, len(self.drives)), math.nan)
        elif self._set_missing is None:
            return  # that set is complete: a repeated frame
        if pdo == 0:
            self._set_values[0, k], self._set_values[2, k] = values
        else:
            self._set_values[1, k] = values[0]
        self._set_missing.discard((k, pdo))
        if not self._set_missing:
            q, qd, tau = self._set_values
            self.measurement = Measurement(tick, self._set_time, q, qd, tau, self._delay_at_tick(tick))
            self._measurements.append(self.measurement)
            self._set_missing = None

    def measurements_since(self, tick: int, due: float = -math.inf,
                           spacing: float = 0.0) -> tuple[list[Measurement], float]:
        """The complete measurements after SYNC `tick` still in the history (oldest first), thinned to a
        rate of 1/`spacing`: taken from `due` on (master clock), each next one due `spacing` later on a
        steady grid (a sample 4 or 6 ms after the previous one at 200 Hz from 500 Hz SYNC, 5 ms on
        average). Returns them and when the next is due: a caller that passes that back gets the same
        samples whether it asks on time or a second late."""
        with self.lock:  # newest first, back to `tick` only (the caller usually asks for a few)
            history = list(itertools.takewhile(lambda m: m.tick > tick, reversed(self._measurements)))
        if due == -math.inf:
            history = history[:1]  # a first call: the newest alone, not the seconds before it
        taken = []
        for measured in reversed(history):
            if measured.time >= due - 1e-9:
                taken.append(measured)
                # On the grid, unless it fell behind it by more than half a step (a gap: restart there).
                due = max(due + spacing, measured.time + 0.5 * spacing)
        return taken, due

    def _delay_at_tick(self, tick: int) -> float:
        """The stream delay recorded when SYNC `tick` went out (ticks are consecutive in the deque)."""
        delays = self._sync_delays
        if not delays:
            return self.player.stream_delay
        index = tick - delays[0][0]
        if 0 <= index < len(delays) and delays[index][0] == tick:
            return delays[index][1]
        return self.player.stream_delay  # older than the history: the best there is

    def _malformed(self) -> None:
        with self.lock:
            self.stats.malformed_frames += 1

    def _to_position(self, k: int, counts: int) -> float:
        direction, zero, counts_per_rad, _ = self._rx_scale[k]
        return direction * (counts - zero) / counts_per_rad

    # ---------------------------------------------------------------------------------- SYNC loop
    _boot_time = 0.0
    _output_base = 0  # 0x60FE:01 bits other than the gripper's, as the drive had them at configuration
    _next_master_heartbeat = 0.0
    _boot_tick = 0
    _enable_tick = 0
    _reset_grace_until = 0.0
    # Master-clock time up to which every frame received has been handled by the receive thread.
    _rx_horizon = 0.0
    _wall_offset: Optional[float] = None  # time.time() - self.clock(), see _receive_time
