"""Interpolated position mode with an input buffer (issue 14): the simulated drive's object dictionary
and buffer semantics checked against CiA 402's (0x6060/0x6061 mode 7, 0x60C0, 0x60C1, 0x60C4), and what
the arm feels when SYNC periods are missed in a jerk phase: with records sent ahead nothing, while a CSP
drive that extrapolates (test_drives_extrapolation.py's harness) cannot know the jerk's change.

The drive-level cases feed one SimulatedDrive SYNCs and records at chosen times on its own clock (no bus,
no threads): deterministic, nothing timed."""
import math
import struct
import time

import numpy as np
import pytest
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError
from drives_fixtures import MODEL, bridge, quintic_move, wait_until
from test_drives_extrapolation import MOTOR, PERIOD, QUICK_STOP, enabled_drive, felt_acceleration, stream

from par4_ros.codes import Code
from par4_ros.config import ConfigError
from par4_ros.drives import cia402, factory, ip_buffer, sim_drive
from par4_ros.drives.buffered_stream import BUFFER_MARGIN
from par4_ros.drives.master import BridgeConfig
from par4_ros.drives.cia402 import State

LEAD = 10  # periods the records go ahead (20 ms at 500 Hz)


def _variable(drive, index, sub):
    entry = drive.local.object_dictionary[index]
    return entry if isinstance(entry, ODVariable) else entry[sub]


def sdo_write(drive, index, sub, value):
    """An SDO download as the drive's server takes it from the bus (access checked, the write callback,
    then the store)."""
    drive.local.set_data(index, sub, _variable(drive, index, sub).encode_raw(value), check_writable=True)


def sdo_read(drive, index, sub):
    return _variable(drive, index, sub).decode_raw(drive.local.get_data(index, sub, check_readable=True))


def buffered_drive(plan, extrapolation_time=0.0, record_size=ip_buffer.RECORD_POSITION_TORQUE):
    """An enabled drive switched to mode 7 the way the master does it: 0x6060 = 7, the buffer's
    configuration by SDO, then controlword bit 4 (enable ip mode)."""
    drive = enabled_drive(extrapolation_time, start=plan)
    sdo_write(drive, cia402.MODES_OF_OPERATION, 0, cia402.MODE_IP)
    sdo_write(drive, cia402.INTERPOLATION_SUB_MODE, 0, 0)
    sdo_write(drive, cia402.INTERPOLATION_DATA_CONFIGURATION, ip_buffer.SUB_RECORD_SIZE, record_size)
    sdo_write(drive, cia402.INTERPOLATION_DATA_CONFIGURATION, ip_buffer.SUB_CLEAR, 1)
    drive.apply_controlword(cia402.CW_ENABLE_OPERATION | cia402.CW_ENABLE_IP)
    assert drive.ip_active
    return drive


def torque_offset(drive, plan, when):
    q, qd, qdd = plan(when - PERIOD / 2)  # the actuator model over the record's period, as the master does
    torque = MOTOR.inertia * qdd + MOTOR.viscous_friction * qd - MOTOR.gravity_torque * math.cos(q)
    return round(1000 * torque / drive._torque_scale)  # noqa: SLF001


def buffered_stream(drive, plan, seconds, lead=LEAD, missed=(), jitter=()):
    """A master feeding records ahead: after SYNC k, every record from the last one sent up to the one
    the drive reaches at slot k + 2 + lead (slot j's record: the plan at j * PERIOD; DriveMaster's
    rule). Missed SYNCs send nothing (the master's thread stalled)."""
    jitter = dict(jitter)
    now = [0.0]
    drive.clock = lambda: now[0]
    last = 2  # the RPDO that enabled ip mode (after SYNC 0) carried slot 2's record, as the master's does
    drive.pending_torque_offset = torque_offset(drive, plan, 2 * PERIOD)
    drive._push_record(drive._counts(plan(2 * PERIOD)[0]))  # noqa: SLF001
    for k in range(1, int(seconds / PERIOD) + 1):
        if k in missed:
            continue
        now[0] = k * PERIOD + jitter.get(k, 0.0)
        drive.on_sync(now[0], lambda *_: None)
        now[0] += 1e-5  # the RPDOs right after the SYNC
        first = last + 1
        for j in range(first, k + 3 + lead):
            drive.pending_torque_offset = torque_offset(drive, plan, j * PERIOD)
            drive._push_record(drive._counts(plan(j * PERIOD)[0]))  # noqa: SLF001
        last = k + 2 + lead
    return np.array(drive.samples[0]), np.array(drive.samples[1])


