"""DriveMaster against strict CiA 402 drives written from the standards (test/strict_cia402.py):
the drive itself, boot, enable, streaming, the five defects of issue 13, drive-side limits and
supervision, homing, calibration, EDS checks, bus health and the CAN trace."""
import struct
import time

import can
import numpy as np
import pytest
from drives_fixtures import MODEL, quintic_move, strict_bridge, wait_until
from strict_cia402 import (ABORT_CANNOT_MAP, ABORT_LENGTH, ABORT_NO_OBJECT, ABORT_READ_ONLY, ABORT_TOO_HIGH,
                           ABORT_UNSUPPORTED, ABORT_VALUE, ENABLED, FAULT, OPERATIONAL, PRE_OPERATIONAL, QUICK_STOP,
                           READY, SWITCH_ON_DISABLED, SWITCHED_ON, StrictDrive)

from par4_ros.codes import Code
from par4_ros.drives import loopback
from par4_ros.drives.boot import _interpolation_period_code
from par4_ros.drives.cia402 import State
from par4_ros.drives.master import BootError
from par4_ros.drives.sdo import SdoChannel, SdoError


# -- the strict drive itself, against the standard's rules -----------------------------------------
class Wire:
    """Frames a lone StrictDrive sends, and SDO requests to it."""

    def __init__(self, **options):
        self.frames = []
        self.drive = StrictDrive(5, lambda cob, data: self.frames.append((cob, bytes(data))), **options)

    def sdo(self, command, index, sub, payload=b"\0\0\0\0"):
        self.frames.clear()
        self.drive.handle(can.Message(arbitration_id=0x605, data=struct.pack("<BHB", command, index, sub) + payload,
                                      is_extended_id=False))
        (cob, data), = self.frames
        assert cob == 0x585
        return data

    def write(self, index, sub, fmt, value):
        raw = struct.pack(fmt, value)
        answer = self.sdo(0x23 | ((4 - len(raw)) << 2), index, sub, raw.ljust(4, b"\0"))
        return 0 if answer[0] == 0x60 else struct.unpack_from("<I", answer, 4)[0]

    def controlword(self, word):
        assert self.write(0x6040, 0, "<H", word) == 0


def test_strict_drive_sdo_aborts_follow_cia_301():
    wire = Wire()
    assert wire.frames[-1] == (0x705, b"\x00")  # boot-up at power on
    assert wire.write(0x2345, 0, "<H", 1) == ABORT_NO_OBJECT
    assert wire.write(0x6041, 0, "<H", 1) == ABORT_READ_ONLY
    assert wire.write(0x6040, 0, "<I", 1) == ABORT_LENGTH  # 4 bytes to a 16-bit object
    assert wire.write(0x6060, 0, "<b", 2) == ABORT_VALUE  # velocity mode: not in 0x6502
    assert wire.write(0x6072, 0, "<H", 20000) == ABORT_TOO_HIGH
    assert wire.write(0x1800, 1, "<I", 0x80000185) == ABORT_VALUE  # RTR allowed on a drive without RTR
    assert wire.write(0x1A00, 1, "<I", 0x60640020) == ABORT_UNSUPPORTED  # mapping of a valid TPDO
    assert wire.write(0x1800, 1, "<I", 0xC0000185) == 0
    assert wire.write(0x1A00, 1, "<I", 0x60640020) == ABORT_UNSUPPORTED  # sub-index 0 is not 0
    assert wire.write(0x1A00, 0, "<B", 0) == 0
    assert wire.write(0x1A00, 1, "<I", 0x60400010) == 0
    assert wire.write(0x1A00, 0, "<B", 1) == 0  # controlword in a TPDO: mappable
    assert wire.write(0x1600, 1, "<I", 0x60410010) == ABORT_UNSUPPORTED  # RPDO1 valid
    assert wire.write(0x1403, 1, "<I", 0x80000505) == 0
    assert wire.write(0x1603, 1, "<I", 0x60410010) == 0
    assert wire.write(0x1603, 0, "<B", 1) == ABORT_CANNOT_MAP  # statusword is read-only: not in an RPDO
    assert wire.sdo(0x40, 0x6502, 0)[0] == 0x43


