"""Simulated CiA 402 servo drives on a python-can bus (the `virtual` interface by default).

One SimulatedDrive per node id, all served by one SimulatedDriveSet (sim_drive_set.py: one bus, one receive thread, one
heartbeat thread), so that four drives cost two Python threads. Each drive has:
- NMT slave (boot-up message, start/stop/pre-operational/reset), heartbeat producer (0x1017);
- an SDO server (canopen.LocalNode) over an object dictionary with the objects the bridge uses
  (sim_drive_od.py);
- PDO mapping read from its object dictionary at NMT start (RPDO 0x1400/0x1600, TPDO 0x1800/0x1A00...);
- the CiA 402 state machine (par4_ros.drives.cia402) in cyclic synchronous position mode, or in
  interpolated position mode (7) with an input buffer (ip_buffer.py; played in sim_drive_loop.py);
- a motor and arm model per joint under a PD position loop at an internal rate of 4 kHz (in lock-step
  one period per SYNC; otherwise on the drive's own clock), interpolating between the SYNCs' targets,
  extrapolating over a missed SYNC and, in interpolated position mode, taking the buffer's records on a
  grid locked to SYNC: sim_drive_loop.py (PositionLoop, a mixin of SimulatedDrive);
- the master's heartbeat consumed (0x1016) and what a drive does when it is lost (EMCY 0x8130, then
  0x6007: fault, disable voltage or quick stop, from where the arm was when the consumer time ran out,
  a frozen bus process included): sim_drive_connection.py. Over a gap the loop runs on (an arm at rest
  holds at no cost); in PRE-OPERATIONAL too (no PDOs: the drive bridges, ramps down and holds);
- RPDO deadline monitoring (the event timer 0x1400+n:05): an RPDO not received in time is EMCY 0x8250
  and the same reaction (sim_drive_connection.py);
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
from .sim_drive_loop import (ACCELERATION_PEAK_DECAY, INTERNAL_RATE_HZ, JITTER_TOLERANCE,  # noqa: F401
                             MAX_CATCH_UP_S, SLOT_EARLY, SLOT_LOCK, SYNC_ACQUISITION, SYNC_LOCK_EARLY,
                             SYNC_LOCK_LATE, PositionLoop)
from .units import JointScaling
from .virtual_bus import FastVirtualBus, FaultableVirtualBus, _InlineReceiver  # noqa: F401 (public names)

NMT_BOOTUP, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
NMT_STATE_NAMES = {NMT_BOOTUP: "BOOTUP", NMT_STOPPED: "STOPPED", NMT_OPERATIONAL: "OPERATIONAL",
                   NMT_PRE_OPERATIONAL: "PRE-OPERATIONAL"}
NMT_START, NMT_STOP, NMT_ENTER_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x01, 0x02, 0x80, 0x81, 0x82
SYNC_COB_ID = 0x080
HEARTBEAT_WAKE = 0.01  # s: the longest the heartbeat thread sleeps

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


class SimulatedDrive(PositionLoop):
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
        self.rpdo_watch = connection.RpdoDeadlines()  # the RPDOs' event timers (0x1400+n:05)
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
            connection.monitors_reset(self, None)
        self._od_cache[(index, subindex)] = value  # accepted: canopen stores it right after this

    def _build_pdo_layouts(self) -> None:
        self.rpdo_layouts, self.tpdo_layouts = {}, []
        self.rpdo_watch.reset()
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
            connection.monitors_reset(self, send)  # (the RPDO deadlines start again)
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
        self.rpdo_watch.reset()
        connection.monitors_reset(self, None)  # a communication reset clears their error (no EMCY: booting)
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

    def rpdo_arriving(self, cob_id: int, now: float, send: Callable[[int, bytes], None]) -> None:
        """An RPDO at bus time `now`, before on_rpdo takes it: a deadline it comes after (sim_drive_connection)."""
        connection.before_rpdo(self, cob_id, now, send)

    def rpdo_received(self, cob_id: int, now: float, send: Callable[[int, bytes], None]) -> None:
        """An RPDO taken (on_rpdo) at bus time `now`: its deadline starts again (sim_drive_connection)."""
        connection.on_rpdo(self, cob_id, now, send)

    def supervise(self, now: float, send: Callable[[int, bytes], None]) -> None:
        """The drive's timers at `now` without a SYNC (heartbeat consumer, RPDO deadlines, their reaction)."""
        if self.nmt_state != NMT_BOOTUP:
            connection.supervise(self, now, send)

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