def jerk_phases(t, jerk=15000.0, peak=100.0, hold=0.02):
    """A joint in jerk-limited motion as in the Adept cycle (the tool's 20000 m/s^3 over 130 m/s^2):
    the acceleration ramps at `jerk` to +peak, holds, ramps through zero to -peak, holds, and back;
    repeated. (position, velocity, acceleration) by exact integration of the piecewise jerk."""
    ramp = peak / jerk
    # pieces of (duration, jerk): a period of 2 * (ramp + hold + ramp + hold) has zero mean acceleration
    pieces = [(ramp, jerk), (hold, 0.0), (2 * ramp, -jerk), (hold, 0.0), (ramp, jerk)]
    q, v, a, t = 0.6, 0.0, 0.0, float(t)
    cycle = sum(d for d, _ in pieces)
    # the velocity after one cycle is zero and the position grows by the cycle's drift: add it per cycle
    drift_q = _cycle_drift(pieces)
    n = math.floor(t / cycle)
    q += n * drift_q
    t -= n * cycle
    for duration, j in pieces:
        step = min(t, duration)
        q += v * step + a * step ** 2 / 2 + j * step ** 3 / 6
        v += a * step + j * step ** 2 / 2
        a += j * step
        t -= step
        if t <= 0:
            break
    return q, v, a


def _cycle_drift(pieces):
    q = v = a = 0.0
    for duration, j in pieces:
        q += v * duration + a * duration ** 2 / 2 + j * duration ** 3 / 6
        v += a * duration + j * duration ** 2 / 2
        a += j * duration
    return q


# Where the acceleration turns from +100 to -100 in the third cycle (the ramp through zero, 13 ms):
# missed SYNCs there leave a CSP drive to guess.
_RAMP, _HOLD = 100.0 / 15000.0, 0.02
RAMP_THROUGH_ZERO = 2 * (4 * _RAMP + 2 * _HOLD) + _RAMP + _HOLD


def test_the_plan_is_continuous_and_jerk_limited():
    t = np.arange(0.0, 0.4, 1e-4)
    q, v, a = np.array([jerk_phases(x) for x in t]).T
    assert np.max(np.abs(np.diff(a))) <= 15000.0 * 1e-4 + 1e-9
    assert np.allclose(np.diff(q) / 1e-4, (v[1:] + v[:-1]) / 2, atol=1e-3)
    assert abs(v[-1]) < 10 and np.max(np.abs(a)) == pytest.approx(100.0, rel=1e-6)


# -- the object dictionary, from the standard -----------------------------------------------------
def test_mode_7_is_accepted_and_shown_other_modes_refused():
    drive = enabled_drive(0.0)
    assert sdo_read(drive, cia402.SUPPORTED_DRIVE_MODES, 0) & cia402.SUPPORTED_IP  # 0x6502 bit 6
    sdo_write(drive, cia402.MODES_OF_OPERATION, 0, cia402.MODE_IP)
    assert drive.actual_values()[cia402.MODES_OF_OPERATION_DISPLAY] == cia402.MODE_IP
    with pytest.raises(SdoAbortedError):
        sdo_write(drive, cia402.MODES_OF_OPERATION, 0, 1)  # profile position: not simulated
    assert drive.actual_values()[cia402.MODES_OF_OPERATION_DISPLAY] == cia402.MODE_IP


