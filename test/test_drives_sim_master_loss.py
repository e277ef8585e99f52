"""The simulated drive when it loses its master (CiA 301 heartbeat consumer 0x1016, CiA 402 abort
connection option 0x6007, quick stop option 0x605A = 2, quick stop deceleration 0x6085), and in
PRE-OPERATIONAL.

A stall of the whole bus process (SIGSTOP) stops the master's SYNC, RPDOs and heartbeat together;
off lock-step the drive's clock runs on through it, so when the process resumes the drive must have
done what a real drive does in that time: its consumer time ran out `timeout` after the last
heartbeat, it sent EMCY 0x8130 and braked on its quick stop ramp from where the arm was then. Whatever
the master sends after the gap (here: records of its plan where the bus clock now stands, far away)
must move nothing. Measured before this: q ran to -7.2 rad at 79 rad/s after a 2 s stall.

The drive gets SYNCs, records and heartbeats at chosen times on its own clock (no bus, no threads):
deterministic, nothing timed. The arm is read from the drive's own loop samples (every 1 ms)."""
import math
import time

import numpy as np
import pytest
from drives_fixtures import bridge, quintic_move, wait_until
from test_drives_extrapolation import PERIOD, QUICK_STOP, enabled_drive
from test_drives_ip_buffer import BUFFERED, LEAD, buffered_drive, buffered_stream, sdo_write, torque_offset

from par4_ros.codes import Code
from par4_ros.drives import cia402, emcy, sim_drive
from par4_ros.drives.cia402 import State

MASTER = 127
HEARTBEAT = 0.02   # s, the master's heartbeat period (can.yaml master_heartbeat_period)
CONSUMER = 0.1     # s, the drives' consumer time for it (master_heartbeat_timeout)
EXTRAPOLATION = 0.02


def sinusoid(t):
    """0.5 rad at 1 Hz: 3.14 rad/s peak, the speed of a plan's joint."""
    w = 2 * math.pi
    return 0.6 + 0.5 * math.sin(w * t), 0.5 * w * math.cos(w * t), -0.5 * w * w * math.sin(w * t)


PLAN_PEAK_SPEED = math.pi


def supervised(drive, abort_option, consumer=CONSUMER):
    """What our master's boot writes (boot.py): 0x1016:01 = master node id << 16 | consumer ms, 0x6007."""
    sdo_write(drive, 0x1016, 1, (MASTER << 16) | round(consumer * 1000))
    sdo_write(drive, cia402.ABORT_CONNECTION_OPTION, 0, abort_option)
    return drive


class Bus:
    """The frames the drive sends."""

    def __init__(self):
        self.frames = []

    def __call__(self, cob_id, data):
        self.frames.append((cob_id, bytes(data)))

    def emcy_codes(self, node_id=1):
        return [emcy.decode(node_id, data).code for cob_id, data in self.frames if cob_id == 0x80 + node_id]


def master_stream(drive, plan, seconds, stall=None, heartbeat=HEARTBEAT, lead=LEAD):
    """A master streaming records `lead` periods ahead (test_drives_ip_buffer's rule) with its heartbeat
    after every SYNC it is due at; stall = (start, length): nothing at all in between (the bus process
    stopped), then the stream goes on where the bus clock stands (the plan far on)."""
    bus = Bus()
    now = [0.0]
    drive.clock = lambda: now[0]
    next_heartbeat = 0.0
    last = 2
    drive.pending_torque_offset = torque_offset(drive, plan, 2 * PERIOD)
    drive._push_record(drive._counts(plan(2 * PERIOD)[0]))  # noqa: SLF001
    for k in range(1, int(seconds / PERIOD) + 1):
        t = k * PERIOD
        if stall is not None and stall[0] <= t < stall[0] + stall[1]:
            continue
        now[0] = t
        drive.on_sync(t, bus)
        now[0] += 1e-5
        if t >= next_heartbeat:
            drive.on_heartbeat(MASTER, now[0], bus)
            next_heartbeat = max(next_heartbeat + heartbeat, t)
        first = max(last + 1, k + 2)
        for j in range(first, k + 3 + lead):
            drive.pending_torque_offset = torque_offset(drive, plan, j * PERIOD)
            drive._push_record(drive._counts(plan(j * PERIOD)[0]))  # noqa: SLF001
        last = k + 2 + lead
    times, q = np.array(drive.samples[0]), np.array(drive.samples[1])
    return bus, times, q


def speeds(times, q):
    return np.diff(q) / np.diff(times)


def last_heartbeat_before(t):
    """The master's last heartbeat before `t`: sent after the first SYNC at or after each multiple of
    HEARTBEAT (the SYNCs fall on whole periods)."""
    return math.floor(round(t / HEARTBEAT, 9) - 1e-9) * HEARTBEAT


