"""Boot and configuration of the drives: NMT reset, boot-up, SDO configuration, NMT start.

A mixin of DriveMaster (par4_ros.drives.master), which owns the state it uses.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Optional

import can

from ..config import ConfigError
from . import cia402, ip_buffer
from .buffered_stream import BUFFER_MARGIN
from .drive_setup import NotInEds
from .gripper import BIT_MASK_SUB, DIGITAL_OUTPUTS, PHYSICAL_OUTPUTS_SUB, RPDO_COB_BASE, RPDO_NUMBER
from .sdo import SdoError
from .status import BootError, DriveStatus, Mode

NMT_START, NMT_STOP, NMT_RESET_COMMUNICATION = 0x01, 0x02, 0x82
PDO_COUNT = 4  # RPDOs and TPDOs a CiA 402 drive has at least; the bridge uses RPDO1, TPDO1 and TPDO2
TPDO_NO_RTR = 0x40000000  # COB-ID bit 30: no remote request (drives without RTR refuse bit 30 = 0)
PDO_INVALID = 0x80000000  # COB-ID bit 31
RPDO_MAPPING = ((cia402.CONTROLWORD, 16), (cia402.TARGET_POSITION, 32), (cia402.TORQUE_OFFSET, 16))
# ip_buffered: the same frame with the interpolation data record's x1 (0x60C1:01) for the target
RPDO_RECORD_MAPPING = ((cia402.CONTROLWORD, 16), (cia402.INTERPOLATION_DATA_RECORD, 32, 1), (cia402.TORQUE_OFFSET, 16))
TPDO_MAPPINGS = (((cia402.STATUSWORD, 16), (cia402.POSITION_ACTUAL, 32), (cia402.TORQUE_ACTUAL, 16)),
                 ((cia402.VELOCITY_ACTUAL, 32), (cia402.MODES_OF_OPERATION_DISPLAY, 8)))


def _interpolation_period_code(period: float) -> Optional[tuple[int, int]]:
    """0x60C2 (value, exponent) with value * 10^exponent = period."""
    for exponent in range(-3, -7, -1):
        value = period / 10.0 ** exponent
        if abs(value - round(value)) < 1e-6 and 1 <= round(value) <= 255:
            return int(round(value)), exponent
    return None


class BootMixin:
    """DriveMaster's boot and configuration."""

    # -- NMT ---------------------------------------------------------------------------------------
    def _nmt(self, command: int, drives=None) -> None:
        """An NMT command to each of our drives (addressed), or to all nodes with nmt_broadcast."""
        if self.config.nmt_broadcast:
            self._send(0x000, bytes([command, 0]))
            return
        for drive in drives if drives is not None else self.drives:
            self._send(0x000, bytes([command, drive.node_id]))

    def boot(self) -> None:
        """NMT reset communication, wait for every boot-up, configure by SDO, NMT start, start SYNC.

        Raises BootError naming the drives that did not answer or could not be configured; the
        master stays usable (boot() may be called again)."""
        if self._rx_thread is None:
            self.open()
        self.stop_sync()
        with self.lock:
            self.booted = False
            for drive in self.drives:
                drive.booted = drive.configured = False
                drive.last_heartbeat = None
                drive.tpdo_tick = -1
        try:
            self._nmt(NMT_RESET_COMMUNICATION)
        except can.CanError as error:
            self._boot_failed(f"cannot send NMT reset communication: {error}")
        self._wait_boot_up(self.drives)
        self._configure_all(self.drives)
        self._start_drives(self.drives)
        with self.lock:
            self.booted = True
            self._boot_time = self.clock()
            self._boot_tick = self._tick
            self.boot_error = ""
            self.mode = Mode.DISABLED
            self.stop_count += 1
            self.faults = []
            self._event("boot complete: drives " + ", ".join(str(d.node_id) for d in self.drives) + " operational")
        self.start_sync()

    def _wait_boot_up(self, drives) -> None:
        deadline = self.clock() + self.config.boot_timeout
        while self.clock() < deadline and not all(d.booted for d in drives):
            time.sleep(0.002)
        missing = [d.node_id for d in drives if not d.booted]
        if missing:
            self._boot_failed(f"no boot-up from drive node id(s) {missing} within {self.config.boot_timeout} s")

    def _configure_all(self, drives) -> None:
        """Configure the drives side by side (one SDO channel each: the bus carries their transfers
        interleaved), so boot takes one drive's configuration time, not four."""
        failures: dict[int, str] = {}

        def configure(drive):
            try:
                self._configure(drive)
            except (SdoError, BootError, ConfigError, can.CanError) as error:
                failures[drive.node_id] = f"configuring drive node id {drive.node_id} ({drive.joint_name}) failed: {error}"
                return
            with self.lock:
                drive.configured = True
                drive.rebooted = False

        threads = [threading.Thread(target=configure, args=(drive,), name=f"can-configure-{drive.node_id}", daemon=True)
                   for drive in drives]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        if failures:
            self._boot_failed("; ".join(failures[node] for node in sorted(failures)))

    def _start_drives(self, drives) -> None:
        with self.lock:
            for drive in drives:
                drive.nmt_state = "PRE-OPERATIONAL"
        try:
            self._nmt(NMT_START, drives)
        except can.CanError as error:
            self._boot_failed(f"cannot send NMT start: {error}")
        # Operational once each drive's heartbeat says so (this also proves its heartbeat producer).
        deadline = self.clock() + self.config.boot_timeout
        while self.clock() < deadline and not all(d.nmt_state == "OPERATIONAL" for d in drives):
            time.sleep(0.002)
        silent = [d.node_id for d in drives if d.nmt_state != "OPERATIONAL"]
        if silent:
            self._boot_failed(f"drive node id(s) {silent} not OPERATIONAL (no heartbeat) within "
                              f"{self.config.boot_timeout} s of NMT start")

    def reconfigure_rebooted(self) -> tuple[bool, str]:
        """Configure and start again the drives that sent a boot-up after their configuration (a power
        cycle or watchdog reset leaves a drive PRE-OPERATIONAL with its defaults)."""
        rebooted = [d for d in self.drives if d.rebooted or not d.configured]
        # Configured drives that left OPERATIONAL by themselves (a communication error: the master's
        # heartbeat or the RPDOs were missing) keep their configuration: NMT start is enough.
        stopped = [d for d in self.drives if d not in rebooted and d.nmt_state != "OPERATIONAL"]
        if stopped:
            try:
                self._start_drives(stopped)
            except BootError as error:
                return False, f"restarting drive(s) {', '.join(str(d.node_id) for d in stopped)} failed: {error}"
            self._event("drive(s) " + ", ".join(str(d.node_id) for d in stopped) + " started again (NMT start)")
        if not rebooted:
            # (a note when drives were started again: reset_fault then resets, it is no "no fault" call)
            return True, ("drive(s) " + ", ".join(str(d.node_id) for d in stopped) + " started again (NMT start)"
                          if stopped else "")
        names = ", ".join(str(d.node_id) for d in rebooted)
        try:
            self._wait_boot_up(rebooted)
            self._configure_all(rebooted)
            self._start_drives(rebooted)
        except BootError as error:
            return False, f"re-configuring rebooted drive(s) {names} failed: {error}"
        # Their TPDOs answer the SYNCs from now on: wait for the first before judging the causes.
        tick = self._tick
        deadline = self.clock() + self.config.boot_timeout
        while self.clock() < deadline and not all(d.tpdo_tick > tick for d in rebooted):
            time.sleep(0.002)
        with self.lock:
            self._reset_grace_until = self.clock() + max(10 * self.config.sync_period, 2 * self.config.heartbeat_timeout)
            self._event(f"rebooted drive(s) {names} configured again and operational")
        return True, f"drive(s) {names} re-configured"

    def _boot_failed(self, message: str):
        with self.lock:
            self.boot_error = message
            self._event(message)
        raise BootError(message)

    # -- configuration -----------------------------------------------------------------------------
    def _configure(self, drive: DriveStatus) -> None:
        """Every SDO write of one drive, in the order CiA 301/402 need (see README, can_bridge)."""
        sdo, node = self._sdo[drive.node_id], drive.node_id
        k = self.drives.index(drive)
        setup = self.setups[k]
        config = self.config

        def write(index, sub, fmt, value, optional=False):
            if setup.od is not None:
                try:
                    fmt = setup.check(index, sub, fmt, value)
                except NotInEds:
                    if not optional:
                        raise
                    self._event(f"drive {node}: 0x{index:04X}:{sub:02X} not in its EDS; not used")
                    return False
            try:
                sdo.download(index, sub, fmt, value)
            except SdoError as error:
                if optional and error.object_missing:
                    self._event(f"drive {node}: has no 0x{index:04X}:{sub:02X} ({error.abort_code:#010x}); not used")
                    return False
                raise
            return True

        def read(index, sub, fmt, optional=False):
            try:
                return sdo.upload(index, sub, fmt)
            except SdoError as error:
                if optional and error.object_missing:
                    return None
                raise

        device_type = read(cia402.DEVICE_TYPE, 0, "<I")
        if device_type & 0xFFFF != 402:
            raise BootError(f"device type 0x{device_type:08X} is not a CiA 402 drive")
        if any(setup.identity):
            for sub, (name, wanted) in enumerate(zip(("vendor id", "product code", "revision"), setup.identity), 1):
                if wanted:
                    found = read(0x1018, sub, "<I")
                    if found != wanted:
                        raise BootError(f"identity 0x1018:{sub:02X} ({name}) is 0x{found:08X}, config says 0x{wanted:08X}")
        rated = read(cia402.RATED_TORQUE, 0, "<I") / 1000.0
        expected = float(self.scaling.rated_torque[k])
        if abs(rated - expected) > 0.01 * expected:
            raise BootError(f"motor rated torque 0x6076 is {rated} N.m, config says {expected} N.m")
        # Factor group: the bridge works in encoder increments (position) and increments/s (velocity).
        increments = read(cia402.POSITION_ENCODER_RESOLUTION, 1, "<I", optional=True)
        revolutions = read(cia402.POSITION_ENCODER_RESOLUTION, 2, "<I", optional=True)
        resolution = int(self.scaling.encoder_resolution[k])
        if increments and revolutions and increments != resolution * revolutions:
            raise BootError(f"position encoder resolution 0x608F is {increments} increments per {revolutions} "
                            f"motor revolution(s), config says encoder_resolution {resolution}")
        modes = read(cia402.SUPPORTED_DRIVE_MODES, 0, "<I", optional=True)
        drive.supported_modes = modes
        if modes is not None and not modes & cia402.SUPPORTED_CSP:
            raise BootError(f"the drive does not support cyclic synchronous position mode (0x6502 = 0x{modes:08X}, "
                            f"bit 7 = 0); the bridge needs CSP (mode 8)")
        if self.buffered and modes is not None and not modes & cia402.SUPPORTED_IP:
            raise BootError(f"the drive does not support interpolated position mode (0x6502 = 0x{modes:08X}, "
                            f"bit 6 = 0): set drive_mode: csp")
        value, exponent = _interpolation_period_code(config.sync_period)
        write(cia402.MODES_OF_OPERATION, 0, "<b", self.operating_mode)
        self._confirm_mode(drive, self.operating_mode)
        write(cia402.INTERPOLATION_PERIOD, 1, "<B", value)
        write(cia402.INTERPOLATION_PERIOD, 2, "<b", exponent)
        if self.buffered:
            self._configure_input_buffer(drive, write, read)
        write(cia402.QUICK_STOP_OPTION, 0, "<h", config.quick_stop_option)
        counts_per_rad = float(self.scaling.counts_per_radian[k])
        write(cia402.QUICK_STOP_DECELERATION, 0, "<I", min(int(config.quick_stop_deceleration * counts_per_rad), 2**32 - 1))
        write(cia402.FOLLOWING_ERROR_WINDOW, 0, "<I", min(int(config.following_error_limit * counts_per_rad), 2**32 - 2))
        timeout_ms = math.ceil(config.following_error_periods * config.sync_period * 1000)
        write(cia402.FOLLOWING_ERROR_TIMEOUT, 0, "<H", min(timeout_ms, 0xFFFF), optional=True)
        if config.drive_limits:
            for index, sub, fmt, limit in self.drive_limits(k):
                write(index, sub, fmt, limit, optional=True)
        if self.gripper.enabled and k == self.gripper.joint:
            self._configure_gripper_output(drive, write, read)
        self._configure_pdos(drive, write)
        # Supervision on the drive side (CiA 301): SYNC period and window, RPDO deadline, master heartbeat.
        period_us = round(config.sync_period * 1e6)
        write(0x1006, 0, "<I", period_us, optional=True)
        write(0x1007, 0, "<I", round(0.9 * period_us), optional=True)
        for write_item in setup.sdo_writes:
            write(write_item.index, write_item.subindex, write_item.fmt, write_item.value)
        if config.master_heartbeat_period > 0:
            consumer_ms = max(1, round(config.master_heartbeat_timeout * 1000))
            write(0x1016, 1, "<I", (config.master_node_id << 16) | consumer_ms)
            write(cia402.ABORT_CONNECTION_OPTION, 0, "<h", config.abort_connection_option, optional=True)
        if setup.homing_method:
            self._configure_homing(k, write)
        write(cia402.HEARTBEAT_PRODUCER_TIME, 0, "<H", max(1, round(config.heartbeat_period * 1000)))
        statusword = read(cia402.STATUSWORD, 0, "<H")
        position = read(cia402.POSITION_ACTUAL, 0, "<i")
        with self.lock:
            drive.statusword, drive.state = statusword, cia402.decode_statusword(statusword)
            drive.position_counts = position
            drive.position = self._to_position(k, position)
            drive.sample_time = self.clock()  # the SDO answer just came: measured about now

    def _configure_input_buffer(self, drive: DriveStatus, write, read) -> None:
        """Interpolated position mode's input buffer (0x60C4, see buffered_stream.py): linear
        interpolation, a FIFO deep enough for the lead, records of the position and (with feed-forward)
        the torque offset of their own period, cleared, then access enabled."""
        configuration = cia402.INTERPOLATION_DATA_CONFIGURATION
        depth = self.config.ip_buffer_periods + BUFFER_MARGIN
        maximum = read(configuration, ip_buffer.SUB_MAX_SIZE, "<I")
        if maximum < depth:
            raise BootError(f"interpolation buffer 0x60C4:01 holds {maximum} records, ip_buffer_lead needs {depth}")
        write(cia402.INTERPOLATION_SUB_MODE, 0, "<h", 0)
        write(configuration, ip_buffer.SUB_ACTUAL_SIZE, "<I", depth)
        write(configuration, ip_buffer.SUB_ORGANISATION, "<B", ip_buffer.FIFO)
        record = ip_buffer.RECORD_POSITION if self.config.feedforward == "none" else ip_buffer.RECORD_POSITION_TORQUE
        try:
            write(configuration, ip_buffer.SUB_RECORD_SIZE, "<B", record)
        except SdoError as error:
            raise BootError(f"0x60C4:05 = {record} (a record of position and torque offset) refused ({error}): "
                            f"set feedforward: none for records of the position only") from None
        write(configuration, ip_buffer.SUB_CLEAR, "<B", 0)
        write(configuration, ip_buffer.SUB_CLEAR, "<B", 1)

    def _configure_gripper_output(self, drive: DriveStatus, write, read) -> None:
        """The gripper's drive: 0x60FE must exist; its bit enabled in the bit mask 0x60FE:02 (if
        write_mask; the other bits as the drive has them); the output's present state taken from
        0x60FE:01, so the bridge goes on with what the drive shows (never switches it by itself)."""
        gripper = self.gripper
        where = f"gripper_output.joint {gripper.joint}"
        try:
            outputs = read(DIGITAL_OUTPUTS, PHYSICAL_OUTPUTS_SUB, "<I")
        except SdoError as error:
            raise BootError(f"{where}: the drive has no digital outputs 0x60FE:01 ({error})") from None
        if gripper.write_mask:
            try:
                mask = read(DIGITAL_OUTPUTS, BIT_MASK_SUB, "<I")
            except SdoError as error:
                raise BootError(f"{where}: the drive has no bit mask 0x60FE:02 ({error}); set "
                                f"gripper_output.write_mask false if its outputs need none") from None
            if not mask & gripper.mask:
                write(DIGITAL_OUTPUTS, BIT_MASK_SUB, "<I", mask | gripper.mask)
        with self.lock:
            self._output_base = outputs & ~gripper.mask
            self.outputs.take_state(bool(outputs & gripper.mask))
            self._event(f"gripper output: drive {drive.node_id} 0x60FE:01 bit {gripper.bit} is "
                        f"{'on' if outputs & gripper.mask else 'off'}")

    def _configure_pdos(self, drive: DriveStatus, write) -> None:
        """RPDO1 and TPDO1/2 (CiA 301 procedure: invalid, transmission type, mapping, valid), RPDO2 with
        0x60FE:01 on the gripper's drive; every other PDO disabled. TPDO COB-IDs with bit 30 set (no RTR)."""
        node, config = drive.node_id, self.config
        rpdos = ((0x1400, 0x1600, 0x200, RPDO_RECORD_MAPPING if self.buffered else RPDO_MAPPING, 0),)
        gripper_drive = self.gripper.enabled and self.drives.index(drive) == self.gripper.joint
        if gripper_drive:
            rpdos += ((0x1400 + RPDO_NUMBER, 0x1600 + RPDO_NUMBER, RPDO_COB_BASE,
                       ((DIGITAL_OUTPUTS, 32, PHYSICAL_OUTPUTS_SUB),), 0),)
        used = rpdos + tuple(
            (0x1800 + n, 0x1A00 + n, 0x180 + 0x100 * n, mapping, TPDO_NO_RTR) for n, mapping in enumerate(TPDO_MAPPINGS))
        for comm, mapping, base, entries, flags in used:
            write(comm, 1, "<I", PDO_INVALID | flags | (base + node))
            write(comm, 2, "<B", 1)
            write(mapping, 0, "<B", 0)
            for sub, (index, bits, *object_sub) in enumerate(entries, start=1):
                write(mapping, sub, "<I", (index << 16) | ((object_sub[0] if object_sub else 0) << 8) | bits)
            write(mapping, 0, "<B", len(entries))
            if comm == 0x1400 and config.rpdo_timeout > 0:
                write(comm, 5, "<H", max(1, round(config.rpdo_timeout * 1000)), optional=True)
            write(comm, 1, "<I", flags | (base + node))
        for n in range(1, PDO_COUNT):
            if gripper_drive and n == RPDO_NUMBER:
                continue
            write(0x1400 + n, 1, "<I", PDO_INVALID | (0x200 + 0x100 * n + node), optional=True)
        for n in range(len(TPDO_MAPPINGS), PDO_COUNT):
            write(0x1800 + n, 1, "<I", PDO_INVALID | TPDO_NO_RTR | (0x180 + 0x100 * n + node), optional=True)

    def _confirm_mode(self, drive: DriveStatus, mode: int) -> None:
        """Wait (mode_switch_timeout) for 0x6061 to show `mode`; BootError naming what it shows."""
        deadline = self.clock() + self.config.mode_switch_timeout
        while True:
            shown = self._sdo[drive.node_id].upload(cia402.MODES_OF_OPERATION_DISPLAY, 0, "<b")
            with self.lock:
                drive.mode_display = shown
            if shown == mode:
                return
            if self.clock() >= deadline:
                raise BootError(f"modes of operation display 0x6061 shows {shown}, not {mode} "
                                f"({cia402.MODE_NAMES.get(mode, mode)}), {self.config.mode_switch_timeout} s after "
                                f"writing 0x6060 = {mode}")
            time.sleep(0.005)

    def drive_limits(self, k: int) -> list[tuple[int, int, str, int]]:
        """(index, sub, format, value) of the limits a drive protects itself with, from our config:
        software position limits 0x607D (joint limits plus drive_limit_margin), max motor speed 0x6080
        (rpm: the bridge's own step limit max_step_per_period per sync_period), max torque 0x6072
        (per mille of rated torque: the joint's torque limit)."""
        scaling, limits, config = self.scaling, self.limits, self.config
        margin = config.drive_limit_margin
        n = len(self.drives)
        ends = (scaling.position_to_counts([limits.position_min - margin] * n)[k],
                scaling.position_to_counts([limits.position_max + margin] * n)[k])
        low, high = sorted(int(end) for end in ends)
        speed = config.max_step_per_period / config.sync_period  # rad/s at the arm
        rpm = math.ceil(speed * float(scaling.gear_ratio[k]) * 60.0 / (2 * math.pi))
        torque = float(self.torque_limits[k]) / float(scaling.gear_ratio[k] * scaling.rated_torque[k])
        permille = min(0xFFFF, math.ceil(torque * 1000.0))
        return [(cia402.SOFTWARE_POSITION_LIMIT, 1, "<i", low), (cia402.SOFTWARE_POSITION_LIMIT, 2, "<i", high),
                (cia402.MAX_MOTOR_SPEED, 0, "<I", rpm), (cia402.MAX_TORQUE, 0, "<H", permille)]