def test_interpolation_data_configuration_subindices():
    """0x60C4: :01 maximum size read-only; :02 actual size 1..:01; :03 FIFO (0) only; :04 the records
    waiting (a write changes nothing); :05 record size in bytes; :06 0 clears and disables, 1 enables."""
    drive = buffered_drive(lambda t: (0.6, 0.0, 0.0))
    sdo_write(drive, cia402.INTERPOLATION_DATA_CONFIGURATION, ip_buffer.SUB_CLEAR, 0)
    index = cia402.INTERPOLATION_DATA_CONFIGURATION
    assert sdo_read(drive, index, 0) == 6
    assert sdo_read(drive, index, ip_buffer.SUB_MAX_SIZE) == ip_buffer.MAX_BUFFER_SIZE
    with pytest.raises(SdoAbortedError):
        sdo_write(drive, index, ip_buffer.SUB_MAX_SIZE, 5)
    for bad in (0, ip_buffer.MAX_BUFFER_SIZE + 1):
        with pytest.raises(SdoAbortedError):
            sdo_write(drive, index, ip_buffer.SUB_ACTUAL_SIZE, bad)
    sdo_write(drive, index, ip_buffer.SUB_ACTUAL_SIZE, 3)
    assert sdo_read(drive, index, ip_buffer.SUB_ACTUAL_SIZE) == 3
    with pytest.raises(SdoAbortedError):
        sdo_write(drive, index, ip_buffer.SUB_ORGANISATION, 1)  # ring buffer
    sdo_write(drive, index, ip_buffer.SUB_ORGANISATION, 0)
    with pytest.raises(SdoAbortedError):
        sdo_write(drive, index, ip_buffer.SUB_RECORD_SIZE, 8)
    # access disabled (the power-on state): a record written is not taken
    sdo_write(drive, cia402.INTERPOLATION_DATA_RECORD, 1, 1000)
    assert sdo_read(drive, index, ip_buffer.SUB_POSITION) == 0
    sdo_write(drive, index, ip_buffer.SUB_CLEAR, 1)
    for value in (1000, 2000, 3000, 4000):  # the fourth overflows the actual size of 3
        sdo_write(drive, cia402.INTERPOLATION_DATA_RECORD, 1, value)
    assert sdo_read(drive, index, ip_buffer.SUB_POSITION) == 3 and drive.ip_buffer.overflows == 1
    sdo_write(drive, index, ip_buffer.SUB_POSITION, 0)  # no effect
    assert sdo_read(drive, index, ip_buffer.SUB_POSITION) == 3
    sdo_write(drive, index, ip_buffer.SUB_CLEAR, 0)
    assert sdo_read(drive, index, ip_buffer.SUB_POSITION) == 0
    sdo_write(drive, cia402.INTERPOLATION_DATA_RECORD, 1, 1000)
    assert sdo_read(drive, index, ip_buffer.SUB_POSITION) == 0  # access disabled again
    with pytest.raises(SdoAbortedError):
        sdo_write(drive, cia402.INTERPOLATION_SUB_MODE, 0, -1)  # linear (0) only


def test_the_record_maps_into_an_rpdo_and_fills_the_fifo_in_order():
    """RPDO1 = controlword, 0x60C1:01, torque offset: each RPDO appends one record (with its torque
    offset, record size 6); the drive takes them one per interpolation period, oldest first."""
    drive = buffered_drive(lambda t: (0.6, 0.0, 0.0))
    drive.lockstep = True  # one slot per SYNC: the order alone
    entries = ((cia402.CONTROLWORD, 16, 0), (cia402.INTERPOLATION_DATA_RECORD, 32, 1), (cia402.TORQUE_OFFSET, 16, 0))
    sdo_write(drive, 0x1600, 0, 0)
    for sub, (index, bits, object_sub) in enumerate(entries, 1):
        sdo_write(drive, 0x1600, sub, (index << 16) | (object_sub << 8) | bits)
    sdo_write(drive, 0x1600, 0, 3)
    sdo_write(drive, 0x1400, 1, 0x201)
    drive._build_pdo_layouts()  # noqa: SLF001 (NMT start does it)
    positions = [drive._counts(0.6 + 0.001 * i) for i in range(5)]  # noqa: SLF001
    for i, counts in enumerate(positions):
        assert drive.on_rpdo(0x201, struct.pack("<Hih", 0x1F, counts, 10 * i))
    assert len(drive.ip_buffer) == 5
    for i, counts in enumerate(positions):
        drive.on_sync((i + 1) * PERIOD, lambda *_: None)
        assert drive._counts(drive.segment_end) == counts and drive.torque_offset == 10 * i  # noqa: SLF001
    assert drive.statusword() & cia402.SW_IP_ACTIVE