@pytest.mark.parametrize("stall_s", [2.0, 8.0])
@pytest.mark.parametrize("abort_option, final_state", [(1, State.FAULT), (3, State.SWITCH_ON_DISABLED)])
def test_a_stall_of_the_bus_process_mid_motion_ends_in_the_drives_own_stop(stall_s, abort_option, final_state):
    start = 0.31  # mid-motion: 2.4 rad/s and braking (the plan at 0.31 s)
    drive = supervised(buffered_drive(sinusoid, extrapolation_time=EXTRAPOLATION), abort_option)
    bus, times, q = master_stream(drive, sinusoid, start + stall_s + 0.5, stall=(start, stall_s))
    # the heartbeat event, sent once, with the communication error in the error register
    # (the heartbeat back after the gap clears the communication error: EMCY 0x0000 when none is left)
    assert bus.emcy_codes() == [0x8130] + ([0x0000] if final_state != State.FAULT else []), bus.emcy_codes()
    assert [emcy.decode(1, d).register for c, d in bus.frames if c == 0x81][0] & 0x11 == 0x11
    assert drive.state == final_state, drive.state
    assert not drive.ip_active and len(drive.ip_buffer) == 0  # the records after the gap not taken
    v = speeds(times, q)
    after = times[1:] > start
    # never faster than the plan, and the arm ends within what the buffer, the extrapolation and the
    # quick stop ramp carry it from where the stall began (an independent bound: the plan's speed at most
    # over the lead and the window, then the ramp's distance)
    assert np.max(np.abs(v[after])) <= PLAN_PEAK_SPEED, np.max(np.abs(v[after]))
    q_start = np.interp(start, times, q)
    reach = PLAN_PEAK_SPEED * ((LEAD + 3) * PERIOD + EXTRAPOLATION) + PLAN_PEAK_SPEED ** 2 / (2 * QUICK_STOP)
    assert np.all(np.abs(q[times > start] - q_start) <= reach + 0.01), (np.min(q[times > start]), np.max(q[times > start]), q_start)
    # at rest, and it stays there while the master streams on after the gap
    # (braked: the loop records nothing more; the arm is where the ramp left it)
    assert times[-1] < start + 0.2 and abs(drive.q - q[-1]) < 1e-4 and drive.qd == 0.0, (times[-1], drive.q, q[-1])


def test_the_reaction_starts_where_the_consumer_time_ran_out_not_where_the_stall_ended():
    """A drive still moving when its consumer time runs out (it extrapolates longer than the consumer
    time): through a 2 s stall it goes on up to last heartbeat + consumer time, then brakes on the quick
    stop deceleration from the speed it had there, to rest v^2 / 2a further on (kinematics of the ramp)."""
    consumer, window, heartbeat = 0.025, 0.06, 0.01

    def constant_speed(t):
        return 0.3 + 2.0 * t, 2.0, 0.0

    drive = supervised(buffered_drive(constant_speed, extrapolation_time=window), 3, consumer=consumer)
    start, stall_s = 0.3, 2.0
    bus, times, q = master_stream(drive, constant_speed, start + stall_s + 0.2, stall=(start, stall_s),
                                  heartbeat=heartbeat)
    assert bus.emcy_codes() == [0x8130, 0x0000] and drive.state == State.SWITCH_ON_DISABLED
    timeout_at = math.floor(round((start - 1e-9) / heartbeat, 9)) * heartbeat + 1e-5 + consumer
    v = speeds(times, q)
    mid = times[1:]
    moving = (mid > start) & (mid < timeout_at - 0.003)
    assert np.all(np.abs(v[moving] - 2.0) < 0.1), v[moving]  # the records, then the extrapolation: on at speed
    ramp = 2.0 / QUICK_STOP
    assert np.all(np.abs(v[mid > timeout_at + ramp + 0.03]) < 0.01)  # then at rest, long before the stall ends
    deceleration = -np.diff(v[mid > timeout_at - 0.003]) / np.diff(mid[mid > timeout_at - 0.003])
    assert np.max(deceleration) < 1.3 * QUICK_STOP, np.max(deceleration)
    q_at = np.interp(timeout_at, times, q)
    assert abs(q[-1] - (q_at + 2.0 ** 2 / (2 * QUICK_STOP))) < 0.01, (q[-1], q_at)