def test_strict_drive_state_machine_is_cia_402():
    wire = Wire()
    drive = wire.drive
    assert drive.state == SWITCH_ON_DISABLED
    wire.controlword(0x0F)  # enable operation is not a transition from SWITCH ON DISABLED
    assert drive.state == SWITCH_ON_DISABLED
    wire.controlword(0x86)  # shutdown with bit 7: no command
    assert drive.state == SWITCH_ON_DISABLED
    wire.controlword(0x06)
    assert drive.state == READY
    wire.controlword(0x0F)  # transitions 3 + 4
    assert drive.state == ENABLED
    wire.controlword(0x07)
    assert drive.state == SWITCHED_ON
    wire.controlword(0x0F)
    wire.controlword(0x02)  # quick stop, option 2: stop, then SWITCH ON DISABLED
    assert drive.state == SWITCH_ON_DISABLED
    assert wire.write(0x605A, 0, "<h", 6) == 0
    for word in (0x06, 0x0F, 0x02):
        wire.controlword(word)
    assert drive.state == QUICK_STOP
    wire.controlword(0x0F)  # transition 16 with options 5..8
    assert drive.state == ENABLED
    drive.fault(0x2310)
    assert drive.state == FAULT and wire.frames[-1] == (0x85, struct.pack("<HB5x", 0x2310, 0x01))
    wire.controlword(0x80)  # the 0 -> 1 edge of bit 7 (previous word 0x0F)
    assert drive.state == SWITCH_ON_DISABLED
    drive.fault(0x2310)
    wire.controlword(0x80)  # bit 7 still 1: no edge
    assert drive.state == FAULT
    wire.controlword(0x00)
    wire.controlword(0x80)
    assert drive.state == SWITCH_ON_DISABLED


def test_strict_drive_takes_targets_on_sync_and_faults_on_a_step_beyond_its_speed():
    wire = Wire()
    drive = wire.drive
    drive.handle(can.Message(arbitration_id=0x000, data=bytes([0x01, 5]), is_extended_id=False))
    assert drive.nmt == OPERATIONAL
    assert wire.write(0x6060, 0, "<b", 8) == 0 and drive.mode_display == 8
    assert wire.write(0x1402, 2, "<B", 1) == 0  # RPDO3 (controlword, target) synchronous
    for word in (0x06, 0x0F):
        wire.controlword(word)

    def rpdo(target):
        drive.handle(can.Message(arbitration_id=0x405, data=struct.pack("<Hi", 0x0F, target), is_extended_id=False))

    def sync():
        drive.handle(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))

    rpdo(1000)
    assert drive.position == 0  # not before the SYNC
    sync()
    assert drive.position == 1000
    max_step = 10000 / 60 * 1048576 * 0.001
    wire.frames.clear()
    rpdo(int(1000 + 2 * max_step))
    sync()
    assert drive.state == FAULT and (0x85, struct.pack("<HB5x", 0x8611, 0x21)) in wire.frames


def test_strict_drive_consumes_heartbeats_and_reboots_to_defaults():
    wire = Wire()
    drive = wire.drive
    drive.handle(can.Message(arbitration_id=0x000, data=bytes([0x01, 0]), is_extended_id=False))
    assert wire.write(0x1016, 1, "<I", (100 << 16) | 50) == 0
    assert wire.write(0x1016, 2, "<I", (100 << 16) | 80) == 0x06040043  # two entries for one node
    assert wire.write(0x6007, 0, "<h", 3) == 0
    for word in (0x06, 0x0F):
        wire.controlword(word)
    now = time.monotonic()
    drive.poll(now + 10)  # no heartbeat seen yet: not monitored
    assert drive.state == ENABLED
    drive.handle(can.Message(arbitration_id=0x764, data=b"\x05", is_extended_id=False))
    drive.poll(time.monotonic() + 0.06)
    assert drive.state == SWITCH_ON_DISABLED and drive.nmt == PRE_OPERATIONAL and 0x8130 in drive.emcy_sent
    wire.frames.clear()
    drive.reboot()
    assert wire.frames == [(0x705, b"\x00")]
    assert drive.value(0x1016, 1) == 0 and drive.value(0x6007) == 0 and drive.nmt == PRE_OPERATIONAL