def test_the_record_of_the_rpdo_that_enables_ip_mode_is_taken_at_the_next_sync():
    """Off lock-step too: the first record is the first slot's (as a CSP drive latches the target of
    the RPDO before a SYNC at that SYNC), so the drive plays each record at the slot the master sent it
    for, and its buffer holds the lead plus one after the master's sends, not one more."""
    drive = buffered_drive(lambda t: (0.6, 0.0, 0.0))
    drive.clock = lambda: 0.0
    drive._push_record(drive._counts(0.61))  # noqa: SLF001
    drive._push_record(drive._counts(0.62))  # noqa: SLF001
    drive.on_sync(PERIOD, lambda *_: None)
    assert drive._counts(drive.segment_end) == drive._counts(0.61) and len(drive.ip_buffer) == 1  # noqa: SLF001
    drive.on_sync(2 * PERIOD, lambda *_: None)
    assert drive._counts(drive.segment_end) == drive._counts(0.62) and len(drive.ip_buffer) == 0  # noqa: SLF001


def test_quick_stop_fault_and_disable_clear_the_buffer():
    """Records left when interpolation stops belonged to a motion that is over: a quick stop (its own
    ramp, the records ignored), a fault, or leaving operation enabled drops them, and a restart starts
    from an empty buffer (nothing old is played)."""
    for stop in ("quick stop", "fault", "disable", "bit 4 cleared"):
        drive = buffered_drive(lambda t: (0.6, 0.0, 0.0))
        for i in range(8):
            drive._push_record(drive._counts(0.6 + 0.01 * i))  # noqa: SLF001
        assert len(drive.ip_buffer) == 8
        if stop == "quick stop":
            drive.apply_controlword(cia402.CW_QUICK_STOP)
            assert drive.state == State.QUICK_STOP_ACTIVE
        elif stop == "fault":
            drive.inject_fault(0x5441, lambda *_: None)
        elif stop == "disable":
            drive.apply_controlword(cia402.CW_DISABLE_VOLTAGE)
        else:
            drive.apply_controlword(cia402.CW_ENABLE_OPERATION)
        assert len(drive.ip_buffer) == 0 and not drive.ip_active, stop
        assert not drive.statusword() & cia402.SW_IP_ACTIVE


# -- what the arm feels -----------------------------------------------------------------------------
BUFFERED_BASELINE = felt_acceleration(*buffered_stream(buffered_drive(jerk_phases), jerk_phases, 0.5))
CSP_BASELINE = felt_acceleration(*stream(enabled_drive(0.02, start=jerk_phases), jerk_phases, 0.5))
MISSES = {f"{n} period(s) at {label}": set(range(start, start + n))
          for n in (1, 3, 6) for label, start in (("the ramp through zero", round(RAMP_THROUGH_ZERO / PERIOD) + 1),
                                                  ("the ramp's end", round((RAMP_THROUGH_ZERO + 0.012) / PERIOD)))}


def test_both_drives_feel_the_plan_without_a_miss():
    assert 100.0 < BUFFERED_BASELINE < 1.1 * 100.0 and 100.0 < CSP_BASELINE < 1.1 * 100.0, (
        BUFFERED_BASELINE, CSP_BASELINE)


@pytest.mark.parametrize("missed", MISSES.values(), ids=MISSES.keys())
def test_missed_periods_in_a_jerk_phase_cost_the_buffered_drive_nothing(missed):
    drive = buffered_drive(jerk_phases)
    felt = felt_acceleration(*buffered_stream(drive, jerk_phases, 0.5, missed=missed))
    assert felt <= 1.1 * 100.0, felt
    assert drive.underrun_periods == 0


def test_the_csp_extrapolation_cannot_know_the_jerk_phase():
    """The same misses to a CSP drive that extrapolates: at least one exceeds 1.1 x the plan (the figure's
    goal), which is what the buffer is for."""
    felt = {name: felt_acceleration(*stream(enabled_drive(0.02, start=jerk_phases), jerk_phases, 0.5,
                                            missed=missed)) for name, missed in MISSES.items()}
    assert max(felt.values()) > 1.1 * 100.0, felt


def constant_speed(t):
    return 0.3 + 2.0 * t, 2.0, 0.0