def test_a_master_that_keeps_its_heartbeat_costs_nothing():
    """The same stream without a stall: no heartbeat event, the drive enabled and following the plan."""
    drive = supervised(buffered_drive(sinusoid, extrapolation_time=EXTRAPOLATION), 3)
    bus, times, q = master_stream(drive, sinusoid, 1.0)
    assert bus.emcy_codes() == [] and drive.state == State.OPERATION_ENABLED and drive.ip_active
    tracking = times > 0.1
    plan = np.array([sinusoid(t)[0] for t in times[tracking]])
    assert np.max(np.abs(q[tracking] - plan)) < 0.05


def test_monitoring_starts_with_the_first_heartbeat_and_a_heartbeat_again_clears_the_error():
    drive = supervised(enabled_drive(0.0), 3)
    bus = Bus()
    drive.on_sync(5.0, bus)  # no heartbeat heard yet: the producer's state is unknown, nothing to judge
    assert drive.state == State.OPERATION_ENABLED and bus.emcy_codes() == []
    drive.on_heartbeat(MASTER, 5.0, bus)
    drive.on_sync(5.0 + CONSUMER - PERIOD, bus)
    assert drive.state == State.OPERATION_ENABLED
    drive.supervise(5.0 + CONSUMER + 0.001, bus)  # the timer, without a SYNC
    assert bus.emcy_codes() == [0x8130] and drive.error_register & 0x10
    drive.on_heartbeat(MASTER, 5.2, bus)  # the master back: the communication error is gone
    assert drive.error_register == 0 and bus.emcy_codes() == [0x8130, 0x0000]
    assert drive.state == State.SWITCH_ON_DISABLED  # the reaction itself stays


def test_a_heartbeat_of_another_node_or_without_a_consumer_entry_is_not_monitored():
    drive = enabled_drive(0.0)
    bus = Bus()
    drive.on_heartbeat(MASTER, 1.0, bus)  # 0x1016 all 0: nothing consumed
    drive.on_sync(3.0, bus)
    supervised(drive, 3)
    drive.on_heartbeat(5, 3.0, bus)  # not the producer 0x1016 names
    drive.on_sync(6.0, bus)
    assert drive.state == State.OPERATION_ENABLED and bus.emcy_codes() == []


def test_lockstep_judges_the_heartbeat_on_the_sync_clock():
    """In lock-step a stall pauses robot, master and drive together: a wall-clock gap is no timeout."""
    drive = supervised(enabled_drive(0.0, lockstep=True), 3)
    bus = Bus()
    drive.on_heartbeat(MASTER, 0.0, bus)
    drive.on_sync(100.0, bus)  # 100 s later by the wall clock, one period later by the drive's
    assert drive.state == State.OPERATION_ENABLED and bus.emcy_codes() == []
    for k in range(round(CONSUMER / PERIOD) + 2):  # SYNCs without a heartbeat (kernel SYNC, master frozen)
        drive.on_sync(100.0 + k * PERIOD, bus)
    assert bus.emcy_codes() == [0x8130]


def test_pre_operational_mid_motion_does_not_freeze_the_arm():
    """NMT enter pre-operational mid-motion: the PDOs stop (no records, no TPDOs), the drive's loop runs
    on: it plays what its buffer holds, extrapolates, then ramps down on its quick stop deceleration;
    the arm never stops dead at full speed."""
    drive = buffered_drive(sinusoid, extrapolation_time=EXTRAPOLATION)
    bus = Bus()
    buffered_stream(drive, sinusoid, 59 * PERIOD)
    drive.on_nmt(sim_drive.NMT_ENTER_PRE_OPERATIONAL, bus)
    sent = len(bus.frames)
    stop = 60 * PERIOD
    for k in range(60, 200):
        drive.on_sync(k * PERIOD, bus)
        assert not drive.on_rpdo(0x201, b"\x00" * 6)  # RPDOs are not taken in PRE-OPERATIONAL
    assert len(bus.frames) == sent  # no TPDO
    times, q = np.array(drive.samples[0]), np.array(drive.samples[1])
    v = speeds(times, q)
    mid = times[1:]
    assert np.all(np.abs(v[(mid > stop) & (mid < stop + LEAD * PERIOD)]) > 1.0)  # the buffer's records played
    assert np.all(np.abs(v[mid > stop + (LEAD + 2) * PERIOD + EXTRAPOLATION + 0.03]) < 0.01)  # then at rest
    deceleration = np.abs(np.diff(v[mid > stop]) / np.diff(mid[mid > stop]))
    assert np.max(deceleration) < 1.3 * QUICK_STOP, np.max(deceleration)
    assert drive.state == State.OPERATION_ENABLED  # holding, as a drive without targets does


