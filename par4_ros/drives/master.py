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
import enum
import math
import struct
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional

import can
import canopen
import numpy as np

from ..codes import Code
from ..config import ConfigError, config_path, load_parameters, _SOURCE_CONFIG
from ..model import Par4Model
from . import cia402, emcy
from .cia402 import State
from .playback import JointTrajectory, TrajectoryError, TrajectoryPlayer, check_samples
from .units import INT32_MAX, INT32_MIN, JointScaling

SYNC_COB_ID = 0x080
SWITCH_INTERVAL = 0.0002  # s, see _sync_loop
# s: frame timestamps older than this at processing are taken for another time base (hardware clocks)
RECEIVE_AGE_LIMIT = 10.0
# s: two clock reads further apart than this were split by a thread switch: no offset from them
CLOCK_PAIR_LIMIT = 20e-6
# s: a receive thread that has not caught up with the bus for this long leaves the master blind
RECEIVE_BLIND_LIMIT = 1.0
NMT_STATES = {0x00: "BOOTUP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}
RPDO_FORMAT = struct.Struct("<Hih")   # controlword, target position, torque offset
TPDO1_FORMAT = struct.Struct("<Hih")  # statusword, position actual, torque actual
TPDO2_FORMAT = struct.Struct("<i")    # velocity actual
FEEDFORWARD_MODES = ("none", "actuator", "full")
INTERFACES = ("virtual", "socketcan", "pcan", "kvaser", "slcan", "ixxat", "vector", "socketcand", "gs_usb")


class BootError(RuntimeError):
    """Boot or configuration failed; the message names the drives (node ids) concerned."""


@dataclass(frozen=True)
class BridgeConfig:
    interface: str = "virtual"
    channel: str = "par4_can"
    bitrate: int = 1_000_000
    simulate: bool = True
    node_ids: tuple[int, ...] = (1, 2, 3, 4)
    sync_period: float = 0.002
    busy_wait: float = 0.0002
    boot_timeout: float = 2.0
    sdo_timeout: float = 0.2
    heartbeat_period: float = 0.05
    heartbeat_timeout: float = 0.15
    tpdo_stale_periods: int = 10
    following_error_limit: float = 0.05
    max_step_per_period: float = 0.07
    start_tolerance: float = 0.02
    enable_timeout: float = 1.0
    feedforward: str = "actuator"
    quick_stop_deceleration: float = 500.0
    realtime_priority: int = 0  # SCHED_FIFO priority of the SYNC thread (0 = normal scheduling)
    following_error_periods: int = 2  # TPDO samples in a row the following error must persist (0x6066)

    # (lo, hi) ranges, also used for the ROS parameter descriptors.
    RANGES = {
        "bitrate": (10_000, 1_000_000), "sync_period": (0.0005, 0.02), "busy_wait": (0.0, 0.002),
        "boot_timeout": (0.05, 30.0), "sdo_timeout": (0.01, 5.0), "heartbeat_period": (0.005, 1.0),
        "heartbeat_timeout": (0.01, 5.0), "tpdo_stale_periods": (1, 100), "following_error_limit": (0.001, 0.5),
        "max_step_per_period": (0.0001, 0.2), "start_tolerance": (0.0, 0.2), "enable_timeout": (0.05, 10.0),
        "quick_stop_deceleration": (10.0, 100000.0), "realtime_priority": (0, 99), "following_error_periods": (1, 100),
    }

    @classmethod
    def from_parameters(cls, params: Mapping[str, Any]) -> "BridgeConfig":
        known = {f for f in cls.__dataclass_fields__}
        values: dict[str, Any] = {}
        for key in known:
            if key not in params:
                continue
            value = params[key]
            default = getattr(cls, key)
            if isinstance(default, bool):
                if not isinstance(value, bool):
                    raise ConfigError(f"{key}: expected true or false, got {value!r}")
            elif isinstance(default, str):
                if not isinstance(value, str) or not value:
                    raise ConfigError(f"{key}: expected a non-empty string, got {value!r}")
            elif isinstance(default, tuple):
                if not isinstance(value, (list, tuple)) or not all(isinstance(v, int) and not isinstance(v, bool)
                                                                    for v in value):
                    raise ConfigError(f"{key}: expected a list of integers, got {value!r}")
                value = tuple(value)
            elif isinstance(default, int):
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ConfigError(f"{key}: expected an integer, got {value!r}")
            else:
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise ConfigError(f"{key}: expected a finite number, got {value!r}")
                value = float(value)
            if key in cls.RANGES:
                lo, hi = cls.RANGES[key]
                if not lo <= value <= hi:
                    raise ConfigError(f"{key}: {value} outside [{lo}, {hi}]")
            values[key] = value
        config = cls(**values)
        if len(config.node_ids) != 4 or len(set(config.node_ids)) != 4 or not all(1 <= n <= 127 for n in config.node_ids):
            raise ConfigError(f"node_ids: expected 4 distinct ids in 1..127, got {list(config.node_ids)}")
        if config.interface not in INTERFACES:
            raise ConfigError(f"interface: '{config.interface}' is not one of {', '.join(INTERFACES)}")
        if config.simulate and config.interface != "virtual":
            raise ConfigError("simulate: the simulated drives need interface 'virtual'")
        if config.feedforward not in FEEDFORWARD_MODES:
            raise ConfigError(f"feedforward: expected one of {', '.join(FEEDFORWARD_MODES)}, got '{config.feedforward}'")
        if config.heartbeat_timeout <= config.heartbeat_period:
            raise ConfigError("heartbeat_timeout: must exceed heartbeat_period")
        if config.busy_wait >= config.sync_period:
            raise ConfigError("busy_wait: must be shorter than sync_period")
        if _interpolation_period_code(config.sync_period) is None:
            raise ConfigError(f"sync_period: {config.sync_period} s is not expressible as n * 10^-k s (n <= 255)")
        return config


def _sent_time(sync_stamp: tuple[float, int]) -> float:
    return sync_stamp[0]


def _interpolation_period_code(period: float) -> Optional[tuple[int, int]]:
    """0x60C2 (value, exponent) with value * 10^exponent = period."""
    for exponent in range(-3, -7, -1):
        value = period / 10.0 ** exponent
        if abs(value - round(value)) < 1e-6 and 1 <= round(value) <= 255:
            return int(round(value)), exponent
    return None


def load_can_parameters(path=None) -> dict[str, Any]:
    """config/can.yaml (installed, else the source tree's copy) merged over nothing; nested dict."""
    if path is None:
        path = config_path("can.yaml")
        if not path.exists():
            path = _SOURCE_CONFIG / "can.yaml"
    return load_parameters(path)


@dataclass
class DriveStatus:
    """The master's picture of one drive (updated by the receive and SYNC threads)."""

    node_id: int
    joint_name: str
    nmt_state: str = "UNKNOWN"
    booted: bool = False
    configured: bool = False
    last_heartbeat: Optional[float] = None  # receive time (master clock) of the latest heartbeat
    statusword: int = 0
    state: State = State.UNKNOWN
    mode_display: int = 0
    position: float = math.nan
    velocity: float = math.nan
    torque: float = math.nan
    position_counts: Optional[int] = None
    tpdo_tick: int = -1        # the SYNC (tick) the latest TPDO1 answers
    sample_time: float = math.nan  # when position/torque were measured (master clock): that SYNC's time
    tpdo_count: int = 0
    last_emcy_code: int = 0
    last_emcy_text: str = ""
    following_error: float = 0.0

    @property
    def heartbeat_ok(self) -> bool:
        return self.last_heartbeat is not None


@dataclass(frozen=True)
class Measurement:
    """Every drive's TPDOs answering one SYNC: the arm's state at one instant (rad, rad/s, N.m)."""

    tick: int
    time: float  # master clock: when that SYNC went out, the drives' measurement instant
    position: np.ndarray
    velocity: np.ndarray
    torque: np.ndarray
    playback_delay: float = 0.0  # s: its SYNC time minus the plan time it answers (stream delay + lateness)


@dataclass
class LoopStats:
    ticks: int = 0
    missed_periods: int = 0
    lateness: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200_000))
    clamped_setpoints: int = 0
    unknown_frames: int = 0
    malformed_frames: int = 0
    send_failures: int = 0
    trajectories_accepted: int = 0
    trajectories_rejected: int = 0
    trajectories_late: int = 0
    latencies: collections.deque = field(default_factory=lambda: collections.deque(maxlen=10_000))
    playback_delay: float = 0.0  # s the trajectory clock was paused for missed periods
    stalls: collections.deque = field(default_factory=lambda: collections.deque(maxlen=10_000))  # s late, >= 1 period