def test_after_an_underrun_the_drive_takes_each_record_at_the_slot_it_was_sent_for():
    """60 ms without SYNC or RPDO (the lead is 20 ms): 20 slots pass without a record. The master then
    sends every record from the last one sent on; the drive drops those of the slots it passed, so at
    every SYNC after it the record taken is the one sent for that slot (never a stale one played late)."""
    drive = buffered_drive(constant_speed, extrapolation_time=0.01)
    taken = []
    original = drive._next_record  # noqa: SLF001

    def next_record(boundary, period):
        original(boundary, period)
        taken.append((round(boundary / PERIOD), drive._counts(drive.segment_end)))  # noqa: SLF001

    drive._next_record = next_record  # noqa: SLF001
    buffered_stream(drive, constant_speed, 0.4, missed=set(range(101, 131)))
    assert drive.underrun_periods == drive.ip_buffer.late == 30 - LEAD
    after = [(slot, counts) for slot, counts in taken if slot > 131]
    assert len(after) > 50
    for slot, counts in after:
        assert counts == drive._counts(constant_speed((slot + 1) * PERIOD)[0]), slot  # noqa: SLF001


def test_an_underrun_extrapolates_then_ramps_down_never_holds():
    """The records stop (a stall longer than the lead): after the last record the drive goes on at the
    records' speed for extrapolation_time, then slows down on the quick stop deceleration to rest; when
    records come again they are taken for the slots they arrive for."""
    drive = buffered_drive(constant_speed, extrapolation_time=0.01)
    last = 200
    buffered_stream(drive, constant_speed, last * PERIOD)
    waiting = len(drive.ip_buffer)
    assert waiting == LEAD + 1
    drive.clock = lambda: math.inf  # nothing arrives any more
    drive.on_sync(last * PERIOD + 0.1, lambda *_: None)
    times, q = np.array(drive.samples[0]), np.array(drive.samples[1])
    gap = times > last * PERIOD
    speed = np.diff(q[gap]) / np.diff(times[gap])
    t_gap = times[gap][1:] - last * PERIOD
    assert drive.underrun_periods >= 50 - waiting - 1
    # the records still there, then 10 ms of extrapolation: on at speed
    assert np.all(speed[t_gap < (waiting + 4) * PERIOD] > 1.9), speed[:40]
    assert abs(speed[-1]) < 0.05  # then at rest
    deceleration = -np.diff(speed) / np.diff(times[gap])[1:]
    assert np.max(deceleration) < 1.3 * QUICK_STOP, np.max(deceleration)


# -- the master feeding the buffers ------------------------------------------------------------------
def test_drive_mode_and_lead_are_validated_in_one_line():
    params = factory.default_parameters()
    assert params["drive_mode"] == "csp"  # a drive whose manual was not checked gets what it got before
    for overrides, wording in (({"drive_mode": "ip"}, "drive_mode: expected one of csp, ip_buffered"),
                               ({"drive_mode": "ip_buffered", "ip_buffer_lead": 0.0}, "ip_buffer_lead: 0.0 s is 0 sync"),
                               ({"drive_mode": "ip_buffered", "ip_buffer_lead": 0.04, "sync_period": 0.0005},
                                "is 80 sync periods, expected 1..61"),
                               ({"drive_mode": "ip_buffered", "ip_buffer_lead": 0.5}, "ip_buffer_lead")):
        with pytest.raises(ConfigError) as error:
            BridgeConfig.from_parameters(dict(params, **overrides))
        assert wording in str(error.value) and "\n" not in str(error.value), str(error.value)
    master, sims, _ = factory.build(dict(params, drive_mode="ip_buffered"), MODEL)
    assert master.buffer_lead_periods == 0  # lock-step drives take one record per SYNC: none ahead
    master, sims, _ = factory.build(dict(params, drive_mode="ip_buffered", sim=dict(params["sim"], lockstep=False)),
                                    MODEL)
    assert master.buffer_lead_periods == round(params["ip_buffer_lead"] / params["sync_period"]) == 10


# (the longest lead and an extrapolation of 50 ms: the tests' SYNC thread runs at normal priority, niced,
# on a loaded machine, and stalls of 20 ms happen; a stall beyond both mid-motion is a quick stop)
BUFFERED = dict(drive_mode="ip_buffered", sim_lockstep=False, extrapolation_time=0.05, ip_buffer_lead=0.04)


def _drives(master, sims):
    return [sims.drives[node] for node in master.config.node_ids]