# -- the real master and simulated drives on one bus (in this process, wall clock) -------------------
def test_a_master_frozen_mid_motion_leaves_every_drive_stopped_on_its_own_ramp():
    """DriveMaster streaming a move to the simulated drives off lock-step (interpolated position mode),
    its SYNC thread held for 2 s mid-motion (its lock taken: no SYNC, RPDO or heartbeat): every drive
    times out on the master's heartbeat (what boot wrote: 0x1016:01, 0x6007 = 3), sends EMCY 0x8130
    and quick-stops from where its arm was, never faster than the plan; when the master runs again,
    nothing it sends moves an arm."""
    with bridge(enable=True, **BUFFERED) as (master, sims):
        drives = [sims.drives[node] for node in master.config.node_ids]
        timeout = master.config.master_heartbeat_timeout
        assert all(d._od(0x1016, 1) == (master.config.master_node_id << 16) | round(timeout * 1000)  # noqa: SLF001
                   for d in drives)
        t, p, v, a = quintic_move(master.commanded.copy(), [0.4, -0.3, 0.35, -0.3], 2.0)
        code, message = master.submit_trajectory(t, p, v, a)
        assert code == Code.SUCCESS, message
        sims.record_arms(True, 4, sync_trace=False)
        assert wait_until(lambda: abs(drives[0].qd) > 0.1, timeout=3.0)  # moving
        with master.lock:
            frozen_at = time.monotonic()
            time.sleep(2.0)
        time.sleep(0.5)
        samples = sims.arm_samples()
        assert all(d.last_emcy_code == 0x8130 for d in drives), [hex(d.last_emcy_code) for d in drives]
        assert all(d.state == State.SWITCH_ON_DISABLED and not d.ip_active for d in drives), [d.state for d in drives]
        plan_peak = np.max(np.abs(v), axis=0)
        for k, (times, q) in enumerate(samples):
            times, q = np.array(times), np.array(q)
            after = times > frozen_at - 0.05
            speed = np.abs(np.diff(q[after]) / np.diff(times[after]))
            assert np.max(speed) <= plan_peak[k], (k, np.max(speed), plan_peak[k])
            # from the last heartbeat, the consumer time at the plan's speed at most, then the ramp
            reach = plan_peak[k] * (timeout + 0.1) + plan_peak[k] ** 2 / (2 * master.config.quick_stop_deceleration)
            assert np.ptp(q[after]) <= reach, (k, np.ptp(q[after]), reach)
        assert master.faults  # and the master says so


def test_a_master_that_sends_sync_and_heartbeat_but_no_setpoints_trips_the_rpdo_deadline():
    """RPDO deadline monitoring (CiA 301: the event timer 0x1400:05 that our boot writes, rpdo_timeout):
    a master whose SYNC and heartbeat go on but whose setpoints stop (a sending path that fails
    silently) is stopped by the drives: EMCY 0x8250 each, their quick stop (0x6007 = 3), and the master
    latches the EMCY. Never before the deadline: the same drives streamed without a single event first."""
    with bridge(enable=True) as (master, sims):
        timeout, period = master.config.rpdo_timeout, master.config.sync_period
        assert timeout > 0 and master.config.abort_connection_option == 3
        time.sleep(0.3)  # streaming (holding) for three deadlines: no event
        assert all(d.rpdo_watch.events == 0 for d in sims.drives.values()) and not master.faults
        sent = master._send_setpoints
        silent_since = []

        def nothing_sent(controlwords, targets, torques):
            if not silent_since:
                silent_since.append(master._tick)
            return np.array(master._to_counts(targets)), None
        master._send_setpoints = nothing_sent
        assert wait_until(lambda: sum("RPDO timeout" in c for c in master.faults) == 4, 2.0), master.faults
        for drive in sims.drives.values():
            assert drive.rpdo_watch.events == 1 and drive.last_emcy_code == 0x8250
            # judged on the SYNC count in lock-step: after the deadline (last RPDO + timeout), within the
            # SYNC after it (each SYNC checks)
            cob_id, deadline, found = drive.rpdo_watch.last_event
            assert cob_id == 0x200 + drive.node_id
            assert deadline == pytest.approx(drive.rpdo_watch.heard[cob_id] + timeout)
            assert deadline < found <= deadline + period + 1e-9, (found - deadline, period)
        assert wait_until(lambda: all(d.state == State.SWITCH_ON_DISABLED for d in sims.drives.values()), 2.0), \
            [d.state for d in sims.drives.values()]
        master._send_setpoints = sent  # the setpoints back: the communication error clears, the stop stays
        assert wait_until(lambda: all(d.error_register & 0x10 == 0 for d in sims.drives.values()), 1.0), \
            [d.error_register for d in sims.drives.values()]
        assert all(d.state == State.SWITCH_ON_DISABLED for d in sims.drives.values())