# -- the bridge against strict drives ---------------------------------------------------------------
def test_boot_enable_and_stream_against_strict_drives():
    with strict_bridge(enable=True) as (master, drives):
        drive = drives.drives[2]
        # Defect: TPDO COB-IDs with bit 30 (no RTR) -- a strict drive aborts 0x06090030 otherwise.
        assert drive.value(0x1800, 1) == 0x40000182 and drive.value(0x1801, 1) == 0x40000282
        # Unused PDOs disabled (the factory TPDO3 sent every 28 ms, "unknown" to the master).
        assert all(drive.value(0x1800 + k, 1) & 0x80000000 for k in (2, 3))
        assert all(drive.value(0x1400 + k, 1) & 0x80000000 for k in (1, 2, 3))
        unknown = master.stats.unknown_frames
        # Mode confirmed, drive-side limits and supervision from our config.
        assert drive.mode_display == 8 and (drive.value(0x60C2, 1), drive.value(0x60C2, 2)) == (2, -3)
        counts_per_rad = float(master.scaling.counts_per_radian[1])
        low, high = drive.value(0x607D, 1), drive.value(0x607D, 2)
        assert low / counts_per_rad == pytest.approx(MODEL.limits.position_min - 0.02, abs=1e-6)
        assert high / counts_per_rad == pytest.approx(MODEL.limits.position_max + 0.02, abs=1e-6)
        assert drive.value(0x6080) == int(np.ceil(0.07 / 0.002 * 10 * 60 / (2 * np.pi)))
        assert drive.value(0x6072) == int(np.ceil(master.torque_limits[1] / (10 * 2.4) * 1000))
        assert drive.value(0x6065) == int(0.05 * counts_per_rad) and drive.value(0x6066) == 4
        assert drive.value(0x605A) == 2 and drive.value(0x6007) == 3
        assert drive.value(0x1016, 1) == (127 << 16) | 300 and drive.value(0x1400, 5) == 300
        assert drive.value(0x1006) == 2000
        q0 = master.commanded.copy()
        t, p, v, a = quintic_move(q0, [0.3, -0.2, 0.25, 0.1], 0.3)
        code, message = master.submit_trajectory(t, p, v, a)
        assert code == Code.SUCCESS, message
        assert wait_until(lambda: np.allclose([d.position for d in master.drives], p[-1], atol=1e-5), 10.0), \
            (master.faults, [d.emcy_sent for d in drives.drives.values()])
        assert not master.faults, master.faults
        assert all(d.state == ENABLED for d in drives.drives.values())
        assert master.stats.unknown_frames - unknown < 5  # only our own heartbeat echo, if any


def test_drive_fault_with_emcy_quick_stops_all_and_recovers_with_the_reset_edge():
    with strict_bridge(enable=True) as (master, drives):
        drives.drives[2].fault(0x2310)
        assert wait_until(lambda: any("EMCY continuous over-current (0x2310)" in f for f in master.faults), 1.0), \
            master.faults
        assert wait_until(lambda: all(d.state != ENABLED for d in drives.drives.values()), 1.0)
        ok, message = master.reset_fault()
        assert ok, message
        assert wait_until(lambda: drives.drives[2].state == SWITCH_ON_DISABLED, 1.0)  # the bit 7 edge reached it
        assert wait_until(lambda: master.drives[1].state == State.SWITCH_ON_DISABLED, 2.0), \
            (master.drives[1].state, drives.drives[2].state_name, master.faults)
        ok, message = master.enable()
        assert ok, message


