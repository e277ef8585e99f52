"""Simulated CiA 402 servo drives on a python-can bus (the `virtual` interface by default).

One SimulatedDrive per node id, all served by one SimulatedDriveSet (sim_drive_set.py: one bus, one receive thread, one
heartbeat thread), so that four drives cost two Python threads. Each drive has:
- NMT slave (boot-up message, start/stop/pre-operational/reset), heartbeat producer (0x1017);
- an SDO server (canopen.LocalNode) over an object dictionary with the objects the bridge uses
  (sim_drive_od.py);
- PDO mapping read from its object dictionary at NMT start (RPDO 0x1400/0x1600, TPDO 0x1800/0x1A00...);
- the CiA 402 state machine (par4_ros.drives.cia402) in cyclic synchronous position mode, or in
  interpolated position mode (7) with an input buffer (ip_buffer.py; see _run_buffered);
- a motor and arm model per joint: inertia (the dynamics core's actuator inertia), arm gravity, viscous
  friction, a torque limit, and a PD position loop with torque feed-forward at an internal rate of
  4 kHz (in lock-step one period per SYNC; otherwise on the drive's own clock, fixed steps up to each
  SYNC). The reference moves at each segment's planned speed (latched target minus the previous one,
  over the interpolation period), correcting its offset from the previous target over two periods, so
  SYNC jitter does not jerk it. With extrapolation_time > 0 (off lock-step) the speed reference is
  second order (the targets' speed plus their change of speed, continuous from segment to segment, on
  the drive's own slot grid) and a missed SYNC is bridged: the reference goes on with the targets' last
  speed, acceleration and jerk (extrapolated_speed) for up to extrapolation_time, then ramps down on the
  quick stop deceleration; the next target is taken as the continuation of that extrapolation (SYNC slots counted
  on the drive's clock). extrapolation_time 0: linear interpolation from each SYNC's arrival, a late
  SYNC bridged for at most half a period, then the drive holds. When the torque limit is hit the arm
  lags and then overshoots.
- the master's heartbeat consumed (0x1016) and what a drive does when it is lost (EMCY 0x8130, then
  0x6007: fault, disable voltage or quick stop, from where the arm was when the consumer time ran out,
  a frozen bus process included): sim_drive_connection.py. Over a gap the loop runs on (an arm at rest
  holds at no cost); in PRE-OPERATIONAL too (no PDOs: the drive bridges, ramps down and holds);
- fault injection: drive fault with EMCY, heartbeat stop, frozen TPDOs.
Positions are in counts etc. on the bus, exactly like a real drive; units.JointScaling converts.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Callable

import can
import canopen
from canopen import objectdictionary as odlib
from canopen.sdo import SdoAbortedError

from . import cia402, emcy, ip_buffer
from . import sim_drive_connection as connection
from .cia402 import State
from .gripper import BIT_MASK_SUB, DIGITAL_OUTPUTS, PHYSICAL_OUTPUTS_SUB
from .sim_drive_od import (MAPPABLE, N_PDO, OPERATING_MODES, _PdoLayout, build_object_dictionary,  # noqa: F401
                           check_mapping, pdo_layout)
from .sim_motor import MotorModel  # noqa: F401 (public name)
from .units import JointScaling
from .virtual_bus import FastVirtualBus, FaultableVirtualBus, _InlineReceiver  # noqa: F401 (public names)

NMT_BOOTUP, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
NMT_STATE_NAMES = {NMT_BOOTUP: "BOOTUP", NMT_STOPPED: "STOPPED", NMT_OPERATIONAL: "OPERATIONAL",
                   NMT_PRE_OPERATIONAL: "PRE-OPERATIONAL"}
NMT_START, NMT_STOP, NMT_ENTER_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x01, 0x02, 0x80, 0x81, 0x82
SYNC_COB_ID = 0x080
INTERNAL_RATE_HZ = 4000.0
HEARTBEAT_WAKE = 0.01  # s: the longest the heartbeat thread sleeps
# s of a gap (the bus process stalled) the loop runs through; beyond, the model's clock restarts (the
# drive has long come to rest: its loop holds, see _holding_at_rest, at no cost)
MAX_CATCH_UP_S = 60.0
JITTER_TOLERANCE = 0.5  # periods a segment is extrapolated when the next SYNC is late (no extrapolation)
SLOT_LOCK = 0.05  # fraction of a SYNC's offset from its slot the drive's slot grid moves by (extrapolation)
# The SYNC-locked grid of interpolated position mode (_lock_to_sync), where the grid alone times the
# records. A master's SYNC is never early, only late by its jitter: the grid locks to the earliest
# arrivals, so each SYNC finds its own boundary passed and the drive takes one record per SYNC, in step
# with the master's count. An early SYNC pulls the grid half way at once; a late one by this fraction
# only (0.05 of a 0.3 ms jitter moved the grid enough to stretch segments: 6 % more acceleration felt;
# 0.005 follows a clock drift of 1000 ppm within 0.5 ms).
SYNC_LOCK_EARLY = 0.5
SYNC_LOCK_LATE = 0.005
# SYNCs after NMT start over which the grid's phase is acquired: the earliest of (arrival - n periods) over
# the n-th SYNC received (a missed SYNC only makes the later ones look later), before the lock above
SYNC_ACQUISITION = 50
# A SYNC up to this fraction of a period before a slot of the drive's grid is that slot's; one later, up
# to a period late, is the slot before's: the master counts a SYNC as missed only a whole period late.
SLOT_EARLY = 0.1
ACCELERATION_PEAK_DECAY = 0.95  # per segment: how fast the extrapolation's acceleration bound forgets

ABORT_VALUE_RANGE = 0x06090030


class _ObjectCache(dict):
    """A drive's configuration objects as last written (SDO writes update it, resets clear it), and
    `derived`: values computed from them at every SYNC (the interpolation period, the mode ...), dropped
    whenever an entry changes, so they always follow the objects."""

    def __init__(self):
        super().__init__()
        self.derived: dict = {}

    def __setitem__(self, key, value) -> None:
        self.derived.clear()
        super().__setitem__(key, value)

    def clear(self) -> None:
        self.derived.clear()
        super().clear()


class SimulatedDrive:
    """One CiA 402 slave: protocol state, object dictionary, motor model (see the module docstring)."""

    def __init__(self, node_id: int, scaling: JointScaling, motor: MotorModel, initial_position: float = 0.0):
        if not 1 <= node_id <= 127:
            raise ValueError(f"node id must be 1..127, got {node_id}")
        self.node_id = node_id
        # lockstep: the simulated physics is clocked by SYNC (one interpolation period per SYNC), so a
        # stall of this Python process pauses robot and trajectory together instead of letting the arm
        # run on against a held target; off: the physics follows the wall clock between SYNCs.
        self.lockstep = False
        # s a missed SYNC (or lost RPDO) is bridged by continuing the last targets' motion (their velocity
        # and acceleration) before the drive ramps down on its quick stop deceleration; 0: bridged for
        # half a period, then the drive holds (see _integrate). Never used in lock-step (no SYNC is missed
        # there: a stall pauses the robot).
        self.extrapolation_time = 0.0
        self.scaling = scaling  # one joint
        self.motor = motor
        self.rated_torque = float(scaling.rated_torque[0])
        self._counts_per_rad = float(scaling.counts_per_radian[0])
        self._direction = float(scaling.direction[0])
        self._zero = float(scaling.zero_offset[0])
        self._torque_scale = float(scaling.gear_ratio[0] * scaling.rated_torque[0])  # N.m at the arm per rated
        self.local = canopen.LocalNode(node_id, build_object_dictionary(node_id, round(self.rated_torque * 1000)))
        self.local.add_read_callback(self._on_sdo_read)
        self.local.add_write_callback(self._on_sdo_write)
        self.lock = threading.RLock()
        self._od_cache = _ObjectCache()
        # Protocol state.
        self.nmt_state = NMT_BOOTUP
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.controlword = 0
        self._steady_controlword: tuple | None = None  # (state, word, previous word) that changes nothing
        self.error_register = 0
        self.last_emcy_code = 0
        self.rpdo_layouts: dict[int, _PdoLayout] = {}
        self.tpdo_layouts: list[_PdoLayout] = []
        self.pending_target: int | None = None  # counts, from the latest RPDO, applied at the next SYNC
        self.torque_offset = 0                   # per mille, applied from the SYNC after its RPDO
        self.pending_torque_offset = 0
        self.outputs = 0                         # 0x60FE:01 as last written (SDO at once, RPDO at the SYNC)
        self.pending_outputs: int | None = None
        # (monotonic time, physical outputs = 0x60FE:01 & 0x60FE:02) at each change: the SYNC's time for
        # an RPDO's, the write's for an SDO's (what a scope on the valve terminal would show).
        self.output_log: list[tuple[float, int]] = []
        # Fault injection.
        self.heartbeat_enabled = True
        # The master's heartbeat, consumed (0x1016) and what losing it does (0x6007): sim_drive_connection.py
        self.master_watch = connection.HeartbeatConsumer()
        self.master_lost = False  # the reaction to a lost master runs its ramp
        self.tpdos_frozen = False
        # Motor and arm (rad, rad/s at the arm).
        self.q = float(initial_position)
        self.qd = 0.0
        self.torque = 0.0
        self.reference = self.q           # interpolated position reference
        self.segment_start = self.q       # CSP linear interpolation from here ...
        self.segment_end = self.q         # ... to the target latched at the last SYNC
        self.segment_elapsed = 0.0
        self.segment_velocity = 0.0
        self.planned_velocity = 0.0       # the targets' own speed (segment_velocity without the correction)
        self.segment_acceleration = 0.0   # the targets' change of speed, for extrapolation
        self.segment_jerk = 0.0           # ... and the change of that (extrapolation)
        self.acceleration_peak = 0.0      # the largest recent |change of speed| (extrapolation's bound)
        self.extrapolated_periods = 0     # SYNC periods bridged by extrapolation so far
        # Interpolated position mode (7): the input buffer (0x60C4), consumed one record per period on
        # the drive's slot grid while ip mode is active (OPERATION_ENABLED and controlword bit 4).
        self.ip_buffer = ip_buffer.InterpolationBuffer()
        self.ip_active = False
        self.underrun_periods = 0         # slots that found the buffer empty (the reference extrapolated)
        self._slots_without_record = 0    # ... since the last record
        self._records_owed = 0            # records of such slots not yet come (dropped when they do)
        self.clock = time.monotonic       # stamps a record's arrival (off lock-step)
        self.quick_stop_velocity = 0.0
        self.last_sync_time: float | None = None
        # Off lock-step, the drive's loop runs on its own clock: fixed steps of 1 / INTERNAL_RATE_HZ up to
        # each SYNC (the remainder carries over). physics_time is where that clock stands.
        self.physics_time: float | None = None
        self.slot_time: float | None = None  # drive clock at the start of the current segment's slot
        self.sync_grid: float | None = None  # a boundary of the SYNC-locked grid (_lock_to_sync)
        self.samples = None  # (times, q) of every sample_every-th loop step while recording, else None
        self.sample_every = 1
        self.sample_count = 0
        self.next_heartbeat = 0.0
        self.rpdo_count = 0
        self.sync_count = 0
        self.clamped_targets = 0

    # -- object dictionary --------------------------------------------------------------------
    def _od(self, index: int, subindex: int = 0) -> int:
        """A configuration object's value, cached (SDO writes update the cache; resets clear it)."""
        key = (index, subindex)
        value = self._od_cache.get(key)
        if value is None:
            obj = self.local.object_dictionary[index]
            var = obj[subindex] if isinstance(obj, (odlib.ODRecord, odlib.ODArray)) else obj
            stored = self.local.data_store.get(index, {}).get(subindex)
            value = var.decode_raw(stored) if stored is not None else var.default
            self._od_cache[key] = value
        return value

    @property
    def heartbeat_time(self) -> float:
        derived = self._od_cache.derived
        value = derived.get("heartbeat_time")
        if value is None:
            value = derived["heartbeat_time"] = self._od(cia402.HEARTBEAT_PRODUCER_TIME) / 1000.0
        return value

    @property
    def interpolation_period(self) -> float:
        derived = self._od_cache.derived
        period = derived.get("period")
        if period is None:
            value = self._od(cia402.INTERPOLATION_PERIOD, 1)
            exponent = self._od(cia402.INTERPOLATION_PERIOD, 2)
            period = derived["period"] = value * 10.0 ** exponent
        return period

    @property
    def mode(self) -> int:
        mode = self._od_cache.derived.get("mode")
        if mode is None:
            mode = self._od_cache.derived["mode"] = self._od(cia402.MODES_OF_OPERATION)
        return mode

    def _quick_stop_deceleration(self) -> float:
        """0x6085 in rad/s^2 at the arm (at least 1)."""
        derived = self._od_cache.derived
        value = derived.get("deceleration")
        if value is None:
            value = derived["deceleration"] = max(self._od(cia402.QUICK_STOP_DECELERATION) / self._counts_per_rad, 1.0)
        return value

    def statusword(self) -> int:
        extra = 0
        mode = self.mode
        if self.state == State.OPERATION_ENABLED and (mode == cia402.MODE_CSP or mode == cia402.MODE_IP):
            if mode == cia402.MODE_CSP:
                extra |= cia402.SW_FOLLOWS_COMMAND
            elif self.ip_active:
                extra |= cia402.SW_IP_ACTIVE  # the same bit 12, its meaning in mode 7
            if abs(self.segment_end - self.q) < 1e-3 and abs(self.qd) < 1e-2:
                extra |= cia402.SW_TARGET_REACHED
            window = self._od(cia402.FOLLOWING_ERROR_WINDOW)
            if window != 0xFFFFFFFF and abs(self.reference - self.q) * self._counts_per_rad > window:
                extra |= cia402.SW_FOLLOWING_ERROR
        if self.error_register:
            extra |= cia402.SW_WARNING if self.state != State.FAULT else 0
        return cia402.encode_statusword(self.state, extra=extra)

    def _counts(self, q: float) -> int:
        return int(round(self._zero + self._direction * q * self._counts_per_rad))

    def actual_values(self) -> dict[int, int]:
        # Plain float arithmetic (this runs for every drive at every SYNC); same as units.JointScaling.
        permille = round(1000.0 * self._direction * self.torque / self._torque_scale)
        return {
            cia402.STATUSWORD: self.statusword(),
            cia402.POSITION_ACTUAL: self._counts(self.q),
            cia402.VELOCITY_ACTUAL: int(round(self._direction * self.qd * self._counts_per_rad)),
            cia402.TORQUE_ACTUAL: max(-32768, min(32767, permille)),
            cia402.MODES_OF_OPERATION_DISPLAY: self.mode,
            cia402.CONTROLWORD: self.controlword,
            cia402.TARGET_POSITION: self._counts(self.segment_end),
            cia402.TORQUE_OFFSET: self.torque_offset,
            DIGITAL_OUTPUTS: self.outputs,
        }

    @property
    def physical_outputs(self) -> int:
        """The outputs as the terminals have them: 0x60FE:01 where the bit mask 0x60FE:02 enables it."""
        return self.outputs & self._od(DIGITAL_OUTPUTS, BIT_MASK_SUB)

    def _set_outputs(self, value: int, now: float) -> None:
        before = self.physical_outputs
        self.outputs = value
        if self.physical_outputs != before:
            self.output_log.append((now, self.physical_outputs))

    def _on_sdo_read(self, index, subindex, od):
        if index == DIGITAL_OUTPUTS:
            return self.outputs if subindex == PHYSICAL_OUTPUTS_SUB else None
        if index in MAPPABLE:
            return self.actual_values()[index]
        if index == 0x1001:
            return self.error_register
        if index == cia402.INTERPOLATION_DATA_CONFIGURATION:
            return self.ip_buffer.read(subindex)
        return None

    def _on_sdo_write(self, index, subindex, od, data):
        value = od.decode_raw(data)
        if index == cia402.CONTROLWORD:
            self.apply_controlword(value)
            return
        elif index == DIGITAL_OUTPUTS and subindex == PHYSICAL_OUTPUTS_SUB:
            self._set_outputs(value, time.monotonic())  # an SDO write acts at once
            return
        elif index == DIGITAL_OUTPUTS and subindex == BIT_MASK_SUB:
            before = self.physical_outputs
            self._od_cache[(index, subindex)] = value
            if self.physical_outputs != before:
                self.output_log.append((time.monotonic(), self.physical_outputs))
        elif index == cia402.MODES_OF_OPERATION:
            if value not in OPERATING_MODES:
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # only CSP and interpolated position are simulated
        elif index == cia402.INTERPOLATION_DATA_CONFIGURATION:
            if not self.ip_buffer.check_write(subindex, value):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif index == cia402.INTERPOLATION_SUB_MODE:
            if value != 0:
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # linear only
        elif index == cia402.INTERPOLATION_DATA_RECORD and subindex == 1:
            self._push_record(value)
        elif 0x1600 <= index < 0x1600 + N_PDO or 0x1A00 <= index < 0x1A00 + N_PDO:
            if subindex == 0:
                check_mapping(self.local, index, value)
        elif index == cia402.INTERPOLATION_PERIOD and subindex == 1 and value == 0:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif index == connection.CONSUMER_HEARTBEAT_TIME:
            self.master_watch.reset()
        self._od_cache[(index, subindex)] = value  # accepted: canopen stores it right after this

    def _build_pdo_layouts(self) -> None:
        self.rpdo_layouts, self.tpdo_layouts = {}, []
        for k in range(N_PDO):
            rpdo = pdo_layout(self.local, 0x1400 + k, 0x1600 + k)
            if rpdo is not None:
                self.rpdo_layouts[rpdo.cob_id] = rpdo
            tpdo = pdo_layout(self.local, 0x1800 + k, 0x1A00 + k)
            if tpdo is not None and tpdo.entries:
                self.tpdo_layouts.append(tpdo)

    # -- NMT ----------------------------------------------------------------------------------
    def on_nmt(self, command: int, send: Callable[[int, bytes], None]) -> None:
        if command == NMT_START:
            self._build_pdo_layouts()
            self.nmt_state = NMT_OPERATIONAL
        elif command == NMT_STOP:
            self.nmt_state = NMT_STOPPED
        elif command == NMT_ENTER_PRE_OPERATIONAL:
            self.nmt_state = NMT_PRE_OPERATIONAL
        elif command in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
            self.boot(send, reset_application=command == NMT_RESET_NODE)

    def boot(self, send: Callable[[int, bytes], None], reset_application: bool = False) -> None:
        """Power-on / reset: communication objects back to defaults, boot-up message, PRE-OPERATIONAL."""
        for index in list(self.local.data_store):
            if 0x1000 <= index < 0x2000 or reset_application:
                del self.local.data_store[index]
        self._od_cache.clear()
        self.master_watch.reset()
        self.rpdo_layouts, self.tpdo_layouts = {}, []
        self.pending_target = None
        self.pending_outputs = None
        if reset_application:
            self.outputs = 0  # the application's objects back to their defaults (bit mask too)
            self.ip_buffer.reset()
        if reset_application or self.state == State.NOT_READY_TO_SWITCH_ON:
            self.state = State.SWITCH_ON_DISABLED  # self-test passed (transition 1)
            self.error_register = 0
        self.nmt_state = NMT_PRE_OPERATIONAL
        send(0x700 + self.node_id, bytes([NMT_BOOTUP]))
        self.next_heartbeat = time.monotonic()
        self.sync_grid = None

    # -- state machine ------------------------------------------------------------------------
    def apply_controlword(self, controlword: int) -> None:
        previous_state = self.state
        # The same word again in a state it leaves alone (every SYNC while streaming): nothing to decode.
        if (previous_state, controlword, self.controlword) != self._steady_controlword:
            self.state = cia402.next_state(previous_state, controlword, self.controlword)
            if self.state == previous_state:
                self._steady_controlword = (previous_state, controlword, controlword)
        self.controlword = controlword
        if self.state == State.OPERATION_ENABLED and previous_state != State.OPERATION_ENABLED:
            # Enabling: hold where the arm is, whatever target was sent while disabled.
            self.reference = self.segment_start = self.segment_end = self.q
            self.segment_velocity = self.planned_velocity = self.segment_acceleration = 0.0
            self.segment_jerk = self.acceleration_peak = 0.0
            self.slot_time = None
            self.pending_target = None
        if self.state == State.QUICK_STOP_ACTIVE and previous_state != State.QUICK_STOP_ACTIVE:
            self.quick_stop_velocity = self.qd
        active = (self.state == State.OPERATION_ENABLED and bool(controlword & cia402.CW_ENABLE_IP)
                  and self.mode == cia402.MODE_IP)
        if active != self.ip_active:
            self._set_ip_active(active)
        if previous_state == State.FAULT and self.state == State.SWITCH_ON_DISABLED:
            self.error_register = 0

    def _set_ip_active(self, active: bool) -> None:
        """Interpolation starts from an empty buffer and the reference where it stands; when it stops (a
        quick stop, halt, fault, disable, bit 4 cleared) the records left are dropped: they belonged to
        a motion that is over, and a restart must not play them."""
        self.ip_active = active
        self.ip_buffer.clear()
        self.slot_time = None
        self._slots_without_record = self._records_owed = 0
        self.segment_end = self.segment_start = self.reference
        self.segment_velocity = self.planned_velocity = self.segment_acceleration = 0.0
        self.segment_jerk = self.acceleration_peak = 0.0
        self.segment_elapsed = 0.0

    def _push_record(self, counts: int, arrived: float | None = None) -> None:
        """A record (0x60C1:01, with the torque offset of the same RPDO if 0x60C4:05 says so) into the
        input buffer, stamped with its arrival on the drive's clock. While ip mode is inactive records are
        not kept (interpolation starts from an empty buffer; the master streams while enabling too).
        arrived: when it came on the bus, if handled later (the drives' own thread); None: now."""
        if not self.ip_active:
            return
        while self._records_owed and len(self.ip_buffer) >= self.ip_buffer.actual_size:
            self._records_owed -= 1  # a full buffer after an underrun: its oldest record is a slot's past
            self.ip_buffer.late += 1
            self.ip_buffer.pop()
        when = -math.inf if self.lockstep else (self.clock() if arrived is None else arrived)
        self.ip_buffer.push(when, counts, self.pending_torque_offset)

    def inject_fault(self, code: int, send: Callable[[int, bytes], None]) -> None:
        """A drive fault: fault reaction (power stage off, brake), FAULT, EMCY with `code`."""
        self.state = State.FAULT_REACTION_ACTIVE
        self._brake()
        self.state = State.FAULT
        if self.ip_active:
            self._set_ip_active(False)
        self.error_register |= 0x01 | (0x02 if (code >> 12) == 0x2 else 0) | (0x10 if (code >> 12) == 0x8 else 0)
        self.last_emcy_code = code
        send(0x80 + self.node_id, emcy.encode(code, self.error_register))

    def _brake(self) -> None:
        self.segment_velocity = self.planned_velocity = self.segment_acceleration = 0.0
        self.segment_jerk = self.acceleration_peak = 0.0
        self.qd = 0.0
        self.torque = 0.0
        self.reference = self.segment_start = self.segment_end = self.q

    # -- cyclic ---------------------------------------------------------------------------------
    def on_rpdo(self, cob_id: int, data: bytes, arrived: float | None = None) -> bool:
        """Store an RPDO's values (arrived: as _push_record); False if its length does not match the mapping."""
        layout = self.rpdo_layouts.get(cob_id)
        if layout is None or self.nmt_state != NMT_OPERATIONAL:
            return False
        if len(data) != layout.size:
            return False
        record = None
        for (index, _), value in zip(layout.entries, layout.codec.unpack(data)):
            if index == cia402.CONTROLWORD:
                self.apply_controlword(value)
            elif index == cia402.TARGET_POSITION:
                self.pending_target = value  # counts
            elif index == cia402.TORQUE_OFFSET:
                self.pending_torque_offset = value
            elif index == DIGITAL_OUTPUTS:
                self.pending_outputs = value  # synchronous: the outputs switch at the next SYNC
            elif index == cia402.INTERPOLATION_DATA_RECORD:
                record = value
        if record is not None:
            self._push_record(record, arrived)  # after the whole RPDO: its torque offset goes with the record
        self.rpdo_count += 1
        return True

    def on_heartbeat(self, producer: int, now: float, send: Callable[[int, bytes], None]) -> None:
        """Another node's heartbeat (the master's: consumed per 0x1016, sim_drive_connection.py)."""
        connection.on_heartbeat(self, producer, now, send)

    def supervise(self, now: float, send: Callable[[int, bytes], None]) -> None:
        """The drive's timers at `now` without a SYNC (the heartbeat consumer and its reaction)."""
        if self.nmt_state != NMT_BOOTUP:
            connection.supervise(self, now, send)

    def advance_physics(self, now: float, boundary: float | None = None, adjustment: float = 0.0) -> None:
        """Off lock-step: the drive's loop on its own clock up to `now` (whole steps; in interpolated
        position mode with the records of the slots passed, see _run_buffered)."""
        period = self.interpolation_period
        if self.ip_active:
            self._run_buffered(now, period, now if boundary is None else boundary, adjustment)
            return
        h = 1.0 / INTERNAL_RATE_HZ
        if self.physics_time is None or now - self.physics_time > MAX_CATCH_UP_S:
            self.physics_time = now - (period if self.physics_time is None else MAX_CATCH_UP_S)
        # (a SYNC on a step: that step); a gap in chunks of a period, so an arm at rest holds at no cost
        steps = max(0, int((now - self.physics_time) * INTERNAL_RATE_HZ + 1e-6))
        chunk = max(1, round(period * INTERNAL_RATE_HZ))
        while steps > 0:
            n = min(steps, chunk) if steps > 2 * chunk else steps
            self._integrate(n * h, period, n)
            self.physics_time += n * h
            steps -= n

    def on_sync(self, now: float, send: Callable[[int, bytes], None]) -> None:
        if self.nmt_state == NMT_BOOTUP:
            self.last_sync_time = now
            return
        connection.supervise(self, now, send)
        period = self.interpolation_period
        buffered = self.ip_active
        if not self.lockstep:
            boundary, adjustment = self._lock_to_sync(now, period)
            self.advance_physics(now, boundary, adjustment)
        elif buffered:
            self._run_buffered(now, period, now, 0.0)
        else:
            self._integrate(period, period)  # the plant advances one period per SYNC, stalls of this process included
        self.last_sync_time = now
        self.sync_count += 1
        if self.nmt_state != NMT_OPERATIONAL:
            # PRE-OPERATIONAL or STOPPED: no PDOs, but the loop runs on (above): without new targets the
            # drive extrapolates and ramps down or holds as in a missed SYNC, never freezes mid-motion.
            connection.end_of_ramp(self)
            return
        # Latch the newest target: it is reached linearly over the next interpolation period.
        # Synchronous RPDO (transmission type 1): its values take effect at this SYNC.
        if not (buffered and self.ip_buffer.carries_torque):
            self.torque_offset = self.pending_torque_offset if self.state == State.OPERATION_ENABLED else 0
        if self.pending_target is not None and self.state == State.OPERATION_ENABLED:
            previous_target = self.segment_end
            self.segment_start = self.reference
            self.segment_end = self._direction * (self.pending_target - self._zero) / self._counts_per_rad
            window = 0.0 if self.lockstep else self.extrapolation_time
            if window <= 0:
                # The planned speed of this segment, plus a gentle correction of where the reference
                # stands (a jittered SYNC leaves it off the previous target), spread over two periods.
                self.segment_velocity = ((self.segment_end - previous_target) + 0.5 * (previous_target - self.reference)) / period
                self.segment_elapsed = 0.0
            else:
                self._latch_extrapolating(previous_target, period, window)
        self.pending_target = None
        if self.pending_outputs is not None:
            self._set_outputs(self.pending_outputs, now)
            self.pending_outputs = None
        connection.end_of_ramp(self)  # quick stop option 2: stopped, then switch on disabled
        if not self.tpdos_frozen:
            values = self.actual_values()
            for layout in self.tpdo_layouts:
                send(layout.cob_id, layout.codec.pack(*[values[index] for index, _ in layout.entries]))

    def _latch_extrapolating(self, previous_target: float, period: float, window: float) -> None:
        """A new target latched by a drive that extrapolates: the SYNC slots since the last target (on the
        drive's clock: a SYNC less than a period late is its slot's, see SLOT_EARLY) tell where the target
        sequence stood by now had it gone on as extrapolated; the new segment runs from there, so a
        master whose stream follows the bus clock through missed periods (its next target is where the
        drive already is) meets no jump, and neither does one that resends the last target.

        The segments run on the drive's own slot grid (its control cycle, locked to SYNC by a slow PLL),
        not from each SYNC's arrival: a SYNC a little late moves the grid by only SLOT_LOCK of its
        lateness, as in a drive synchronised to SYNC."""
        slots = max(1, int(self.segment_elapsed / period + SLOT_EARLY))
        if self.slot_time is None:
            self.slot_time, slots = self.physics_time, 1
        else:
            slot = self.slot_time + slots * period
            self.slot_time = slot + SLOT_LOCK * (self.physics_time - slot)
        self.segment_elapsed = self.physics_time - self.slot_time
        self._begin_segment(previous_target, period, window, slots)

    def _lock_to_sync(self, now: float, period: float) -> tuple[float, float]:
        """The drive's SYNC-locked grid, run from NMT operational on (a real drive's PLL locks before
        interpolation starts): (this SYNC's boundary on the grid, the grid's adjustment by it). A SYNC
        up to SLOT_EARLY of a period before a boundary is that boundary's, one later the boundary
        before's (the master counts a SYNC as missed only a whole period late)."""
        if self.sync_grid is None:
            self.sync_grid, self._sync_phase, self._syncs_acquired = now, now, 0
            return now, 0.0
        if self._syncs_acquired < SYNC_ACQUISITION:
            self._syncs_acquired += 1
            earliest = min(self._sync_phase, now - self._syncs_acquired * period)
            adjustment, self._sync_phase = earliest - self._sync_phase, earliest
            self.sync_grid = earliest + math.floor((now - earliest) / period + 1e-9) * period
            return self.sync_grid, adjustment
        boundary = self.sync_grid + math.floor((now - self.sync_grid) / period + SLOT_EARLY) * period
        offset = now - boundary
        adjustment = (SYNC_LOCK_EARLY if offset < 0 else SYNC_LOCK_LATE) * offset
        self.sync_grid = boundary + adjustment
        return boundary, adjustment

    def _run_buffered(self, now: float, period: float, boundary: float, adjustment: float) -> None:
        """Interpolated position mode: the loop runs up to `now` on the drive's clock, taking the next
        record from the input buffer at each boundary of its slot grid (one per interpolation period,
        whether a SYNC came or not: a SYNC or RPDO that is late or missing costs nothing while the
        buffer holds records). The grid is locked to SYNC (_lock_to_sync; `boundary` is this SYNC's on
        it, `adjustment` what the SYNC moved it by). An empty buffer at a boundary (or a record that arrived
        after it) is an underrun: the reference goes on as extrapolated_speed says (the last records'
        motion for extrapolation_time, then the quick stop deceleration down to rest); the records of
        the slots it passed are dropped when they come (_next_record), so the next one kept is the
        target of the slot it was sent for, as a CSP drive that extrapolates takes it."""
        if self.lockstep:
            self._integrate(period, period)
            self._next_record(math.inf, period)
            return
        h = 1.0 / INTERNAL_RATE_HZ
        if self.physics_time is None or now - self.physics_time > MAX_CATCH_UP_S:
            self.physics_time = now - (period if self.physics_time is None else MAX_CATCH_UP_S)
            self.slot_time = None  # (a clock restarted: the grid with it)
        if self.slot_time is None:
            # interpolation started with the RPDO before this SYNC (its record is there): this SYNC's
            # boundary is the first, as a CSP drive latches that RPDO's target at this SYNC
            self.slot_time = boundary - period
        while self.slot_time + period <= now + 1e-9:
            if not self.ip_buffer and self.segment_elapsed > period and self._holding_at_rest(period):
                self._skip_slots(int((now - self.slot_time) / period + 1e-9) - 1, period)
            boundary = self.slot_time + period
            # (the loop step nearest the boundary: the drive's interpolation starts on one of its ticks)
            steps = max(0, round((boundary - self.physics_time) * INTERNAL_RATE_HZ))
            self._integrate(steps * h, period, steps)
            self.physics_time += steps * h
            self.slot_time = boundary
            self._next_record(boundary, period)
        steps = max(0, int((now - self.physics_time) * INTERNAL_RATE_HZ + 1e-6))
        self._integrate(steps * h, period, steps)
        self.physics_time += steps * h
        self.slot_time += adjustment  # the boundaries ahead move with the grid

    def _holding_at_rest(self, period: float) -> bool:
        """Past a segment's end, its speed reference brought down to rest and the arm settled on it: the
        loop changes nothing until a target comes (over a gap it is not run step by step)."""
        if abs(self.qd) > 1e-5 or self.state != State.OPERATION_ENABLED:
            return False
        window = self.extrapolation_time
        if not (window > 0 or self.ip_active):
            return self.segment_elapsed > period * (1.0 + JITTER_TOLERANCE)
        v_end = self.planned_velocity + self.segment_acceleration * 0.5 * period  # (as _integrate's)
        return self.extrapolated_speed(v_end, self.segment_elapsed - period, window) == 0.0

    def _skip_slots(self, slots: int, period: float) -> None:
        """`slots` slots of a gap passed with the buffer empty and the arm held at rest: counted as the
        slot walk counts them (underruns, records owed), without running the loop through them."""
        if slots <= 0:
            return
        self.underrun_periods += slots
        self._slots_without_record += slots
        self._records_owed += slots
        self.slot_time += slots * period
        self.physics_time = max(self.physics_time, self.slot_time)
        self.segment_elapsed += slots * period

    def _next_record(self, boundary: float, period: float) -> None:
        record = self.ip_buffer.pop(boundary)
        while record is not None and self._records_owed:
            # The FIFO kept in step with the drive's slot count (as drives that synchronise their FIFO by
            # counting SYNCs): the records of slots that passed without theirs are dropped, so the one
            # taken is the record of this slot.
            self._records_owed -= 1
            self.ip_buffer.late += 1
            record = self.ip_buffer.pop(boundary)
        if record is None:
            self.underrun_periods += 1
            self._slots_without_record += 1
            self._records_owed += 1  # this slot's record, when it comes, is for a slot past: dropped
            return
        _, counts, torque = record
        previous_target = self.segment_end
        self.segment_end = self._direction * (counts - self._zero) / self._counts_per_rad
        if torque is not None:
            self.torque_offset = torque
        slots = 1 + self._slots_without_record
        self._slots_without_record = 0
        if self.physics_time is not None and not self.lockstep:
            self.segment_elapsed = self.physics_time - boundary
        else:
            self.segment_elapsed = 0.0
        self._begin_segment(previous_target, period, self.extrapolation_time, slots)

    def _begin_segment(self, previous_target: float, period: float, window: float, slots: int) -> None:
        """The speed reference of the segment to segment_end, `slots` periods after the last target
        (more than one: the periods between were bridged by extrapolated_speed)."""
        v0, a0 = self.planned_velocity, self.segment_acceleration
        expected, v_now = previous_target, v0
        if slots > 1:
            self.extrapolated_periods += slots - 1
            # Where the extrapolation (see extrapolated_speed) took the target sequence by now, and its
            # speed over the last period it bridged: integrated in the loop's steps (rare: after gaps only).
            # (an underrun in interpolated position mode: all of it, ramp-down included; a CSP drive past
            # its window is quick-stopped by the master)
            tau = (slots - 1) * period if self.ip_active else min((slots - 1) * period, window)
            # (the bridge ends at rest: a longer gap adds nothing to it, see extrapolated_speed)
            tau = min(tau, window + abs(self.extrapolated_speed(v0 + 0.5 * a0 * period, window, window))
                      / self._quick_stop_deceleration() + period)
            h = 1.0 / INTERNAL_RATE_HZ
            n = max(1, round(tau / h))
            speeds = [self.extrapolated_speed(v0 + 0.5 * a0 * period, (i + 0.5) * tau / n, window) for i in range(n)]
            expected = previous_target + sum(speeds) * tau / n
            last = max(1, round(period / (tau / n)))
            v_now = sum(speeds[-last:]) / len(speeds[-last:])
        planned = (self.segment_end - expected) / period
        # (the correction: against where the reference should be by now on the new segment)
        self.segment_velocity = planned + 0.5 * (expected + planned * self.segment_elapsed - self.reference) / period
        if slots == 1:
            speed = planned  # (the difference of two targets one period apart)
            acceleration = (planned - v_now) / period
            self.segment_jerk = (acceleration - a0) / period
        else:
            # The targets' motion over bridged periods from the targets alone, never from where the
            # extrapolation took the reference: the reference's miss (the new target minus `expected`) is
            # corrected by this segment's speed above, but taken as the targets' speed it would be
            # extrapolated over the next gap, its miss larger again: held targets (a stream paused over
            # missed periods) with SYNCs coming late again and again grew a one-count step into radians.
            # Their mean speed over the gap (at its middle) and the last segment's (half a period
            # before it) give the acceleration, and the speed at the new segment's middle; the jerk
            # over the gap is not known.
            mean = (self.segment_end - previous_target) / (slots * period)
            acceleration = (mean - v0) / (0.5 * (slots + 1) * period)
            speed = mean + acceleration * 0.5 * (slots - 1) * period
            self.segment_jerk = 0.0
        self.segment_acceleration = acceleration
        self.acceleration_peak = max(abs(acceleration), ACCELERATION_PEAK_DECAY * self.acceleration_peak)
        self.planned_velocity = speed

    def extrapolated_speed(self, v_end: float, tau: float, window: float) -> float:
        """The speed reference tau s past the segment's end (speed v_end there) while no SYNC comes: the
        last targets' acceleration goes on changing at their last jerk, within the largest acceleration
        they had of late (the plan is jerk-limited; beyond what it did, nothing is guessed), through rest
        if it goes there (a joint of the Par4 reverses mid-motion; at the end of a move the same error is
        small: it ends at rest, at small acceleration); after `window` it ramps down to rest on the quick
        stop deceleration."""
        a0, jerk, peak = self.segment_acceleration, self.segment_jerk, self.acceleration_peak
        t = min(tau, window)
        if jerk != 0.0:
            bound = math.copysign(peak, jerk)
            reach = (bound - a0) / jerk  # when the acceleration meets the bound
            if reach < 0.0:
                reach = 0.0
            if t <= reach:
                speed = v_end + a0 * t + 0.5 * jerk * t * t
            else:
                speed = v_end + a0 * reach + 0.5 * jerk * reach * reach + bound * (t - reach)
        else:
            speed = v_end + a0 * t
        if tau > window:
            deceleration = self._quick_stop_deceleration()
            speed = math.copysign(max(abs(speed) - deceleration * (tau - window), 0.0), speed)
        return speed

    def _integrate(self, dt: float, period: float, steps: int | None = None) -> None:
        """dt of physics: `steps` loop steps of 1 / INTERNAL_RATE_HZ (the drive's own clock), or in
        lock-step dt split into whole steps."""
        if self.state not in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE):
            self._brake()
            return
        if self.segment_elapsed > period and steps and not self.lockstep and self._holding_at_rest(period):
            self.segment_elapsed += steps / INTERNAL_RATE_HZ  # (a gap: the loop holds the arm where it rests)
            return
        m = self.motor
        if steps is None:
            steps = max(1, round(dt * INTERNAL_RATE_HZ))
            h = dt / steps
        else:
            h = 1.0 / INTERNAL_RATE_HZ
        kp, kd, inertia, limit = m.stiffness, m.damping_gain, m.inertia, m.torque_limit
        gravity, friction = m.gravity_torque, m.viscous_friction
        feedforward = self._direction * self.torque_offset * self._torque_scale / 1000.0
        deceleration = self._quick_stop_deceleration()
        # Locals only inside the loop: it runs steps x drives times per SYNC.
        q, qd, torque, reference = self.q, self.qd, self.torque, self.reference
        quick_stop = self.state in connection.RAMPING  # (the fault reaction brakes on the same ramp)
        elapsed, segment_velocity, v = self.segment_elapsed, self.segment_velocity, self.quick_stop_velocity
        window = 0.0 if self.lockstep else self.extrapolation_time
        second_order = window > 0 or self.ip_active  # the speed reference (see below)
        horizon = period * (1.0 + JITTER_TOLERANCE) if not second_order else period
        planned, acceleration = self.planned_velocity, self.segment_acceleration
        # With extrapolation the speed reference is second order: segment_velocity + acceleration (elapsed -
        # period / 2), continuous from segment to segment (a segment's speed is the targets' half a period
        # back), extrapolated past the segment's end for a missed SYNC from v_end, the targets' speed there:
        # the segment's correction of the reference (segment_velocity - planned) ends with the segment, the
        # next target's segment corrects what is left. Carried on over a gap of n periods it would move
        # the reference by about n / 2 times the offset it corrects: SYNCs late by 5 periods or more again
        # and again would grow any offset without bound.
        v_end = planned + acceleration * 0.5 * period
        cos = math.cos
        samples = self.samples
        t = self.physics_time if self.physics_time is not None else 0.0
        every, count = self.sample_every, self.sample_count
        for _ in range(steps):
            if quick_stop:
                # The drive's own stop ramp; the master's targets are ignored.
                dv = math.copysign(min(abs(v), deceleration * h), v)
                velocity_reference, ff, step = v, 0.0, (v - dv / 2) * h
                v -= dv
            else:
                # The segment's speed; a SYNC that comes late: extrapolated (see the module docstring),
                # or without extrapolation bridged for up to half a period, after which the drive holds.
                elapsed += h
                if not second_order:
                    # no extrapolation: the segment's speed, then the drive holds
                    velocity_reference = segment_velocity if elapsed <= horizon else 0.0
                elif elapsed <= period:
                    velocity_reference = segment_velocity + acceleration * (elapsed - 0.5 * period)
                else:
                    # Missed SYNC: the last targets' motion goes on, then ramps down (extrapolated_speed).
                    velocity_reference = self.extrapolated_speed(v_end, elapsed - period, window)
                ff, step = feedforward, velocity_reference * h
            # Controller and plant at the same instant, then both advance by h.
            torque = kp * (reference - q) + kd * (velocity_reference - qd) + ff
            torque = min(max(torque, -limit), limit)
            qdd = (torque - friction * qd + gravity * cos(q)) / inertia
            q += (qd + 0.5 * qdd * h) * h
            qd += qdd * h
            reference += step
            if samples is not None:
                t += h
                count += 1
                if count >= every:
                    count = 0
                    samples[0].append(t)
                    samples[1].append(q)
        self.sample_count = count
        self.q, self.qd, self.torque, self.reference = q, qd, torque, reference
        self.quick_stop_velocity = v
        if not quick_stop:
            self.segment_elapsed = elapsed