class Mode(enum.Enum):
    DISABLED = "disabled"
    ENABLED = "enabled"      # enabling or enabled
    QUICK_STOP = "quick_stop"


class ActuatorTorqueModel:
    """Feed-forward of the decoupled actuator: tau = I_act qdd + b qd - g_amp cos q (N.m at the arm)."""

    def __init__(self, inertia, gravity_torque=0.0, viscous_friction=0.0):
        self.inertia = np.asarray(inertia, dtype=float)
        self.gravity_torque = float(gravity_torque)
        self.viscous_friction = float(viscous_friction)

    def __call__(self, q, qd, qdd) -> np.ndarray:
        return self.inertia * qdd + self.viscous_friction * qd - self.gravity_torque * np.cos(q)


class DriveMaster:
    """Boot, configure and stream four CiA 402 drives; see the module docstring."""

    def __init__(self, config: BridgeConfig, scaling: JointScaling, model: Par4Model,
                 bus: Optional[can.BusABC] = None, torque_model: Optional[Callable] = None,
                 clock: Callable[[], float] = time.monotonic):
        self.config = config
        self.scaling = scaling
        self.limits = model.limits
        self.joint_names = tuple(model.joint_names)
        self.torque_model = torque_model if config.feedforward != "none" else None
        self.clock = clock
        self.bus = bus
        self._owns_bus = bus is None
        self.network: Optional[canopen.Network] = None
        self.drives = [DriveStatus(node_id, name) for node_id, name in zip(config.node_ids, self.joint_names)]
        self._by_node = {d.node_id: d for d in self.drives}
        self._index = {d.node_id: k for k, d in enumerate(self.drives)}
        # Per joint (direction, zero offset, counts per rad, arm N.m per per-mille) as plain floats: the
        # receive thread converts 8 TPDOs per SYNC period, numpy scalars would cost more than the frame.
        self._rx_scale = [(float(scaling.direction[k]), float(scaling.zero_offset[k]),
                           float(scaling.counts_per_radian[k]),
                           float(scaling.gear_ratio[k] * scaling.rated_torque[k]) / 1000.0)
                          for k in range(len(self.drives))]
        self._sdo: dict[int, canopen.sdo.SdoClient] = {}
        self.lock = threading.RLock()
        self.player = TrajectoryPlayer()
        self.stats = LoopStats()
        self.mode = Mode.DISABLED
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
        self._set_all = frozenset((k, pdo) for k in range(n) for pdo in (0, 1))
        self._set_tick, self._set_time, self._set_missing, self._set_values = -1, math.nan, set(), None
        self._stall_spans: collections.deque = collections.deque(maxlen=256)  # (start, end) master clock
        self._last_sent_counts: Optional[np.ndarray] = None
        self._playing: Optional[JointTrajectory] = None
        self._enabled_all = False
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
                self.bus = can.Bus(interface=self.config.interface, channel=self.config.channel,
                                   bitrate=self.config.bitrate)
        self.network = canopen.Network(self.bus)
        self.network.send_lock = self._send_lock
        empty_od = canopen.ObjectDictionary()
        for drive in self.drives:
            client = canopen.sdo.SdoClient(0x600 + drive.node_id, 0x580 + drive.node_id, empty_od)
            client.network = self.network
            client.RESPONSE_TIMEOUT = self.config.sdo_timeout
            client.MAX_RETRIES = 1
            client.RETRY_DELAY = 0.0
            self._sdo[drive.node_id] = client
        self._rx_thread = threading.Thread(target=self._receive_loop, name="can-master-rx", daemon=True)
        self._rx_thread.start()

    def boot(self) -> None:
        """NMT reset communication, wait for every boot-up, configure by SDO, NMT start, start SYNC.

        Raises BootError naming the drives that did not answer or could not be configured; the
        master stays usable (boot() may be called again)."""
        if self.network is None:
            self.open()
        self.stop_sync()
        with self.lock:
            self.booted = False
            for drive in self.drives:
                drive.booted = drive.configured = False
                drive.last_heartbeat = None
                drive.tpdo_tick = -1
        try:
            self._send(0x000, bytes([0x82, 0]))  # reset communication, all nodes
        except can.CanError as error:
            self._boot_failed(f"cannot send NMT reset communication: {error}")
        deadline = self.clock() + self.config.boot_timeout
        while self.clock() < deadline and not all(d.booted for d in self.drives):
            time.sleep(0.002)
        missing = [d.node_id for d in self.drives if not d.booted]
        if missing:
            self._boot_failed(f"no boot-up from drive node id(s) {missing} within {self.config.boot_timeout} s")
        for drive in self.drives:
            try:
                self._configure(drive)
            except (canopen.SdoAbortedError, canopen.SdoCommunicationError, can.CanError, BootError) as error:
                self._boot_failed(f"configuring drive node id {drive.node_id} ({drive.joint_name}) failed: {error}")
            drive.configured = True
        try:
            self._send(0x000, bytes([0x01, 0]))  # start, all nodes
        except can.CanError as error:
            self._boot_failed(f"cannot send NMT start: {error}")
        # Operational once each drive's heartbeat says so (this also proves the heartbeat consumer).
        deadline = self.clock() + self.config.boot_timeout
        while self.clock() < deadline and not all(d.nmt_state == "OPERATIONAL" for d in self.drives):
            time.sleep(0.002)
        silent = [d.node_id for d in self.drives if d.nmt_state != "OPERATIONAL"]
        if silent:
            self._boot_failed(f"drive node id(s) {silent} not OPERATIONAL (no heartbeat) within "
                              f"{self.config.boot_timeout} s of NMT start")
        with self.lock:
            self.booted = True
            self._boot_time = self.clock()
            self._boot_tick = self._tick
            self.boot_error = ""
            self.mode = Mode.DISABLED
            self.faults = []
            self._event("boot complete: drives " + ", ".join(str(d.node_id) for d in self.drives) + " operational")
        self.start_sync()

    def _boot_failed(self, message: str):
        with self.lock:
            self.boot_error = message
            self._event(message)
        raise BootError(message)

    def _configure(self, drive: DriveStatus) -> None:
        sdo, node = self._sdo[drive.node_id], drive.node_id
        k = self.drives.index(drive)

        def write(index, sub, fmt, value):
            sdo.download(index, sub, struct.pack(fmt, value))

        def read(index, sub, fmt):
            data = sdo.upload(index, sub)
            if len(data) < struct.calcsize(fmt):
                raise BootError(f"object 0x{index:04X}:{sub} answered {len(data)} bytes")
            return struct.unpack_from(fmt, data)[0]

        device_type = read(cia402.DEVICE_TYPE, 0, "<I")
        if device_type & 0xFFFF != 402:
            raise BootError(f"device type 0x{device_type:08X} is not a CiA 402 drive")
        rated = read(cia402.RATED_TORQUE, 0, "<I") / 1000.0
        expected = float(self.scaling.rated_torque[k])
        if abs(rated - expected) > 0.01 * expected:
            raise BootError(f"motor rated torque 0x6076 is {rated} N.m, config says {expected} N.m")
        value, exponent = _interpolation_period_code(self.config.sync_period)
        write(cia402.MODES_OF_OPERATION, 0, "<b", cia402.MODE_CSP)
        write(cia402.INTERPOLATION_PERIOD, 1, "<B", value)
        write(cia402.INTERPOLATION_PERIOD, 2, "<b", exponent)
        write(cia402.QUICK_STOP_OPTION, 0, "<h", 2)
        counts_per_rad = float(self.scaling.counts_per_radian[k])
        write(cia402.QUICK_STOP_DECELERATION, 0, "<I", min(int(self.config.quick_stop_deceleration * counts_per_rad), 2**32 - 1))
        write(cia402.FOLLOWING_ERROR_WINDOW, 0, "<I", min(int(self.config.following_error_limit * counts_per_rad), 2**32 - 2))
        # PDOs: disable, set synchronous transmission, map, enable (CiA 301 procedure).
        pdos = ((0x1400, 0x1600, 0x200, [(cia402.CONTROLWORD, 16), (cia402.TARGET_POSITION, 32), (cia402.TORQUE_OFFSET, 16)]),
                (0x1800, 0x1A00, 0x180, [(cia402.STATUSWORD, 16), (cia402.POSITION_ACTUAL, 32), (cia402.TORQUE_ACTUAL, 16)]),
                (0x1801, 0x1A01, 0x280, [(cia402.VELOCITY_ACTUAL, 32)]))
        for comm, mapping, base, entries in pdos:
            write(comm, 1, "<I", 0x80000000 | (base + node))
            write(comm, 2, "<B", 1)
            write(mapping, 0, "<B", 0)
            for sub, (index, bits) in enumerate(entries, start=1):
                write(mapping, sub, "<I", (index << 16) | bits)
            write(mapping, 0, "<B", len(entries))
            write(comm, 1, "<I", base + node)
        write(cia402.HEARTBEAT_PRODUCER_TIME, 0, "<H", max(1, round(self.config.heartbeat_period * 1000)))
        statusword = read(cia402.STATUSWORD, 0, "<H")
        mode_display = read(cia402.MODES_OF_OPERATION_DISPLAY, 0, "<b")
        position = read(cia402.POSITION_ACTUAL, 0, "<i")
        with self.lock:
            drive.statusword, drive.state = statusword, cia402.decode_statusword(statusword)
            drive.mode_display = mode_display
            drive.position_counts = position
            drive.position = self._to_position(k, position)
            drive.sample_time = self.clock()  # the SDO answer just came: measured about now

    def close(self) -> None:
        """Quick stop anything moving, disable, stop the threads, close the bus (if ours)."""
        if self._sync_thread is not None and self._sync_thread.is_alive():
            with self.lock:
                if self.mode == Mode.ENABLED:
                    self.mode = Mode.QUICK_STOP
                    self._event("shutting down: quick stop")
            deadline = self.clock() + 0.5
            while self.clock() < deadline and any(d.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)
                                                  for d in self.drives):
                time.sleep(0.005)
        self.stop_sync()
        self._stop.set()
        if self._rx_thread is not None:
            self._rx_thread.join(timeout=1.0)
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
            self._event(f"enable timed out ({states})")
        return False, f"enable timed out after {self.config.enable_timeout} s ({states})"

    def disable(self) -> tuple[bool, str]:
        with self.lock:
            self.mode = Mode.DISABLED if not self.faults else Mode.QUICK_STOP
            self.player.clear()
            self._event("disable requested")
        return True, "drives disabled (power stage off)"

    def halt(self) -> tuple[bool, str]:
        with self.lock:
            self.mode = Mode.QUICK_STOP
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
        with self.lock:
            persisting = self._present_causes(self.clock(), for_reset=True)
            if persisting:
                return False, "cause still present: " + "; ".join(persisting)
            self.faults = []
            self._emcy_pending.clear()
            self._fault_reset_ticks = 3  # fault reset rising edge, held a few periods
            # The drives' TPDOs report FAULT until the reset edge has reached them.
            self._reset_grace_until = self.clock() + max(10 * self.config.sync_period, 0.05)
            self.mode = Mode.DISABLED
            self._event("fault reset")
        return True, "faults cleared; call enable"

    def fault(self, cause: str) -> None:
        """Latch a fault: quick stop of all drives from this tick on."""
        with self.lock:
            self._latch(cause)

    def submit_trajectory(self, times, positions, velocities=None, accelerations=None,
                          start_time: Optional[float] = None, received_time: Optional[float] = None) -> tuple[Code, str]:
        """Check and queue a trajectory (arrays per joint in joint_0..3 order) to start at the monotonic
        start_time (None or past: now). Returns (Code, message); nothing is queued unless SUCCESS."""
        now = self.clock()
        received = now if received_time is None else received_time
        stamp = start_time
        if start_time is not None:
            start_time = self.player.stream_start_time(start_time, now)  # provisional, see below
        try:
            late = start_time is not None and start_time < now
            trajectory = JointTrajectory(times, positions, velocities, accelerations,
                                         start_time=now if start_time is None or late else start_time,
                                         received_time=received, late=late)
            if trajectory.positions.shape[1] != len(self.drives):
                raise TrajectoryError(Code.INVALID_INPUT, f"trajectory: {trajectory.positions.shape[1]} joints, "
                                                          f"expected {len(self.drives)}")
            limits = self.limits
            check_samples(trajectory, self.config.sync_period, limits.position_min, limits.position_max,
                          limits.velocity_max, self.config.max_step_per_period)
            if self.config.feedforward == "full" and self.trajectory_torque_model is not None:
                # The full dynamic model is too slow per tick: evaluate it once per point.
                _, qd, qdd = trajectory.evaluate(trajectory.times)
                trajectory.torques = self.trajectory_torque_model(trajectory.times, trajectory.positions, qd, qdd)
            with self.lock:
                if stamp is not None:
                    # Where the stream plays it now: the SYNC loop may have paused the trajectory clock
                    # (missed periods) while the trajectory was being checked; it shifts under this lock.
                    now = self.clock()
                    start_time = self.player.stream_start_time(stamp, now)
                    late = start_time < now
                    trajectory.start_time, trajectory.late = (now if late else start_time), late
                if self.mode != Mode.ENABLED or not self._enabled_all:
                    raise TrajectoryError(Code.DRIVE_FAULT, "drives not enabled" + (
                        " (fault: " + "; ".join(self.faults) + ")" if self.faults else ""))
                expected = self._expected_position(trajectory.start_time)
                start, _, _ = trajectory.evaluate(0.0)
                gap = np.max(np.abs(start - expected))
                if gap > self.config.start_tolerance:
                    raise TrajectoryError(Code.JOINT_LIMITS, f"trajectory starts {gap:.4f} rad from the commanded "
                                                             f"position (start_tolerance {self.config.start_tolerance})")
                self.player.submit(trajectory)
                self.stats.trajectories_accepted += 1
                if late:
                    self.stats.trajectories_late += 1
                    if start_time is not None:
                        # Started after its (stream) stamp: the plan plays that much later from now on.
                        self.player.stream_delay += trajectory.start_time - start_time
        except TrajectoryError as error:
            with self.lock:
                self.stats.trajectories_rejected += 1
                self._event(f"trajectory rejected: {error}")
            return error.code, str(error)
        return Code.SUCCESS, "late: started now" if late else ""

    def _expected_position(self, when: float) -> np.ndarray:
        trajectory = self.player.expected_at(when)
        if trajectory is None:
            return self.commanded.copy()
        return trajectory.evaluate(when - trajectory.start_time)[0]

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
            }

    def lateness_percentile(self, percentile: float) -> float:
        values = np.array(self.stats.lateness)
        return float(np.percentile(values, percentile)) if len(values) else math.nan

    def _event(self, text: str) -> None:
        self.events.append((time.time(), text))

    # ---------------------------------------------------------------------------------- bus I/O
    def _send(self, cob_id: int, data: bytes) -> None:
        message = can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)
        with self._send_lock:
            self.bus.send(message)

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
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
        if message.is_extended_id or message.is_remote_frame or message.is_error_frame:
            with self.lock:
                self.stats.unknown_frames += 1
            return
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
            velocity, = TPDO2_FORMAT.unpack(data)
            with self.lock:
                drive.velocity = direction * velocity / counts_per_rad
                tick, when = self._answered_sync(received)
                self._collect(self._index[node_id], 1, tick, when, drive.velocity)
        elif function == 0x700:
            if len(data) != 1 or data[0] not in NMT_STATES:
                return self._malformed()
            with self.lock:
                drive.nmt_state = NMT_STATES[data[0]]
                if data[0] == 0x00:
                    drive.booted = True
                    drive.last_heartbeat = None
                    if self.booted:
                        self._latch(f"drive {node_id} ({drive.joint_name}) rebooted (boot-up message)")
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
            self._sdo[node_id].on_response(cob_id, bytearray(data), message.timestamp)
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
            self._set_missing = None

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

    def _latch(self, cause: str) -> None:
        # Caller holds the lock.
        if cause not in self.faults:
            self.faults.append(cause)
            self.fault_log.append((self._tick, self.clock(), cause))
            self._event("FAULT: " + cause)
        self.mode = Mode.QUICK_STOP
        self.player.clear()

    # ---------------------------------------------------------------------------------- SYNC loop
    def start_sync(self) -> None:
        if self._sync_thread is not None and self._sync_thread.is_alive():
            return
        self._sync_stop = threading.Event()
        self._sync_thread = threading.Thread(target=self._sync_loop, name="can-master-sync", daemon=True)
        self._sync_thread.start()

    def stop_sync(self) -> None:
        if self._sync_thread is not None:
            self._sync_stop.set()
            self._sync_thread.join(timeout=2.0)
            self._sync_thread = None

    def _sync_loop(self) -> None:
        # CPython hands the GIL over only every switch interval (5 ms by default), far longer than a
        # SYNC period: a waiting SYNC thread would miss periods behind the receive threads.
        if sys.getswitchinterval() > SWITCH_INTERVAL:
            sys.setswitchinterval(SWITCH_INTERVAL)
        if self.config.realtime_priority > 0:
            # Other processes on the machine (the other nodes, DDS) must not delay SYNC: real-time
            # scheduling for this thread only (Linux applies it to the calling thread).
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.config.realtime_priority))
                self._event(f"SYNC thread runs SCHED_FIFO priority {self.config.realtime_priority}")
            except (AttributeError, OSError) as error:
                self._event(f"real-time priority not available ({error}); SYNC runs with normal scheduling")
        period, busy = self.config.sync_period, self.config.busy_wait
        clock, stop = self.clock, self._sync_stop
        start = clock()
        k = 1
        while not stop.is_set():
            deadline = start + k * period
            remaining = deadline - clock()
            if remaining > busy:
                time.sleep(remaining - busy)
            while clock() < deadline:
                pass
            now = clock()
            late = now - deadline
            if late >= period:
                # This process did not run for a while (a stall of the whole interpreter, drives
                # simulated here included): silence on the bus during the stall does not count.
                skipped = int(late // period)
                with self.lock:
                    self._stall_spans.append((deadline, now))
                    # The trajectory clock pauses for the missed periods: the drives get the planned
                    # setpoint sequence, late, instead of a catch-up jump. Under the lock, so a
                    # trajectory being submitted joins the stream on the same (shifted) clock.
                    self.player.shift(skipped * period)
                self.stats.stalls.append(late)
                self.stats.missed_periods += skipped
                k += skipped
                late -= skipped * period
                self.stats.playback_delay += skipped * period
            self.stats.lateness.append(late)
            try:
                self._tick_once(start + (k + 2) * period, scheduled=start + k * period)
            except Exception as error:  # never let the loop die: stop the drives instead
                self.fault(f"internal error in the SYNC loop: {error!r}")
            k += 1

    def _tick_once(self, evaluation_time: float, scheduled: float | None = None) -> None:
        """One SYNC period: SYNC, safety, setpoints, RPDOs. evaluation_time: when the drives reach the
        targets sent now; scheduled: when this SYNC was due."""
        with self.lock:
            self._tick += 1  # before the SYNC goes out: TPDOs answering it carry this tick
            self.stats.ticks += 1
            # Safety first, on what answered the previous SYNCs (before this SYNC's answers arrive).
            for cause in self._present_causes(self.clock()):
                self._latch(cause)
            # As late as possible before the send: this is the drives' measurement instant too.
            stamp = self.clock()
            self._sync_stamps.append((stamp, self._tick))
            # What the drives measure at this SYNC answers targets timed on the schedule, so a SYNC
            # that goes out late (by less than a period: more is a missed period, and shifts the
            # stream) is that much further from its plan time too.
            late = max(0.0, stamp - scheduled) if scheduled is not None else 0.0
            self._sync_delays.append((self._tick, self.player.stream_delay + late))
        try:
            self._send(SYNC_COB_ID, b"")
        except can.CanError as error:
            self.stats.send_failures += 1
            self.fault(f"SYNC send failed: {error}")
        with self.lock:
            self._update_enable_state()
            controlwords, targets, torques, trajectory = self._setpoints(evaluation_time)
        counts = self.scaling.position_to_counts(targets)
        permille = self.scaling.torque_to_permille(torques) if torques is not None else np.zeros(len(self.drives), int)
        failed = None
        for k, drive in enumerate(self.drives):
            try:
                self._send(0x200 + drive.node_id, RPDO_FORMAT.pack(controlwords[k], int(counts[k]), int(permille[k])))
            except (can.CanError, struct.error) as error:
                failed = error
        sent_time = self.clock()
        if failed is not None:
            self.stats.send_failures += 1
            self.fault(f"RPDO send failed: {failed}")
        for listener in self.rpdo_listeners:
            listener(self._tick, counts, controlwords, sent_time)
        if trajectory is not None and trajectory.received_time is not None and not getattr(trajectory, "_first_sent", False):
            trajectory._first_sent = True
            self.stats.latencies.append(sent_time - trajectory.received_time)

    def _present_causes(self, now: float, for_reset: bool = False) -> list[str]:
        """Causes for a quick stop that exist right now (caller holds the lock). for_reset: leave out
        drive faults, which the fault reset itself clears."""
        causes = []
        if not self.booted:
            return causes
        # Silence is judged up to the receive horizon only: what happened on the bus later has not
        # been read yet, however late that is (see the module docstring).
        horizon = self._rx_horizon
        horizon_tick = self._tick_at(horizon)
        blind_limit = max(RECEIVE_BLIND_LIMIT, 2 * self.config.heartbeat_timeout)
        if self._running_time(max(horizon, self._boot_time), now) > blind_limit:
            causes.append(f"receive thread has not caught up with the bus for {now - horizon:.3f} s "
                          f"(limit {blind_limit} s): no feedback from the drives")
        for k, drive in enumerate(self.drives):
            name = f"drive {drive.node_id} ({drive.joint_name})"
            # Counted in SYNCs sent: a stall of this process sends none, so it adds no silence.
            answered = drive.tpdo_tick
            silent_ticks = horizon_tick - answered
            if answered >= 0 and silent_ticks > self.config.tpdo_stale_periods:
                causes.append(f"{name}: no TPDO for more than {self.config.tpdo_stale_periods} SYNC periods")
            elif answered < 0 and horizon_tick - self._boot_tick > self.config.tpdo_stale_periods + 2:
                causes.append(f"{name}: no TPDO since start")
            if not self._heartbeat_alive(drive, horizon, strict=for_reset):
                causes.append(f"{name}: heartbeat lost (none for {self.config.heartbeat_timeout} s)")
            if drive.state in (State.FAULT, State.FAULT_REACTION_ACTIVE) and not for_reset \
                    and now >= self._reset_grace_until:
                causes.append(f"{name}: drive in {drive.state.name}" +
                              (f", last EMCY {drive.last_emcy_text}" if drive.last_emcy_code else ""))
            # Heartbeats sent before NMT start may still arrive just after it: one timeout of grace.
            if drive.last_heartbeat is not None and drive.nmt_state != "OPERATIONAL" \
                    and now - self._boot_time > self.config.heartbeat_timeout:
                causes.append(f"{name}: NMT state {drive.nmt_state}")
        while self._emcy_pending and not for_reset:
            emergency = self._emcy_pending.pop(0)
            drive = self._by_node[emergency.node_id]
            self._latch(f"drive {drive.node_id} ({drive.joint_name}): EMCY {emergency.text}")
        over = getattr(self, "_following_over", None) or [0] * len(self.drives)
        for k, drive in enumerate(self.drives):
            # As a drive's following error time out (0x6066): the error must persist for
            # following_error_periods TPDO samples in a row (each paired with the target of the SYNC it
            # answers, see _answered_sync).
            persistent = over[k] >= self.config.following_error_periods
            if abs(drive.following_error) > self.config.following_error_limit and (persistent or for_reset):
                causes.append(f"drive {drive.node_id} ({drive.joint_name}): following error "
                              f"{drive.following_error:.4f} rad above {self.config.following_error_limit}")
        return causes

    def _heartbeat_alive(self, drive: DriveStatus, horizon: float, strict: bool = False) -> bool:
        """No heartbeat gap above the timeout up to `horizon`, the receive horizon (master clock).

        Silence counts only while this process ran (strict, for a reset: regardless): drives simulated
        here stall with it, and interfaces without receive timestamps see frames at processing time.
        Before the first heartbeat after boot: one timeout from the configuration."""
        if drive.last_heartbeat is None and not self.booted:
            return True
        last = self._boot_time if drive.last_heartbeat is None else max(drive.last_heartbeat, self._boot_time)
        silence = horizon - last if strict else self._running_time(last, horizon)
        return silence <= self.config.heartbeat_timeout

    def _running_time(self, since: float, until: float) -> float:
        """Time from since to until (master clock) outside the stalls of this process seen by the SYNC loop."""
        span = until - since
        for start, end in reversed(self._stall_spans):
            if end <= since:
                break  # spans are in time order
            span -= max(0.0, min(end, until) - max(start, since))
        return span

    _boot_time = 0.0
    _boot_tick = 0
    _enable_tick = 0
    _reset_grace_until = 0.0
    # Master-clock time up to which every frame received has been handled by the receive thread.
    _rx_horizon = 0.0
    _wall_offset: Optional[float] = None  # time.time() - self.clock(), see _receive_time

    def _update_enable_state(self) -> None:
        if self.mode == Mode.ENABLED:
            # Only TPDOs answering SYNCs after the request count (older ones may predate a quick stop).
            enabled = all(d.state == State.OPERATION_ENABLED and d.tpdo_tick > self._enable_tick + 1
                          for d in self.drives)
            if self._enabled_all and not enabled:
                bad = [f"{d.node_id}: {d.state.name}" for d in self.drives if d.state != State.OPERATION_ENABLED]
                self._latch("drive left OPERATION_ENABLED (" + ", ".join(bad) + ")")
            elif enabled and not self._enabled_all and np.all(
                    np.abs(self.commanded - [d.position for d in self.drives]) < self.config.start_tolerance):
                self._enabled_all = True
                self._event("all drives OPERATION_ENABLED")
        else:
            self._enabled_all = False

    def _setpoints(self, when: float):
        """Controlwords, targets (rad), feed-forward torques for this tick (caller holds the lock)."""
        n = len(self.drives)
        actual = np.array([d.position for d in self.drives])
        controlwords = np.zeros(n, dtype=int)
        torques = None
        trajectory = None
        for k, drive in enumerate(self.drives):
            if self.mode == Mode.ENABLED:
                controlwords[k] = cia402.controlword_towards(drive.state, True)
            elif self.mode == Mode.QUICK_STOP:
                controlwords[k] = cia402.quick_stop_controlword(drive.state)
            else:
                controlwords[k] = cia402.controlword_towards(drive.state, False)
            if self._fault_reset_ticks > 0 and drive.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                controlwords[k] = cia402.CW_FAULT_RESET
        self._fault_reset_ticks = max(0, self._fault_reset_ticks - 1)
        # Following error of the latest TPDO against the target its drive was tracking then.
        self._measure_following_errors(actual)
        if self.mode == Mode.ENABLED and self._enabled_all:
            trajectory = self.player.active_at(when)
            middle = None  # the trajectory half a period earlier (for the torque feed-forward)
            if trajectory is not None:
                t = when - trajectory.start_time
                if trajectory.torques is None and self.torque_model is not None:
                    p, v, a = trajectory.evaluate(np.array([t, t - 0.5 * self.config.sync_period]))
                    (q, qd, qdd), middle = (p[0], v[0], a[0]), (p[1], v[1], a[1])
                else:
                    q, qd, qdd = trajectory.evaluate(t)
            else:
                q, qd, qdd = self.commanded.copy(), np.zeros(n), np.zeros(n)
            q = np.where(np.isfinite(q), q, actual)
            precomputed = None
            if trajectory is not None and trajectory.torques is not None:
                precomputed = trajectory.torque_at(when - 0.5 * self.config.sync_period - trajectory.start_time)
            if precomputed is not None:
                torques = precomputed
            elif self.torque_model is not None:
                # The drive applies the offset over the period that ends at `when`: take its middle.
                if middle is not None:
                    qm, qdm, qddm = middle
                else:
                    qm, qdm, qddm = q, qd, qdd
                torques = np.asarray(self.torque_model(qm, qdm, qddm), dtype=float)
                torques = np.where(np.isfinite(torques), torques, 0.0)
            targets = self._limit(q)
            self._targets.append((self._tick, targets.copy()))
        else:
            # Not enabled: the target follows the arm (step-limited too), so enabling never jumps.
            if np.all(np.isfinite(actual)):
                targets = self._limit(actual, count=False)
            else:
                targets = np.where(np.isfinite(self.commanded), self.commanded, 0.0)
            self._targets.append((self._tick, None))
        self.commanded = targets
        self.commanded_torque = torques if torques is not None else np.zeros(n)
        self._playing = trajectory
        return controlwords, targets, torques, trajectory

    def _limit(self, q: np.ndarray, count: bool = True) -> np.ndarray:
        """Clip to the joint limits and to max_step_per_period from the last target sent."""
        limits = self.limits
        previous = self.commanded
        limited = np.clip(q, limits.position_min, limits.position_max)
        if np.all(np.isfinite(previous)):
            step = self.config.max_step_per_period
            limited = np.clip(limited, previous - step, previous + step)
        # Counts must fit int32 (they do for any sane scaling; never send a wrapped value).
        counts = self.scaling.position_to_counts(limited)
        if np.any(counts < INT32_MIN) or np.any(counts > INT32_MAX):
            limited = previous.copy()
        if count and np.any(np.abs(limited - q) > 1e-12):
            self.stats.clamped_setpoints += 1
        return limited

    def _measure_following_errors(self, actual: np.ndarray) -> None:
        if self.mode != Mode.ENABLED or not self._enabled_all:
            for drive in self.drives:
                drive.following_error = 0.0
            return
        targets = dict(self._targets)
        if getattr(self, "_following_over", None) is None:
            self._following_over = [0] * len(self.drives)  # consecutive TPDO samples above the window
            self._following_sample = [None] * len(self.drives)
        for k, drive in enumerate(self.drives):
            reference = targets.get(drive.tpdo_tick - 2)
            if reference is None or not math.isfinite(actual[k]):
                continue
            drive.following_error = float(reference[k] - actual[k])
            if drive.tpdo_tick == self._following_sample[k]:
                continue  # no new TPDO from this drive: the same sample must not count twice
            self._following_sample[k] = drive.tpdo_tick
            exceeded = abs(drive.following_error) > self.config.following_error_limit
            self._following_over[k] = self._following_over[k] + 1 if exceeded else 0