def test_garbage_frames_leave_bridge_and_strict_drives_unharmed():
    from par4_ros.drives.sim_drive_set import send_garbage
    with strict_bridge(enable=True) as (master, drives):
        ids = master.config.node_ids
        # Frames that would command the drives (NMT, SYNC, their RPDOs and SDO requests) are left out.
        avoid = {0x000, 0x080} | {base + n for n in ids for base in (0x200, 0x300, 0x400, 0x500, 0x600)}
        rogue = can.Bus(interface="virtual", channel=master.config.channel)
        before = master.stats.unknown_frames + master.stats.malformed_frames
        # 1000 frames/s beside the bridge's traffic: a noisy bus, not a flood the Python test drives lag behind
        sent = send_garbage(rogue, 300, np.random.default_rng(7), avoid=avoid, interval=0.002)
        rogue.shutdown()
        assert wait_until(lambda: master.stats.unknown_frames + master.stats.malformed_frames - before > 0.9 * sent, 3.0)
        time.sleep(0.1)
        bad = [f for f in master.faults if "EMCY" not in f and "heartbeat" not in f and "NMT" not in f]
        assert not bad, bad
        assert all(d.state in (ENABLED, SWITCH_ON_DISABLED) for d in drives.drives.values())


def test_nmt_is_addressed_to_our_drives_and_shutdown_stops_them():
    with strict_bridge() as (master, drives):
        monitor = can.Bus(interface="virtual", channel=master.config.channel)
        master.enable()
        assert wait_until(lambda: all(d.state == ENABLED for d in drives.drives.values()))
        master.close()
        assert wait_until(lambda: all(d.nmt_name == "STOPPED" and d.state == SWITCH_ON_DISABLED
                                      for d in drives.drives.values()), 1.0)
        nmt = []
        while (message := monitor.recv(timeout=0)) is not None:
            if message.arbitration_id == 0:
                nmt.append(bytes(message.data))
        monitor.shutdown()
        assert nmt and all(data[1] in master.config.node_ids for data in nmt)
        assert sorted(data[1] for data in nmt if data[0] == 0x02) == [1, 2, 3, 4]


def test_defect_a_rebooted_drive_is_configured_again_on_reset_fault():
    with strict_bridge(enable=True) as (master, drives):
        drives.drives[3].reboot()
        assert wait_until(lambda: any("rebooted" in f for f in master.faults), 1.0), master.faults
        assert drives.drives[3].nmt == PRE_OPERATIONAL and drives.drives[3].value(0x1016, 1) == 0
        ok, message = master.reset_fault()
        assert ok, message
        assert "re-configured" in message
        ok, message = master.enable()
        assert ok, message
        drive = drives.drives[3]
        assert drive.nmt == OPERATIONAL and drive.state == ENABLED and drive.value(0x1016, 1) != 0
        q0 = master.commanded.copy()
        t, p, v, a = quintic_move(q0, [0.1] * 4, 0.2)
        assert master.submit_trajectory(t, p, v, a)[0] == Code.SUCCESS
        assert wait_until(lambda: np.allclose([d.position for d in master.drives], p[-1], atol=1e-5), 10.0), master.faults


def test_defect_b_a_drive_without_csp_is_refused_by_name():
    with strict_bridge(boot=False, drive_options={"supports_csp": False}) as (master, drives):
        with pytest.raises(BootError, match=r"node id 1 .*cyclic synchronous position.*0x6502"):
            master.boot()


def test_defect_b_a_drive_whose_mode_display_stays_0_is_refused():
    with strict_bridge(boot=False, drive_options={"refuse_mode_switch": True}, mode_switch_timeout=0.05) as (master, drives):
        with pytest.raises(BootError, match=r"0x6061 shows 0, not 8"):
            master.boot()
        ok, message = master.enable()
        assert not ok