def test_boot_sets_mode_7_and_the_input_buffer_and_streaming_fills_it_to_the_lead():
    with bridge(enable=True, **BUFFERED) as (master, sims):
        lead = master.buffer_lead_periods
        for drive in _drives(master, sims):
            assert drive.mode == cia402.MODE_IP and drive.ip_active
            assert drive.ip_buffer.actual_size == lead + BUFFER_MARGIN
            assert drive.ip_buffer.record_size == ip_buffer.RECORD_POSITION_TORQUE and drive.ip_buffer.enabled
        # (read under the master's lock: the SYNC thread's send and the drives' pop happen under it)
        assert wait_until(lambda: all(lead <= len(d.ip_buffer) <= lead + 2 for d in _drives(master, sims)))
        fills = []
        for _ in range(100):
            with master.lock:  # between ticks, or between a SYNC (the drives took a record) and its RPDOs
                fills += [len(d.ip_buffer) - d._records_owed for d in _drives(master, sims)]  # noqa: SLF001
            time.sleep(0.0013)
        assert max(fills) <= lead + 2, sorted(set(fills))
        assert all(d.ip_buffer.overflows == 0 for d in _drives(master, sims))
        assert not master.faults


def _fast_move(master, duration=0.25):
    t, p, v, a = quintic_move(master.commanded.copy(), [0.4, -0.3, 0.35, -0.3], duration)  # 3 rad/s peak
    code, message = master.submit_trajectory(t, p, v, a)
    assert code == Code.SUCCESS, message
    return p[-1]


def test_a_move_plays_through_the_buffers_to_its_end():
    with bridge(enable=True, **BUFFERED) as (master, sims):
        clamped = master.stats.clamped_setpoints
        end = _fast_move(master)
        assert wait_until(lambda: np.allclose([d.q for d in _drives(master, sims)], end, atol=2e-3), timeout=3.0)
        assert not master.faults and master.stats.clamped_setpoints == clamped
        assert all(d.ip_buffer.overflows == 0 for d in _drives(master, sims))


def test_missed_periods_up_to_the_lead_cost_nothing_beyond_it_quick_stop():
    with bridge(enable=True, **BUFFERED) as (master, _):
        _fast_move(master, duration=2.0)
        with master.lock:
            delay, paused = master.player.stream_delay, master.stats.playback_delay
            assert master._missed(master.buffer_lead_periods, master.clock()) is False  # noqa: SLF001
            assert (master.player.stream_delay, master.stats.playback_delay) == (delay, paused)  # no pause
            assert master.stats.buffered_periods == master.buffer_lead_periods and not master.faults
            assert master._missed(master.buffer_lead_periods + master.extrapolation_periods + 1,  # noqa: SLF001
                                  master.clock()) is False
        assert any("beyond the drives' buffer" in cause for cause in master.faults), master.faults


def test_halt_clears_the_drives_buffers():
    with bridge(enable=True, **BUFFERED) as (master, sims):
        _fast_move(master, duration=2.0)
        assert wait_until(lambda: all(len(d.ip_buffer) >= master.buffer_lead_periods for d in _drives(master, sims)))
        ok, message = master.halt()
        assert ok, message
        assert wait_until(lambda: all(not d.ip_active and len(d.ip_buffer) == 0 for d in _drives(master, sims)))


def test_a_replacement_starts_after_the_records_already_sent():
    """A stop replacing a stream mid-motion: starting after the newest record sent, it plays from its
    start (the records before stand, every record through the step limit); starting earlier it is
    late, starts after them, and where the old trajectory is by then is not its start: refused."""
    with bridge(enable=True, **BUFFERED) as (master, sims):
        _fast_move(master, duration=0.5)
        old = master.player.expected_at(master.clock() + 1.0)
        assert wait_until(lambda: master.clock() > old.start_time + 0.2)
        lead = master.record_lead
        early = master.clock() + 0.002
        p = old.evaluate(early - old.start_time)[0]
        code, message = master.submit_trajectory([0.0, 0.3], [p, p], start_time=early)
        assert code == Code.JOINT_LIMITS and "from the commanded position" in message, (code, message)
        assert not master.faults
        # planned from the old trajectory's state after its newest record: a jerk-free stop of it
        start = master.clock() + lead + 0.02
        tau = start - old.start_time
        q0, v0, _ = old.evaluate(tau)
        stop = 0.1
        times = np.linspace(0.0, stop, 51)
        s = times / stop
        positions = q0 + v0 * stop * (s - s ** 3 + s ** 4 / 2)[:, None]  # v0 -> 0 at zero end acceleration
        velocities = v0 * (1 - 3 * s ** 2 + 2 * s ** 3)[:, None]
        clamped = master.stats.clamped_setpoints
        code, message = master.submit_trajectory(times, positions, velocities, start_time=start)
        assert code == Code.SUCCESS and message == "", message
        assert wait_until(lambda: np.allclose([d.q for d in _drives(master, sims)], positions[-1], atol=2e-3),
                          timeout=3.0)
        assert master.stats.clamped_setpoints == clamped and not master.faults