def test_defect_b_the_mode_is_watched_while_streaming():
    with strict_bridge(enable=True) as (master, drives):
        with drives.drives[2].lock:
            drives.drives[2].mode_display = 1  # the drive fell back to profile position mode
        assert wait_until(lambda: any("0x6061 = 1" in f for f in master.faults), 1.0), master.faults
        ok, message = master.reset_fault()
        assert not ok or not master.enable()[0]
        with drives.drives[2].lock:
            drives.drives[2].mode_display = 8
        assert wait_until(lambda: master.drives[1].mode_display == 8, 1.0)
        master.reset_fault()
        ok, message = master.enable()
        assert ok, message


def test_defect_b_enable_needs_mode_8_in_0x6061():
    with strict_bridge() as (master, drives):
        with drives.drives[4].lock:
            drives.drives[4].mode_display = 0
        assert wait_until(lambda: master.drives[3].mode_display == 0, 1.0)
        ok, message = master.enable()
        assert not ok and "drive 4 (joint_3) shows mode 0 in 0x6061" in message
        assert drives.drives[4].state == SWITCH_ON_DISABLED


def test_defect_d_every_sdo_error_names_drive_object_value_and_reason():
    with strict_bridge(boot=False, drives_sdo_writes=["", "0x6072:00 u16 20000", "", ""]) as (master, drives):
        with pytest.raises(BootError) as error:
            master.boot()
        text = str(error.value)
        assert "drive 2 (joint_1)" in text and "0x6072:00" in text and "20000" in text
        assert "0x06090031" in text and "too high" in text


def test_defect_d_unknown_object_names_everything():
    with strict_bridge(boot=False, drives_sdo_writes=["", "", "0x2345:01 i32 -5", ""]) as (master, drives):
        with pytest.raises(BootError, match=r"drive 3 \(joint_2\): writing 0x2345:01 = -5 aborted: 0x06020000 "
                                            r"object does not exist"):
            master.boot()


def test_defect_e_a_confirmation_for_another_object_is_not_success():
    with strict_bridge(boot=False) as (master, drives):
        drives.drives[1].misdirect_download = (0x6040, 0)
        with pytest.raises(BootError, match=r"drive 1 \(joint_0\): writing 0x....:.. = .*the drive confirmed another "
                                            r"object \(0x6040:00\) and never this one; not taken as done"):
            master.boot()


def test_sdo_channel_checks_answers():
    answers = []  # what the fake drive answers to the next request(s)
    channel = SdoChannel(9, "drive 9 (x)", lambda cob, data: [channel.on_response(a) for a in answers],
                         timeout=0.05, retries=0)
    with pytest.raises(SdoError, match="no answer within 0.05 s"):
        channel.upload(0x6041, 0, "<H")
    answers[:] = [struct.pack("<BHB4s", 0x4B, 0x6041, 0, b"\x37\x02\0\0")]
    assert channel.upload(0x6041, 0, "<H") == 0x0237
    # a late answer to an earlier request first, then the right one: the right one counts
    answers[:] = [struct.pack("<BHB4s", 0x4B, 0x6064, 0, b"\1\0\0\0"), struct.pack("<BHB4s", 0x4B, 0x6041, 0, b"\5\0\0\0")]
    assert channel.upload(0x6041, 0, "<H") == 5
    answers[:] = [struct.pack("<BHB4s", 0x4B, 0x6064, 0, b"\x37\x02\0\0")]
    with pytest.raises(SdoError, match=r"answered another object \(0x6064:00\) and never this one"):
        channel.upload(0x6041, 0, "<H")
    answers[:] = [struct.pack("<BHB4x", 0x60, 0x6040, 0)]
    with pytest.raises(SdoError, match=r"writing 0x6060:00 = 8 \(0x08\): the drive confirmed another object "
                                       r"\(0x6040:00\) and never this one"):
        channel.download(0x6060, 0, "<b", 8)
    answers[:] = [struct.pack("<BHBI", 0x80, 0x6041, 0, 0x06010001)]
    with pytest.raises(SdoError, match=r"reading 0x6041:00 aborted: 0x06010001 attempt to read a write-only"):
        channel.upload(0x6041, 0, "<H")
    answers[:] = [struct.pack("<BHB4s", 0x4F, 0x6041, 0, b"\1\0\0\0")]  # 1 byte for a 16-bit object
    with pytest.raises(SdoError, match=r"1 bytes, expected 2"):
        channel.upload(0x6041, 0, "<H")


def test_interpolation_period_exponent_is_exact():
    assert _interpolation_period_code(0.002) == (2, -3)
    assert _interpolation_period_code(0.0005) == (5, -4)
    assert _interpolation_period_code(0.0025) == (25, -4)
    assert _interpolation_period_code(0.00125) == (125, -5)
    with strict_bridge(sync_period=0.0025) as (master, drives):
        assert (drives.drives[1].value(0x60C2, 1), drives.drives[1].value(0x60C2, 2)) == (25, -4)


def test_identity_check_names_the_mismatch():
    with strict_bridge(boot=False, drives_identity_vendor=[0xFB, 0xFB, 0x9A, 0xFB]) as (master, drives):
        with pytest.raises(BootError, match=r"node id 3 .*0x1018:01 \(vendor id\) is 0x000000FB, config says 0x0000009A"):
            master.boot()
    with strict_bridge(drives_identity_vendor=[0xFB] * 4, drives_identity_product=[0x63500000] * 4) as (master, drives):
        assert master.booted


# -- homing, calibration ----------------------------------------------------------------------------
def test_homing_with_mode_6_and_trajectories_refused_until_homed():
    with strict_bridge(require_homing=True, drives_homing_method=[37, 37, 0, 0], drives_home_offset=[0.1, -0.1, 0, 0],
                       drive_options={"homing_time": 0.05}) as (master, drives):
        assert drives.drives[1].value(0x6098) == 37 and drives.drives[3].value(0x6098) == 0
        ok, message = master.enable()
        assert ok, message
        t, p, v, a = quintic_move(master.commanded.copy(), [0.05] * 4, 0.2)
        code, message = master.submit_trajectory(t, p, v, a)
        assert code == Code.NOT_HOMED and "joint_0, joint_1, joint_2, joint_3" in message
        ok, message = master.home()
        assert not ok and "disabled" in message
        master.disable()
        ok, message = master.home()
        assert ok, message
        assert master.homed[:2] == [True, True]
        assert drives.drives[1].mode_display == 8
        assert master.drives[0].position == pytest.approx(0.1, abs=1e-6)
        assert master.unhomed_joints() == ["joint_2", "joint_3"]  # absolute encoders, not calibrated


def test_homing_timeout_is_a_clear_failure():
    with strict_bridge(drives_homing_method=[0, 35, 0, 0], homing_timeout=0.2,
                       drive_options={"homing_time": 5.0}) as (master, drives):
        ok, message = master.home()
        assert not ok and "timed out after 0.2 s: drive(s) 2 (joint_1)" in message, message
        assert drives.drives[2].mode_display == 8 and master.mode.value == "disabled", master.faults


def test_calibrate_writes_zero_offsets_the_next_start_reads(tmp_path):
    path = str(tmp_path / "calibration.yaml")
    pose = [0.1, 0.2, -0.1, 0.3]
    with strict_bridge(calibration_file=path, drives_calibration_pose=pose, require_homing=True) as (master, drives):
        assert not master.calibrated
        ok, message = master.calibrate()
        assert ok, message
    with strict_bridge(calibration_file=path, drives_calibration_pose=pose, require_homing=True,
                       enable=True) as (master, drives):
        assert master.calibrated and master.unhomed_joints() == []
        # The strict drives stand at 0 counts: that is now the reference pose.
        assert np.allclose([d.position for d in master.drives], pose, atol=1e-6)
        t, p, v, a = quintic_move(master.commanded.copy(), [0.05] * 4, 0.2)
        assert master.submit_trajectory(t, p, v, a)[0] == Code.SUCCESS