def test_sync_jitter_and_late_syncs_leave_the_records_on_the_drives_grid():
    """SYNCs late by up to 0.3 ms at random, two of them 1.2 and 1.7 ms late: the drive takes its records
    on its own slot grid (locked to SYNC slowly), so the arm feels what it feels with ideal SYNCs (with
    the CSP drive's faster lock, 0.05 of each offset, the grid's moves stretched segments: 1.06)."""
    rng = np.random.default_rng(3)
    jitter = {k: float(rng.uniform(0.0, 0.0003)) for k in range(1, 251)}
    jitter.update({100: 0.0012, 160: 0.0017})
    drive = buffered_drive(jerk_phases)
    felt = felt_acceleration(*buffered_stream(drive, jerk_phases, 0.5, jitter=jitter))
    assert felt <= 1.02 * BUFFERED_BASELINE and drive.underrun_periods == 0, felt


def test_a_stalled_sync_thread_mid_motion_is_covered_by_the_buffers_end_to_end():
    """The SYNC thread itself held up mid-motion (the master's lock taken for 10 ms: no SYNC, no RPDO,
    as a stall of the bus process): the drives play on from their buffers (40 ms ahead here, so this
    machine's own stalls on top cannot empty them), the next tick refills them, nothing pauses."""
    with bridge(enable=True, **BUFFERED) as (master, sims):
        _fast_move(master, duration=1.0)
        assert wait_until(lambda: master.player.active_at(master.clock()) is not None)
        time.sleep(0.2)
        drives = _drives(master, sims)
        with master.lock:  # (underruns while the buffers filled, on a crawling machine, are not this test's)
            missed, delay = master.stats.missed_periods, master.stats.playback_delay
            underruns = [d.underrun_periods for d in drives]
            time.sleep(0.012)
        assert wait_until(lambda: master.stats.missed_periods >= missed + 4), (master.stats.missed_periods, missed)
        assert master.stats.buffered_periods >= 4 and master.stats.playback_delay == delay
        assert [d.underrun_periods for d in drives] == underruns
        assert all(d.ip_buffer.overflows == 0 for d in drives)
        assert wait_until(lambda: all(len(d.ip_buffer) >= master.buffer_lead_periods for d in drives), 3.0), (
            [len(d.ip_buffer) for d in drives], master.faults)
        assert not master.faults


def test_lockstep_drives_in_mode_7_play_a_move_with_one_record_per_sync():
    """make run's and the tests' lock-step drives with drive_mode ip_buffered: mode 7, no record ahead
    (they pause with this process), the move played to its end as in CSP."""
    with bridge(enable=True, drive_mode="ip_buffered") as (master, sims):
        assert master.buffer_lead_periods == 0
        assert all(d.mode == cia402.MODE_IP and d.ip_active for d in _drives(master, sims))
        end = _fast_move(master)
        assert wait_until(lambda: np.allclose([d.q for d in _drives(master, sims)], end, atol=2e-3), timeout=3.0)
        assert not master.faults and all(d.underrun_periods == 0 for d in _drives(master, sims))


def test_a_stall_of_the_bus_costs_lockstep_drives_in_mode_7_nothing():
    """Lock-step drives pause with this process: a stall of the SYNC thread (the lock held 20 ms mid-move,
    10 periods) pauses the stream, and the next tick sends its own record only. It sent the missed
    periods' records as well, which the drives queued and played one per SYNC, that many periods behind:
    a following-error fault (0.05-0.08 rad) in 5 of 5 such runs."""
    import time

    with bridge(enable=True, drive_mode="ip_buffered") as (master, sims):
        end = _fast_move(master)
        time.sleep(0.08)  # mid-move, near the peak speed
        missed = master.stats.missed_periods
        with master.lock:
            time.sleep(0.02)
        assert wait_until(lambda: np.allclose([d.q for d in _drives(master, sims)], end, atol=2e-3), timeout=5.0), \
            master.faults
        assert master.stats.missed_periods - missed >= 5  # the stall happened
        assert not master.faults and all(d.underrun_periods == 0 for d in _drives(master, sims))