# -- EDS, bus health, trace -------------------------------------------------------------------------
def test_eds_checks_every_write_before_it_is_made(tmp_path):
    import canopen
    from canopen import objectdictionary as odlib
    from strict_cia402 import I8, I16, I32, U8, U16, U32
    types = {U8: odlib.UNSIGNED8, U16: odlib.UNSIGNED16, U32: odlib.UNSIGNED32, I8: odlib.INTEGER8,
             I16: odlib.INTEGER16, I32: odlib.INTEGER32}
    template = StrictDrive(1, lambda *a: None)
    od = canopen.ObjectDictionary()
    records = {}
    for (index, sub), entry in sorted(template.od.items()):
        variable = odlib.ODVariable(f"o{index:04X}s{sub}", index, sub)
        variable.data_type, variable.access_type, variable.default = types[entry.fmt], entry.access, entry.value
        variable.min, variable.max = entry.low, entry.high
        if index == 0x6072:
            variable.max = 2000  # this drive family's limit
        if any(i == index and s for i, s in template.od) or index in (0x1016,):
            records.setdefault(index, odlib.ODRecord(f"r{index:04X}", index)).add_member(variable)
        else:
            od.add_object(variable)
    for record in records.values():
        od.add_object(record)
    path = tmp_path / "drive.eds"
    canopen.export_od(od, str(path), "eds")
    with pytest.raises(Exception, match=r"0x2000:00 is not in the EDS"):
        with strict_bridge(boot=False, drives_eds=[str(path)] * 4, drives_sdo_writes=["0x2000:00 u8 1", "", "", ""]):
            pass
    with strict_bridge(boot=False, drives_eds=[str(path)] * 4, drive_limits=False) as (master, drives):
        master.boot()  # every write of the boot checked against the EDS and accepted
        assert master.booted
    with strict_bridge(boot=False, drives_eds=[str(path)] * 4) as (master, drives):
        with pytest.raises(BootError, match=r"node id 1 .*0x6072:00 = \d+ outside the EDS range \[0, 2000\]"):
            master.boot()
        assert drives.drives[1].value(0x6072) == 3000  # never written


def test_bus_state_and_error_frames_in_health_and_bus_off_quick_stops(tmp_path):
    loopback.register()
    with loopback.LoopbackHub() as hub:
        from strict_cia402 import StrictDriveSet
        from drives_fixtures import bridge_parameters
        from par4_ros.drives import factory
        trace = str(tmp_path / "bus.log")
        params = bridge_parameters(simulate=False, interface="par4_loopback", channel=hub.channel, trace_file=trace)
        master, _, _ = factory.build(params, MODEL, simulate=False)
        drive_bus = can.Bus(interface="par4_loopback", channel=hub.channel)
        drives = StrictDriveSet(drive_bus).start()
        master.open()
        try:
            master.boot()
            ok, message = master.enable()
            assert ok, message
            hub.send_error_frame()
            assert wait_until(lambda: master.stats.error_frames == 1, 2.0), master.stats.error_frames
            assert master.stats.unknown_frames == 0
            hub.set_state(can.BusState.PASSIVE)
            assert wait_until(lambda: master.bus_state == "PASSIVE", 2.0), master.bus_state
            assert not master.faults, master.faults
            hub.set_state(can.BusState.ERROR)
            assert wait_until(lambda: any(f.startswith("CAN bus off") for f in master.faults), 1.0), master.faults
            assert master.snapshot()["bus_state"] == "BUS_OFF" and master.mode.value == "quick_stop"
        finally:
            master.close()
            drives.stop()
            drive_bus.shutdown()
    lines = open(trace).read().splitlines()
    assert any(" 080#" in line for line in lines) and any(" 601#" in line for line in lines)
    assert any(" 581#" in line for line in lines) and any(" 181#" in line for line in lines)
